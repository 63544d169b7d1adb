"""What a mission leaves behind besides its result: the MCAP mission log, the live Foxglove view,
the summary JSON and the Figure 2 panels, chosen by one :class:`OutputConfig`.

:class:`MissionOutputs` opens the log and the live view before the mission (their observers go
first in the mission's observer list); :func:`write_outputs` writes the summary and figures
after it.  Every :class:`ground.logs.missionlog.MissionLogWriter` of ``ii mission`` and
``ii ground`` is made here (:class:`MissionOutputs`, :func:`resume_log`).  Lengths in cm, times
in seconds.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from ground.logs.missionlog import MissionLog, MissionLogWriter, default_log_path, new_mission_id
from ground.mission.config import MissionConfig
from ground.mission.loop import MissionResult, Step
from ground.mission.summary import build_summary, write_summary
from ground.records import LOG_DIR
from ground.views.display import FoxgloveChannels


@dataclass(frozen=True)
class OutputConfig:
    """The outputs of one mission (``ii mission`` / ``ii ground`` output and log options).

    summary: write the mission summary (versioned JSON) here (``--summary``).
    plot_dir: write Figure 2 panels and ``convergence.png`` here (``--plot``).
    plot_steps: readings counts of the steps to draw (``--plot-steps``; None: a few telling
        ones).
    progress: print one progress line per step (False: ``--quiet``).
    write_log: write an MCAP mission log (False: ``--no-log``).
    log_path: the log's path (``--log``; None: a new file under ``log_dir`` named by UTC time
        and mission id).
    log_dir: directory of the default log file (``--log-dir``).
    foxglove: serve the display channels live to Foxglove over WebSocket (``--foxglove``).
    foxglove_host, foxglove_port: address of that server (port 0 picks a free one).
    foxglove_wait_s: wait up to this long for a viewer to subscribe before starting.
    foxglove_linger_s: keep serving this long after the mission (the report and files are
        written first).
    plot_combined: also the six-panel ``figure2_combined.png`` (``--plot-combined``).
    strict: exit code :data:`EXIT_NOT_CONVERGED` when the mission did not converge
        (``--strict``; :func:`exit_code`).
    """

    summary: Path | None = None
    plot_dir: Path | None = None
    plot_steps: tuple[int, ...] | None = None
    progress: bool = True
    write_log: bool = True
    log_path: Path | None = None
    log_dir: Path = Path(LOG_DIR)
    foxglove: bool = False
    foxglove_host: str = "127.0.0.1"
    foxglove_port: int = 8765
    foxglove_wait_s: float = 0.0
    foxglove_linger_s: float = 0.0
    strict: bool = False
    plot_combined: bool = False


EXIT_NOT_CONVERGED = 3
"""Exit code of a mission that ran but did not converge, with ``--strict``."""


def exit_code(result: MissionResult, outputs: OutputConfig) -> int:
    """The exit code of a mission that ran: 0, or :data:`EXIT_NOT_CONVERGED` with
    ``outputs.strict`` when it did not converge (said on stderr)."""
    if outputs.strict and not result.converged:
        print(f"not converged ({result.stop_reason}): exit code {EXIT_NOT_CONVERGED} "
              "(--strict)", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def _described(scene: Any) -> dict[str, Any] | None:
    """A scene's plain description (a :class:`sim.scene.Scene`, a description, or None)."""
    if scene is None or isinstance(scene, Mapping):
        return None if scene is None else dict(scene)
    return scene.describe()


def resume_log(path: str | Path) -> tuple[MissionLogWriter, MissionLog]:
    """Reopen the (possibly truncated) mission log at ``path`` to continue its mission
    (:meth:`MissionLogWriter.resume`): the writer, for :class:`MissionOutputs`'s ``writer``, and
    the log read."""
    return MissionLogWriter.resume(path, channels=[FoxgloveChannels()])


