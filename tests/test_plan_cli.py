"""The command lines of contingent plans (issue 13): ``ii mission --plan-depth``/``--edge-lag``
refusals and ``ii bench plan`` (each a real ``ii`` process)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

II = [sys.executable, "-m", "ground"]


@pytest.mark.slow
def test_ii_bench_plan_prints_the_extension_figures_and_refuses_a_bad_depth(tmp_path) -> None:
    out = tmp_path / "plan.json"
    p = subprocess.run([*II, "bench", "plan", "--scenes", "1", "--depth", "3", "--tolerance",
                        "0.8", "--n-live", "80", "--json", str(out)], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "plan depth 3" in p.stdout and "\nall: " in p.stdout
    rows = json.loads(out.read_text())["rows"]
    assert rows and all(r["plan_cpu_s"] >= 0 and r["new"] <= r["nodes"] for r in rows)
    if any(r["kind"] == "extension" and r["new"] == 4 for r in rows):
        assert "extensions of 4 leaves" in p.stdout
    p = subprocess.run([*II, "bench", "plan", "--depth", "1"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stderr.strip() == "ii bench plan: --depth must be 2 to 12, got 1"


def test_a_bad_plan_depth_or_edge_lag_is_one_line_and_exit_code_2(tmp_path) -> None:
    for args, says in ((["--plan-depth", "0"], "--plan-depth must be 1 to 12 or auto, got '0'"),
                       (["--plan-depth", "x"], "--plan-depth must be 1 to 12 or auto, got 'x'"),
                       (["--plan-depth", "2", "--edge-lag", "0"],
                        "--edge-lag must be >= 1 reading, got 0")):
        p = subprocess.run([*II, "mission", "--inproc", "--no-log",
                            *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert p.returncode == 2 and p.stderr.strip() == f"ii mission: {says}", p.stderr
        assert list(tmp_path.iterdir()) == []
