"""Long work shows where it is: ``ii replay`` and ``ii report`` per step or figure, ``ii bench
measurements`` per scene (in place on a terminal, one line per item when piped), the mission's
confirming run and final evidences before they start; the bench's columns line up and its
per-scene lines show numbers, not Python dicts."""

from __future__ import annotations

import fcntl
import io
import os
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

from ground.logs.writer import MissionLogWriter
from ground.mission.config import MissionConfig
from ground.mission.loop import run_mission
from ground.mission.sources import SceneSource, simulated_scene
from ground.views.console import Progress, ProgressPrinter

II = [sys.executable, "-m", "ground"]
REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A real mission log (5 readings) and its number of steps."""
    path = tmp_path_factory.mktemp("progress") / "m.mcap"
    scene = simulated_scene("circle", (12.0, 17.0, 4.0))
    config = MissionConfig(seed=5, max_measurements=5, n_live=60, confirm_n_live=0)
    with MissionLogWriter(path, scene=scene.describe(), fsync=False) as w:
        run_mission(config, SceneSource(scene, seed=5), [w])
    return path, 6


def test_progress_is_one_line_per_item_when_piped_and_one_line_in_place_on_a_terminal() -> None:
    piped = io.StringIO()
    p = Progress("replay", 3, piped, unit="step", tty=False)
    for n in range(3):
        p.item(f"({n} readings)")
    p.close("done")
    assert piped.getvalue().splitlines() == [
        "replay: step 1/3 (0 readings)", "replay: step 2/3 (1 readings)",
        "replay: step 3/3 (2 readings)", "replay: done"]
    term = io.StringIO()
    p = Progress("replay", 3, term, unit="step", tty=True)
    for n in range(3):
        p.item(f"({n} readings)")
    p.close()
    text = term.getvalue()
    assert text.count("\n") == 1 and text.endswith("replay: step 3/3 (2 readings)\n")
    assert text.count("\r\x1b[K") == 3


def test_ii_replay_and_report_show_each_step_and_figure_when_piped(log, tmp_path: Path) -> None:
    path, steps = log
    p = subprocess.run([*II, "replay", str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("replay: step")]
    assert lines == [f"replay: step {i}/{steps} ({i - 1} readings)" for i in range(1, steps + 1)]
    assert "OK: replay reproduces the log" in p.stdout
    quiet = subprocess.run([*II, "replay", str(path), "--quiet"], capture_output=True,
                           text=True, timeout=120)
    assert quiet.returncode == 0 and quiet.stderr == ""
    p = subprocess.run([*II, "report", str(path), "--out", str(tmp_path / "r")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    figs = re.findall(r"^report: figure (\d+)/(\d+) (\S+\.png)$", p.stderr, re.MULTILINE)
    assert figs and [int(i) for i, _t, _f in figs] == list(range(1, len(figs) + 1))
    assert {t for _i, t, _f in figs} == {str(len(figs))} and figs[-1][2] == "convergence.png"


def _stderr_on_a_terminal(argv: list[str], columns: int = 200) -> tuple[int, str, str]:
    """Run ``argv`` with stderr on a pseudo-terminal ``columns`` wide and stdout piped: exit
    code, what the terminal showed, stdout."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, columns, 0, 0))
    try:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=slave, text=True)
        os.close(slave)
        out = b""
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the terminal's other end is closed
                break
            if not chunk:
                break
            out += chunk
        stdout = proc.stdout.read() if proc.stdout else ""
        code = proc.wait(timeout=120)
    finally:
        os.close(master)
    return code, out.decode(), stdout


def test_ii_replay_on_a_terminal_rewrites_one_line(log) -> None:
    path, steps = log
    code, text, _out = _stderr_on_a_terminal([*II, "replay", str(path)])
    assert code == 0
    assert text.count("\r\x1b[K") == steps
    assert f"replay: step {steps}/{steps} ({steps - 1} readings)" in text
    assert text.replace("\r\n", "\n").count("\n") == 1  # one line left standing


MISSION = [*II, "mission", "--inproc", "--seed", "3", "--no-log", "--max-measurements", "6",
           "--n-live", "60"]


def test_ii_mission_on_a_terminal_rewrites_its_step_line_in_place() -> None:
    code, text, out = _stderr_on_a_terminal(MISSION, columns=100)
    assert code == 0 and "mission not converged after 6 readings" in out
    text = text.replace("\r\n", "\n")
    lines = text.split("\n")
    assert lines[0].startswith("scene: circle") and lines[-1] == ""
    # the scene line, then one line rewritten for each step and the long work, left standing
    assert len(lines) == 3, lines
    shown = lines[1].split("\r\x1b[K")
    assert shown[0] == ""
    steps = [s for s in shown if re.match(r"\[ *\d+ readings\] circle", s)]
    assert [int(re.match(r"\[ *(\d+)", s).group(1)) for s in steps] == list(range(7))
    assert any(s == "[  6 readings] evidence of square ..." for s in shown)
    assert "stop: max_measurements" in shown[-1]
    assert all(len(s) <= 100 for s in shown)  # cut to the terminal's width: no wrapped rows


def test_ii_mission_piped_prints_one_line_per_step() -> None:
    p = subprocess.run(MISSION, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "\r" not in p.stderr and "\x1b" not in p.stderr
    steps = re.findall(r"^\[ *(\d+) readings\] circle .*\| (?:next|stop)", p.stderr,
                       re.MULTILINE)
    assert [int(n) for n in steps] == list(range(7))


def test_the_confirming_run_and_final_evidences_say_they_start() -> None:
    out = io.StringIO()
    config = MissionConfig(seed=2, n_live=60, confirm_n_live=120, confirm_margin=1.0,
                           max_measurements=40)
    result = run_mission(config, SceneSource(simulated_scene("circle", (12.0, 17.0, 5.0)),
                                             seed=2), [ProgressPrinter(out)])
    lines = out.getvalue().splitlines()
    n = result.n_measurements
    confirm = f"[{n:3d} readings] confirming the stop: nested sampling with 120 live points ..."
    assert confirm in lines, lines[-4:]
    evidence = f"[{n:3d} readings] evidence of square ..."
    assert lines.index(confirm) < lines.index(evidence) < len(lines) - 1
    assert lines[-1].startswith(f"[{n:3d} readings] circle") and "stop: " in lines[-1]


def test_the_bench_lines_up_its_columns_and_shows_numbers_per_scene() -> None:
    argv = [*II, "bench", "measurements", "--scenes", "2", "--strategies", "ours-nostop,ours",
            "--n-live", "60", "--max-measurements", "6"]
    p = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    scene_lines = [ln for ln in p.stdout.splitlines() if " scene " in ln]
    assert len(scene_lines) == 4
    assert all("{" not in ln and re.search(r" bits=\d+\.\d\d( |$)", ln) for ln in scene_lines)
    assert len({ln.index(" scene ") for ln in scene_lines}) == 1
    lines = p.stdout.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("strategy"))
    table = lines[head:head + 3]
    for col in ("median", "conv", "s/step", "b/read"):
        end = table[0].index(col) + len(col)
        assert all(row[end - 1] != " " and (len(row) == end or row[end] == " ")
                   for row in table[1:]), (col, table)
    quiet = subprocess.run([*argv, "--quiet"], capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0, quiet.stderr
    assert re.findall(r"^bench ours: scene (\d)/2", quiet.stderr, re.MULTILINE) == ["1", "2"]
    assert " scene " not in quiet.stdout