class MissionOutputs:
    """The log writer and live view of one mission, as ``outputs`` says.

    ``config``: the mission config; :attr:`config` is it with a mission id (one is made if it
    had none).  ``scene``: the true scene (a :class:`sim.scene.Scene` or its description), for
    the log and the live view.  ``context``: plain data recorded in the log's config record.
    ``writer``: an already open log (:func:`resume_log`'s) to use as is instead of opening a new
    file (``outputs.write_log`` is then not looked at).

    :attr:`observers`: put them first in the mission's observer list (the log fsyncs each
    reading before later observers run); :meth:`close` after the mission prints the log's path.
    """

    def __init__(self, outputs: OutputConfig, config: MissionConfig, scene: Any = None,
                 context: dict[str, Any] | None = None,
                 writer: MissionLogWriter | None = None) -> None:
        if config.mission_id is None:
            config = dataclasses.replace(config, mission_id=new_mission_id())
        self.config = config
        self.observers: list[Any] = []
        self.writer: MissionLogWriter | None = None
        self.live: Any = None
        scene_d = _described(scene)
        if writer is not None:
            writer.close_on_finish = False  # close() does it, after the runtime's last message
            self.writer = writer
            self.observers.append(writer)
        elif outputs.write_log:
            path = outputs.log_path or default_log_path(config.mission_id, outputs.log_dir)
            self.writer = MissionLogWriter(path, scene=scene_d, context=context,
                                           close_on_finish=False, channels=[FoxgloveChannels()])
            self.observers.append(self.writer)
        if outputs.foxglove:
            from ground.views.live import LiveDisplay  # websockets: only when serving

            self.live = LiveDisplay(outputs.foxglove_host, outputs.foxglove_port,
                                    wait_for_subscriber=outputs.foxglove_wait_s,
                                    linger=outputs.foxglove_linger_s, scene=scene_d)
            print(f"live view: open Foxglove, connect to {self.live.url}", file=sys.stderr)
            self.observers.append(self.live)

    def close(self) -> None:
        """Finish the log (if the mission did not) and print its path, then stop the live view
        (after its linger: the log is complete while the view lingers)."""
        if self.writer is not None:
            self.writer.close()
            print(f"mission log: {self.writer.path}", flush=True)
        if self.live is not None:
            if not self.live.closed and self.live.linger_s > 0:
                print(f"live view: serving {self.live.linger_s:g} s more at {self.live.url}",
                      file=sys.stderr, flush=True)
            self.live.close()


def write_outputs(outputs: OutputConfig, config: MissionConfig, result: MissionResult,
                  steps: Sequence[Step], scene: Any = None, stream: TextIO | None = None) -> None:
    """After a mission: the summary JSON (``outputs.summary``) and Figure 2 panels
    (``outputs.plot_dir``, ``outputs.plot_steps``), each path printed to ``stream`` (default
    stdout).  ``scene``: the true scene (a :class:`sim.scene.Scene` or its description)."""
    out = stream or sys.stdout
    if outputs.summary:
        path = write_summary(outputs.summary, build_summary(result, scene))
        print(f"summary: {path}", file=out)
    if outputs.plot_dir:
        from ground.views.plots import caption_of, mission_figures  # matplotlib: on demand

        readings = [(*m.point, m.value) for m in result.measurements]
        which = None if outputs.plot_steps is None else list(outputs.plot_steps)
        missing = sorted(set(which or ()) - {int(st.n) for st in steps})
        if missing:
            print(f"warning: --plot-steps {','.join(map(str, missing))}: no such step (the "
                  f"mission stopped after {result.n_measurements} readings)", file=sys.stderr)
        paths = mission_figures(
            list(steps), readings, outputs.plot_dir, field=(config.field.x, config.field.y),
            truth=_described(scene),
            levels={"d_white": config.levels.d_white, "d_black": config.levels.d_black},
            tolerance=config.tolerance_cm, which=which, combined=outputs.plot_combined,
            caption=caption_of(_described(scene) or config.scene, config.seed,
                               config.mission_id),
            calibration=[bool((m.extras or {}).get("calibration")) for m in result.measurements],
        )
        print(f"figures: {', '.join(str(p) for p in paths)}", file=out)


__all__ = ["EXIT_NOT_CONVERGED", "MissionOutputs", "OutputConfig", "exit_code", "resume_log",
           "write_outputs"]
