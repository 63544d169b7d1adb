"""README's first Python block and every script under examples/ run as written (after
zenoh-python's tests/examples_check.py: each in its own interpreter, checking the exit status
and the line it should print)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"

# what each example prints when it worked (a new example adds its line here)
EXPECTED = {
    "hand_held.py": r"^result: converged after \d+ readings: x0=",
    "figure2.py": r"^saved 2 figures in ",
}
README_EXPECTED = r"^converged after \d+ readings$"


def readme_python_block() -> str:
    """The first ```python block of README's "Python API" section."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index("\n## Python API\n")
    end = text.find("\n## ", start + 1)
    section = text[start:end if end > 0 else None]
    m = re.search(r"^```python\n(.*?)^```", section, re.S | re.M)
    assert m, "README's Python API section has no ```python block"
    return m.group(1)


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    # TMPDIR: whatever a script puts in a temporary folder lands in the test's own tmp_path
    env = {**os.environ, "TMPDIR": str(cwd), "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
                          stdin=subprocess.DEVNULL)


def _check(proc: subprocess.CompletedProcess, expected: str, name: str) -> None:
    assert proc.returncode == 0, f"{name} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    assert re.search(expected, proc.stdout, re.M), f"{name} printed:\n{proc.stdout[-3000:]}"


def test_every_example_has_its_expected_line() -> None:
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(EXPECTED)


@pytest.mark.slow
def test_readme_python_block_finishes_a_simulated_mission(tmp_path: Path) -> None:
    script = tmp_path / "readme_block.py"
    script.write_text(readme_python_block(), encoding="utf-8")
    _check(_run([sys.executable, str(script)], tmp_path), README_EXPECTED, "README block")


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_example_runs_and_prints_its_result(name: str, tmp_path: Path) -> None:
    proc = _run([sys.executable, str(EXAMPLES / name)], tmp_path)
    _check(proc, EXPECTED[name], name)
    if name == "figure2.py":
        out = Path(re.search(r"^saved 2 figures in (.+)$", proc.stdout, re.M).group(1))
        assert out.is_relative_to(tmp_path)
        assert sorted(p.suffix for p in out.iterdir()) == [".png", ".png"]
