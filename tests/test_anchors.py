"""Stable anchors: the code, the tests and the documentation cite the
model's sections and decisions by named anchor (`docs/model.md#force-velocity`,
`docs/model.md#decision-eccentric-reading`), never by number.  Section numbers drift
when a section is inserted (the controller, once cited by its number, moved one
section on while the citations kept the old number); named anchors do not.

Checked, without MkDocs (`mkdocs build --strict` checks the site's own links too):

* every `docs/<page>.md#anchor` written in the package, viz, tests, docsgen, the
  examples, the docs and the changelog, and every relative `page.md#anchor` or
  `#anchor` link of a docs page, names an anchor that page defines (an attr_list
  `{#id}`, an HTML `id="..."`, or the slug MkDocs' toc gives a heading without one);
* no section sign before a number, no decision number of the old schemes (a D with
  digits, alone or with a dash and digits, or with the I13 prefix) and no numeric
  anchor (the `#s`, `#d` and `#i13-d` anchors of earlier versions) remains there;
* every heading of the model page has an explicit, named anchor, and every row of
  its decisions table is a `decision-` anchor (defined there or linked to the
  paragraph that defines it).

Not scanned: mjcf/forearm.xml, whose comment still cites the plant's section by
number.  Its text is part of every result (the recorded MJCF and its sha256, and so
tests/golden/results.json), so editing the comment would change every result.
"""

import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
MODEL = DOCS / "model.md"

SECTION_SIGN = "\u00a7"
# a section sign before a number ("the paper's" sections are roman numerals: allowed)
NUMBERED_SECTION = re.compile(SECTION_SIGN + r"\s?\d")
# a D and digits (then a letter, or a dash and digits, or the I13- prefix before it);
# \b keeps "3D", "x1D2" and identifiers like "ND1" out
DECISION_ID = re.compile(r"\bD\d+[a-z]?\b")
NUMERIC_ANCHOR = re.compile(r"^(?:s\d[\d-]*|d\d+[a-z]?(?:-\d+)?|i13-d\d+)$")
CITED = re.compile(r"\bdocs/([\w./-]+?\.md)#([\w-]+)")
MD_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def scanned_files() -> list[Path]:
    """The source and documentation text of the project (no data, no build output)."""
    out = []
    for top, suffixes in [("neuroelbow", {".py", ".toml"}), ("viz", {".py", ".cjs"}), ("tests", {".py"}),
                          ("docsgen", {".py"}), ("examples", {".py", ".toml"}), ("docs", {".md", ".js"})]:
        for p in sorted((ROOT / top).rglob("*")):
            if p.is_file() and p.suffix in suffixes and "__pycache__" not in p.parts:
                out.append(p)
    return out + [ROOT / "CHANGELOG.md", ROOT / "README.md", ROOT / "mkdocs.yml"]


def generated_pages() -> set[str]:
    """The pages docsgen/hooks.py writes at build time (their anchors: mkdocs --strict)."""
    text = (ROOT / "docsgen" / "hooks.py").read_text()
    m = re.search(r"^PAGES = \{(.*?)\}", text, re.S | re.M)
    return set(re.findall(r'"([\w/.-]+\.md)"\s*:', m.group(1))) if m else set()


def slug(title: str) -> str:
    """Python-Markdown's toc slug of a heading's text (markdown.extensions.toc.slugify)."""
    title = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", title)  # a link: its text
    title = re.sub(r"[`*]", "", title)
    title = re.sub(r"[^\w\s-]", "", title).strip().lower()
    return re.sub(r"[-\s]+", "-", title)


def page_text(path: Path) -> str:
    """The page as MkDocs reads it: pymdownx.snippets' `--8<-- "FILE"` lines included."""
    text = path.read_text()
    return re.sub(r'^--8<-- "([^"]+)"\s*$', lambda m: (ROOT / m.group(1)).read_text(), text, flags=re.M)


