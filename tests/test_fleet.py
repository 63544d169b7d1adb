"""A fleet: one ground process runs missions for three simulated edges at once, through two
meshed routers (a router per site), and each mission is as good as alone.

"As good as alone": for the same seed and scene, each instrument's mission takes exactly the
readings (same points, same values, same count) that the same mission takes alone in process
(``ii mission --inproc``) -- the runtime adds no reading, loses none and changes no decision.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from runtimeutil import (
    FAST,
    PYTHON,
    Proc,
    edge_argv,
    env,
    exactly_once,
    free_endpoint,
    ground_argv,
    processes,
    router_argv,
)

pytestmark = pytest.mark.slow

FLEET = {  # instrument -> its simulated scene (cm); one ground --seed for all
    "alpha": "circle:11,16,4.5",
    "bravo": "circle:7,20,3.5",
    "charlie": "circle:13,10,5",
}
SEED = 5
TOL = ["--tolerance", "0.5"]


def _alone(tmp: Path, name: str, scene: str, seed: int) -> dict:
    out = tmp / f"alone.{name}.json"
    subprocess.run([PYTHON, "-m", "ground", "mission", "--inproc", "--no-log", "--quiet",
                    "--scene", scene, "--seed", str(seed), *FAST, *TOL, "--summary", str(out)],
                   check=True, env=env(), cwd=tmp, capture_output=True, timeout=300)
    return json.loads(out.read_text())


def test_one_ground_serves_three_edges_through_meshed_routers(tmp_path: Path) -> None:
    site_ground = free_endpoint()
    site_edges = free_endpoint()
    seed = SEED
    alone = {n: _alone(tmp_path, n, scene, seed) for n, scene in FLEET.items()}
    with processes() as procs:
        r1 = Proc("router-ground-site", router_argv(site_ground))
        procs.append(r1)
        r1.wait_for("router ready")
        r2 = Proc("router-edge-site", router_argv(site_edges, "--connect", site_ground))
        procs.append(r2)
        r2.wait_for("router ready")
        for name, scene in FLEET.items():
            e = Proc(f"edge-{name}", edge_argv(site_edges, tmp_path / f"{name}.journal",
                                               instrument=name, scene=scene, seed=seed))
            procs.append(e)
        g = Proc("ground", ground_argv(
            site_ground, instrument=list(FLEET), scene=None, seed=seed,
            extra=[*TOL, "--mission-id", "fleet", "--log", str(tmp_path / "m.mcap"),
                   "--summary", str(tmp_path / "s.json"), "--stats",
                   str(tmp_path / "stats.json")]), cwd=tmp_path)
        procs.append(g)
        assert g.wait(300) == 0, g.tail()
        for name in FLEET:  # every instrument's progress went through, prefixed
            assert any(ln.startswith(f"[{name}] [") for ln in g.err), g.tail()
        assert all(p.alive() for p in procs if p is not g)
    stats = json.loads((tmp_path / "stats.json").read_text())
    for name in FLEET:
        got = json.loads((tmp_path / f"s.{name}.json").read_text())
        ref = alone[name]
        assert got["n_measurements"] == ref["n_measurements"], name
        for a, b in zip(got["measurements"], ref["measurements"], strict=True):
            assert a["x"] == pytest.approx(b["x"], abs=1e-9)
            assert a["value"] == pytest.approx(b["value"], abs=1e-9)
        assert got["converged"] == ref["converged"]
        exactly_once(tmp_path / f"{name}.journal", tmp_path / f"m.{name}.mcap",
                     f"fleet-{name}", expected=ref["n_measurements"])
        assert stats[name]["foreign"] == 0  # instrument keys keep the missions apart
        assert stats[name]["readings"] == ref["n_measurements"]
