"""The thinking side of the intelligent instrument, and its public Python API.

Hypotheses (shape models), inference (nested sampling), inquiry (the next reading) and the
mission that closes the loop.  The names below are the API; each is loaded from its module on
first use (a module ``__getattr__``, as zenoh-python loads ``zenoh.ext``), so ``import ground``
stays light: it imports neither matplotlib nor scipy, Zenoh or MCAP.

A mission, ask/tell (lengths in cm, readings in the sensor's units)::

    from ground import Mission, MissionConfig, SceneSource, simulated_scene

    source = SceneSource(simulated_scene("circle", (12.0, 17.0, 4.0)), seed=7)
    mission = Mission(MissionConfig(seed=7))
    while (point := mission.next_point()) is not None:
        mission.tell(source.measure(*point))       # or mission.tell(x, y, value)
    print(mission.result.estimate)

or in one call: ``run_mission(MissionConfig(seed=7), source)``.

Names:

* the mission: :class:`MissionConfig`, :class:`Mission` (ask/tell), :func:`run_mission`,
  :class:`MissionResult`, :class:`Posterior`, :class:`Step`, :class:`StepRecorder`,
  :class:`MissionObserver`;
* readings: :class:`Measurement`, :class:`ReadingSource` (the seam: ``measure(x_cm, y_cm)``),
  :class:`SceneSource` (the simulator), :func:`simulated_scene`, :func:`prior_scene`;
* the science: :class:`Levels`, :class:`Field`, :class:`Model`, :class:`Circle`,
  :class:`Square`, :func:`make_model`, :func:`register_model` (a new shape),
  :func:`run_nested`, :class:`NestedResult`, :class:`InquiryConfig`;
* figures: :func:`figure2` (the paper's Figure 2 for one step; needs matplotlib).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    "MissionConfig": "ground.mission.config",
    "Mission": "ground.mission.loop",
    "MissionObserver": "ground.mission.loop",
    "MissionResult": "ground.mission.loop",
    "Posterior": "ground.mission.loop",
    "Step": "ground.mission.loop",
    "StepRecorder": "ground.mission.loop",
    "run_mission": "ground.mission.loop",
    "Measurement": "ground.mission.sources",
    "ReadingSource": "ground.mission.sources",
    "SceneSource": "ground.mission.sources",
    "prior_scene": "ground.mission.sources",
    "simulated_scene": "ground.mission.sources",
    "Circle": "ground.science.models",
    "Field": "ground.science.models",
    "Levels": "ground.science.models",
    "Model": "ground.science.models",
    "Square": "ground.science.models",
    "make_model": "ground.science.models",
    "register_model": "ground.science.models",
    "NestedResult": "ground.science.nested",
    "run_nested": "ground.science.nested",
    "InquiryConfig": "ground.science.inquiry",
    "figure2": "ground.views.plots",
}

__all__ = [
    "Circle", "Field", "InquiryConfig", "Levels", "Measurement", "Mission", "MissionConfig",
    "MissionObserver", "MissionResult", "Model", "NestedResult", "Posterior", "ReadingSource",
    "SceneSource", "Square", "Step", "StepRecorder", "figure2", "make_model", "prior_scene",
    "register_model", "run_mission", "run_nested", "simulated_scene",
]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the names load on first use
    from ground.mission.config import MissionConfig
    from ground.mission.loop import (
        Mission,
        MissionObserver,
        MissionResult,
        Posterior,
        Step,
        StepRecorder,
        run_mission,
    )
    from ground.mission.sources import (
        Measurement,
        ReadingSource,
        SceneSource,
        prior_scene,
        simulated_scene,
    )
    from ground.science.inquiry import InquiryConfig
    from ground.science.models import (
        Circle,
        Field,
        Levels,
        Model,
        Square,
        make_model,
        register_model,
    )
    from ground.science.nested import NestedResult, run_nested
    from ground.views.plots import figure2


def __getattr__(name: str) -> Any:
    """Load a public name from its module on first use (then it is a plain attribute)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'ground' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
