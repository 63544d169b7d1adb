"""The public Python API: ``ground``'s curated names, loaded lazily."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import ground

HEAVY = ("matplotlib", "scipy", "zenoh", "mcap")
REQUIRED = {
    "MissionConfig", "Mission", "run_mission", "MissionResult", "Measurement", "ReadingSource",
    "SceneSource", "simulated_scene", "prior_scene", "figure2", "Levels", "Field", "Circle",
    "Square", "make_model", "run_nested",
}


def _modules_after(code: str) -> list[str]:
    """The heavy modules loaded in a fresh interpreter after running ``code``."""
    probe = (f"import sys\n{code}\nimport json\n"
             f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_ground_loads_no_heavy_dependency() -> None:
    assert _modules_after("import ground") == []


def test_the_mission_names_load_without_matplotlib_zenoh_or_mcap() -> None:
    loaded = _modules_after("from ground import Mission, MissionConfig, run_mission, Levels")
    assert not {"matplotlib", "zenoh", "mcap"} & set(loaded)


def test_the_public_names_are_curated_and_all_resolve() -> None:
    assert REQUIRED <= set(ground.__all__)
    assert len(ground.__all__) == len(set(ground.__all__))
    for name in ground.__all__:
        obj = getattr(ground, name)
        assert obj is not None and obj.__name__ == name
        assert name in dir(ground)
    from ground.mission.loop import Mission

    assert ground.Mission is Mission
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        _ = ground.nonesuch
    assert ground.__version__


def test_star_import_gives_exactly_the_public_names() -> None:
    ns: dict = {}
    exec("from ground import *", ns)
    assert set(ns) - {"__builtins__"} == set(ground.__all__)
