"""The measure registry (neuroelbow.registry) is what the scenarios return: every measure
a per-trial row or a study table holds is registered, with its unit, and every
registered measure is there.  Checked on the golden results (tests/golden), which
tests/test_golden.py checks against live runs, so this costs no simulation."""

import json
from pathlib import Path

from neuroelbow import registry as R
from neuroelbow.study_spec import FLEX_CONDITION_UNITS, FLEX_UNITS, ISO_UNITS

GOLDEN = json.loads((Path(__file__).parent / "golden" / "results.json").read_text())

# what identifies a row rather than measures it
FLEX_ROW = {"speed_deg_s", "resistance_nm", "field", "trial"}
STUDY_ROW = {"condition", "param_set", "trial", "seed", "stream", "speed_deg_s", "resistance_nm", "field",
             "cocontraction_pct_mvc", "excitation", "target_mvc_pct",
             "excitation_used"}  # the level's excitation as run (the calibrated one for a %MVC level)
ISO_ROW = {"level", "excitation", "target_mvc_pct", "trial"}


def test_flexion_rows_hold_exactly_the_registered_measures():
    for case in ("flexion_static_feedforward", "flexion_attribution_impedance", "flexion_passive_viscous"):
        for row in GOLDEN[case]["per_trial"]:
            assert set(row) - FLEX_ROW == set(R.names("flex")), case
    sweep = GOLDEN["sweep"]["per_trial"]
    assert set(sweep) - FLEX_ROW == set(R.names("flex"))


def test_study_tables_hold_exactly_the_registered_measures_with_their_units():
    flex = set(GOLDEN["study_flex"]["trials"]) - STUDY_ROW
    assert flex == set(R.names("flex", study=True)) == set(FLEX_UNITS)
    iso = set(GOLDEN["study_isometric"]["trials"]) - STUDY_ROW
    assert iso == set(R.names("isometric", study=True)) == set(ISO_UNITS)
    conds = set(GOLDEN["study_flex"]["conditions"])
    assert set(FLEX_CONDITION_UNITS) <= conds and set(FLEX_CONDITION_UNITS) == set(R.names("flex", "condition"))


def test_isometric_rows_hold_registered_measures_only():
    """ne.isometric's per-trial rows: every measure registered, the CVs (total and
    zeroed) among them."""
    for row in GOLDEN["isometric_mvc_paper"]["per_trial"]:
        extra = set(row) - ISO_ROW
        assert extra <= set(R.names("isometric")), extra - set(R.names("isometric"))
        assert {"cv_force_pct", "cv_force_zeroed_pct"} <= extra


def test_every_measure_has_a_unit_a_meaning_and_one_name():
    names = [m.name for m in R.MEASURES]
    assert len(names) == len(set(names))
    for m in R.MEASURES:
        assert m.unit and len(m.meaning) > 20 and m.scenarios and m.per in ("trial", "condition"), m
    table = R.table_markdown()
    assert all(f"`{n}`" in table for n in names)