def defined_anchors(text: str) -> set[str]:
    """Every anchor a Markdown page defines: attr_list ids anywhere, HTML ids, and the toc
    slug of each heading that has no explicit id.  Fenced code is left out."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    ids = set(re.findall(r"\{:?\s*#([\w-]+)[^}\n]*\}", text))
    ids |= set(re.findall(r"""<[a-z]+\s[^>]*\b(?:id|name)=["']([\w-]+)["']""", text))
    for title in re.findall(r"^#{1,6} (.*?)\s*$", text, re.M):
        if not re.search(r"\{:?\s*#[\w-]+[^}]*\}$", title):
            ids.add(slug(title))
    return ids


def citations(path: Path):
    """(line number, target page, anchor) of every anchor citation in a file: the
    `docs/<page>.md#<anchor>` form anywhere, and in a docs page its relative links
    (`page.md#anchor`, `../page.md#anchor`, `#anchor`) outside code."""
    text = path.read_text()
    for m in CITED.finditer(text):
        yield text.count("\n", 0, m.start()) + 1, ROOT / "docs" / m.group(1), m.group(2)
    if path.suffix == ".md" and DOCS in path.parents:
        prose = re.sub(r"^```.*?^```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S | re.M)
        prose = re.sub(r"`[^`\n]*`", "", prose)
        for m in MD_LINK.finditer(prose):
            target = m.group(1)
            if re.match(r"[a-z]+:", target) or "#" not in target:
                continue
            file, _, anchor = target.partition("#")
            page = path if not file else (path.parent / file).resolve()
            if page.suffix == ".md":
                yield prose.count("\n", 0, m.start()) + 1, page, anchor


def bad_citations(files) -> list[str]:
    generated = {(DOCS / p).resolve() for p in generated_pages()}
    cache: dict[Path, set[str]] = {}
    bad = []
    for f in files:
        for line, page, anchor in citations(f):
            where = f"{f.relative_to(ROOT)}:{line}: {page.relative_to(ROOT) if ROOT in page.parents else page}#{anchor}"
            if NUMERIC_ANCHOR.match(anchor):
                bad.append(f"{where}: a numbered anchor (cite the section's or decision's named anchor)")
            elif page.resolve() in generated:
                continue
            elif not page.exists():
                bad.append(f"{where}: no such page")
            else:
                if page not in cache:
                    cache[page] = defined_anchors(page_text(page))
                if anchor not in cache[page]:
                    bad.append(f"{where}: no such anchor")
    return bad


def numbers_cited(path: Path, text: str | None = None) -> list[str]:
    """Each line of a file that cites a section or a decision by number."""
    text = path.read_text() if text is None else text
    out = []
    for i, line in enumerate(text.splitlines(), 1):
        found = NUMBERED_SECTION.findall(line) + DECISION_ID.findall(line)
        if found:
            out.append(f"{path.name}:{i}: {', '.join(found)}: {line.strip()[:120]}")
    return out


def test_the_checks_see_what_they_must(tmp_path):
    """The checkers themselves, on text written for them: each kind of number and of
    broken anchor is found, and the allowed forms are not."""
    p = tmp_path / "x.py"
    d = "D"  # written apart, so that this file does not cite by number itself
    bad = [f"see {SECTION_SIGN}3.6", f"{SECTION_SIGN} 5 controller", f"decision {d}6", f"as {d}15a says",
           f"{d}12-3 baseline", f"study I13-{d}20", f"(formerly {d}12-3)"]
    good = ["the paper's " + SECTION_SIGN + "II.2", "a 3D view, 2D arrays", f"N{d}1 {d}_1 d1 {d}{d}"]
    text = "\n".join(bad + good)
    assert [int(s.split(":")[1]) for s in numbers_cited(p, text)] == list(range(1, len(bad) + 1))
    page = "# Title\n\n## Named {#named}\n\n## Plain heading `x`\n\n**Row**{#decision-row} text\n" \
           '<a id="html-id"></a>\n```\n# not a heading\n```\n'
    assert defined_anchors(page) == {"title", "named", "plain-heading-x", "decision-row", "html-id"}
    assert NUMERIC_ANCHOR.match("s3-6") and NUMERIC_ANCHOR.match("d15a") and NUMERIC_ANCHOR.match("d12-1")
    assert NUMERIC_ANCHOR.match("i13-d20") and not NUMERIC_ANCHOR.match("decision-cv-method")
    assert not NUMERIC_ANCHOR.match("step-accuracy") and not NUMERIC_ANCHOR.match("s")


def test_the_checks_see_a_broken_citation(tmp_path, monkeypatch):
    """A citation of a missing anchor, of a numbered anchor and of a missing page is
    reported; a good one is not."""
    mod = sys.modules[__name__]
    root = tmp_path
    (root / "docs").mkdir()
    (root / "docsgen").mkdir()
    (root / "docsgen" / "hooks.py").write_text('PAGES = {"reference/gen.md": None}\n')
    (root / "docs" / "m.md").write_text("# M\n\n## Feed-forward {#feed-forward}\n")
    code = root / "c.py"
    d = "docs/"  # written apart, so that the scan of this file does not see these citations
    code.write_text(f"# {d}m.md#feed-forward {d}m.md#feedback {d}m.md#s6-3\n"
                    f"# {d}none.md#x {d}reference/gen.md#anything\n")
    doc = root / "docs" / "p.md"
    doc.write_text("[a](m.md#feed-forward) [b](m.md#gone) [c](#local) `[d](m.md#in-code)`\n\n## Local {#local}\n")
    monkeypatch.setattr(mod, "ROOT", root)
    monkeypatch.setattr(mod, "DOCS", root / "docs")
    found = bad_citations([code, doc])
    assert [b.split(": ", 1)[1] for b in found] == [
        f"{d}m.md#feedback: no such anchor",
        f"{d}m.md#s6-3: a numbered anchor (cite the section's or decision's named anchor)",
        f"{d}none.md#x: no such page",
        f"{d}m.md#gone: no such anchor",
    ], found


def test_every_cited_anchor_exists():
    bad = bad_citations(scanned_files())
    assert not bad, "\n".join(bad)


def test_no_section_or_decision_is_cited_by_number():
    bad = [b for f in scanned_files() for b in numbers_cited(f)]
    assert not bad, "cite the named anchor instead (docs/model.md, 'Citing this page'):\n" + "\n".join(bad)


def test_every_model_section_and_decision_has_a_named_anchor():
    text = MODEL.read_text()
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    headings = re.findall(r"^#{2,6} .*$", prose, re.M)
    assert len(headings) > 40
    unnamed = [h for h in headings if not re.search(r"\{#[a-z][\w-]*\}$", h)]
    assert not unnamed, "headings without an explicit anchor:\n" + "\n".join(unnamed)
    numeric = [h for h in headings if NUMERIC_ANCHOR.match(re.search(r"\{#([\w-]+)\}$", h).group(1))]
    assert not numeric, numeric
    table = prose.split("{#decisions}", 1)[1].split("\n#", 1)[0]
    lines = [r for r in table.splitlines() if r.startswith("|")]
    cells = {len(re.findall(r"(?<!\\)\|", r)) for r in lines}
    assert len(cells) == 1, f"the decisions table's rows differ in their number of cells ({cells}): no table"
    rows = lines[2:]  # after the header and its separator
    assert len(rows) >= 30  # 19 + 1 + 4 + 6 decisions
    defined = defined_anchors(text)
    for row in rows:
        first = row.split(" | ")[0]
        m = re.search(r"\{#(decision-[\w-]+)\}|\]\(#(decision-[\w-]+)\)", first)
        assert m, f"a decision row without a decision- anchor: {row[:100]}"
        assert (m.group(1) or m.group(2)) in defined, row[:100]
    names = re.findall(r"\{#(decision-[\w-]+)\}", text)
    assert len(names) == len(set(names)), "a decision anchor defined twice"
