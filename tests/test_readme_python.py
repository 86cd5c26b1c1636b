"""README's "## Python" section runs as written: its ```python blocks, concatenated in
order, in a new process whose working directory is a temporary one (outside the
source tree, with the installed neuroelbow)."""

import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def python_section(text: str) -> str:
    """The text of the "## Python" section, up to the next level-2 heading."""
    m = re.search(r"^## Python[ \t]*\n(.*?)(?=^## |\Z)", text, re.S | re.M)
    assert m, 'README.md has no "## Python" section'
    return m.group(1)


def python_blocks(section: str) -> list[str]:
    return re.findall(r"^```python[ \t]*\n(.*?)^```[ \t]*$", section, re.S | re.M)


def test_blocks_are_found():
    """The extraction itself: every ```python block of the section, in order, and no other."""
    text = ("## Command line\n```python\nnot_this()\n```\n## Python\ntext\n```python\na = 1\n```\n"
            "```sh\nnot_this\n```\n```python\nb = a + 1\n```\n## Viewing recordings\n```python\nnor_this()\n```\n")
    assert python_blocks(python_section(text)) == ["a = 1\n", "b = a + 1\n"]


def test_readme_python_section_runs(tmp_path):
    blocks = python_blocks(python_section(README.read_text()))
    assert len(blocks) >= 4, f"expected the walk-through's blocks, found {len(blocks)}"
    script = tmp_path / "readme_python.py"
    script.write_text("\n".join(f"# --- README block {i + 1}\n{b}" for i, b in enumerate(blocks)))
    env = dict(os.environ, RERUN_ANALYTICS="false", MPLBACKEND="Agg")
    p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, f"README's Python blocks failed (exit {p.returncode}):\n{p.stdout}\n{p.stderr}"
