"""The Python examples run as written: README's "## Python" section and every page of
the user guide (docs/guide/*.md), each page's ```python blocks concatenated in order, in
a new process whose working directory is a temporary one (outside the source tree, with
the installed neuroelbow)."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
GUIDE = sorted((ROOT / "docs" / "guide").glob("*.md"))


def python_section(text: str) -> str:
    """The text of the "## Python" section, up to the next level-2 heading."""
    m = re.search(r"^## Python[ \t]*\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, 'README.md has no "## Python" section'
    return m.group(1)


def python_blocks(section: str) -> list[str]:
    """Every ```python block, its indentation removed (a block may sit in a list item)."""
    out = []
    for indent, body in re.findall(r"^([ \t]*)```python[ \t]*\n(.*?)^\1```[ \t]*$", section, re.S | re.M):
        out.append("".join(line[len(indent):] + "\n" for line in body.splitlines()))
    return out


def run_blocks(blocks, tmp_path, what):
    script = tmp_path / "blocks.py"
    script.write_text("\n".join(f"# --- {what}, block {i + 1}\n{b}" for i, b in enumerate(blocks)))
    env = dict(os.environ, RERUN_ANALYTICS="false", MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, f"{what}'s Python blocks failed (exit {p.returncode}):\n{p.stdout}\n{p.stderr}"


def test_blocks_are_found():
    """The extraction itself: every ```python block of the section, in order, and no other."""
    text = ("## Command line\n```python\nnot_this()\n```\n## Python\ntext\n```python\na = 1\n```\n"
            "```sh\nnot_this\n```\n* an item\n\n    ```python\n    b = a + 1\n    ```\n"
            "## Viewing recordings\n```python\nnor_this()\n```\n")
    assert python_blocks(python_section(text)) == ["a = 1\n", "b = a + 1\n"]


def test_readme_python_section_runs(tmp_path):
    blocks = python_blocks(python_section(README.read_text()))
    assert blocks, "README's Python section has no ```python block"
    run_blocks(blocks, tmp_path, "README")


def test_the_guide_has_the_walk_through():
    blocks = python_blocks((ROOT / "docs" / "guide" / "python.md").read_text())
    assert len(blocks) >= 4, f"expected the walk-through's blocks, found {len(blocks)}"


@pytest.mark.slow
@pytest.mark.parametrize("page", [p for p in GUIDE if "```python" in p.read_text()], ids=lambda p: p.name)
def test_guide_python_blocks_run(page, tmp_path):
    run_blocks(python_blocks(page.read_text()), tmp_path, f"docs/guide/{page.name}")
