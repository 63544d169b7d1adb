"""Foxglove display channels of a mission, built from plain mission data.

Both the MCAP log and the live WebSocket server (:mod:`ground.views.live`) write the same
:class:`DisplayMessage` objects: a foxglove-sdk message type encoded with its own protobuf schema
(``foxglove.SceneUpdate``, ``foxglove.Grid``, ``foxglove.FrameTransforms``,
``foxglove.JointStates``) or a JSON map, with its JSON Schema, for Foxglove's Plot panel.  The
log gets them from :class:`FoxgloveChannels`, a plug-in of the log writer
(``MissionLogWriter(path, channels=[FoxgloveChannels()])``, see
:class:`ground.logs.writer.LogChannels`): the logs do not import the views.

Topics (frame ``field``: origin at the field's (0, 0) corner, x along the 20 cm side, y along the
30 cm side, z up; **Foxglove works in metres, so every length here is cm / 100**):

* ``/display/field`` SceneUpdate -- the black field;
* ``/display/truth`` SceneUpdate -- the true shape, when the configuration knows it (simulation);
* ``/display/hypotheses`` SceneUpdate -- outlines of the K posterior hypotheses and of the
  posterior mean, every step;
* ``/display/readings`` SceneUpdate -- every reading so far, a sphere shaded by its value;
* ``/display/next`` SceneUpdate -- the point chosen for the next reading;
* ``/display/plan`` SceneUpdate -- the step's contingent plan (``--plan-depth`` > 1): a sphere
  per planned point below the root (more opaque the likelier the walk gets there) and a line
  from each node to its children; deleted when a step makes no plan;
* ``/display/entropy`` Grid -- entropy of the predicted reading over the candidate grid (float32
  field ``entropy``, nats or bits as the inquiry reports them); candidates that do not lie on a
  regular lattice are drawn instead as coloured cubes on ``/display/entropy_points``;
* ``/display/arm`` FrameTransforms -- ``field`` -> ``sensor`` at the point of the last reading;
* ``/display/joints`` JointStates -- the arm's joint angles (radians) when the reading has them;
* ``/plot/posterior`` and ``/plot/reading`` JSON -- numbers for the Plot panel
  (:class:`ground.records.PlotPosterior`, :class:`ground.records.PlotReading`), each channel
  with its JSON Schema (encoding ``jsonschema``, :data:`ground.logs.schemas.PLOT_SCHEMAS`).

The topic names are :mod:`ground.records`'.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from foxglove import messages as fm

from ground.logs.schemas import plot_schema
from ground.records import (
    D_BLACK,
    D_WHITE,
    FIELD_X,
    FIELD_Y,
    K_HYPOTHESES,
    TOPIC_ARM,
    TOPIC_ENTROPY,
    TOPIC_ENTROPY_POINTS,
    TOPIC_FIELD,
    TOPIC_HYPOTHESES,
    TOPIC_JOINTS,
    TOPIC_NEXT,
    TOPIC_PLAN,
    TOPIC_PLOT_POSTERIOR,
    TOPIC_PLOT_READING,
    TOPIC_READINGS,
    TOPIC_TRUTH,
    MissionConfigRecord,
    ReadingRecord,
    SceneRecord,
    StepRecord,
    plan_nodes,
    reading_point,
)
from ground.science.models import MODELS

CM = 0.01
"""Metres per cm (Foxglove's unit of length is the metre)."""

FRAME = "field"
SENSOR_FRAME = "sensor"


@dataclass(frozen=True)
class DisplayMessage:
    """One display message: topic, schema (name, encoding, bytes) and the encoded message."""

    topic: str
    schema_name: str  # "" for schemaless JSON
    schema_encoding: str  # "protobuf" for foxglove types, "jsonschema" for the plot channels
    schema_data: bytes
    message_encoding: str  # "protobuf" or "json"
    data: bytes


_SCHEMAS: dict[type, tuple[str, str, bytes]] = {}


def encode(topic: str, msg: Any) -> DisplayMessage:
    """Wrap a foxglove-sdk message (or a JSON-able map) as a :class:`DisplayMessage`."""
    if isinstance(msg, dict):
        name, data = plot_schema(topic) or ("", b"")
        return DisplayMessage(topic, name, "jsonschema" if name else "", data, "json",
                              json.dumps(msg, allow_nan=False, default=float).encode())
    cls = type(msg)
    if cls not in _SCHEMAS:
        s = cls.get_schema()
        _SCHEMAS[cls] = (s.name, s.encoding, bytes(s.data))
    name, enc, data = _SCHEMAS[cls]
    return DisplayMessage(topic, name, enc, data, "protobuf", msg.encode())


# --------------------------------------------------------------------------- small builders


def _color(r: float, g: float, b: float, a: float = 1.0) -> fm.Color:
    return fm.Color(r=float(r), g=float(g), b=float(b), a=float(a))


def _pose(x_cm: float = 0.0, y_cm: float = 0.0, z_m: float = 0.0, yaw_deg: float = 0.0) -> fm.Pose:
    h = math.radians(yaw_deg) / 2.0
    return fm.Pose(
        position=fm.Vector3(x=x_cm * CM, y=y_cm * CM, z=z_m),
        orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(h), w=math.cos(h)),
    )


def _stamp(t_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)


def outlines(model: str, theta: np.ndarray, n: int = 24) -> np.ndarray | None:
    """Outlines of hypotheses ``theta`` (K, d) as (K, k, 2) points in cm, drawn by the registered
    model class (:meth:`ground.science.models.Model.outlines`; ``circle``: k = ``n`` points,
    ``square``: its 4 corners); None for an unknown model or too few parameters.
    """
    cls = MODELS.get(model)
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    if cls is None:
        return None
    shape = cls()
    if theta.shape[1] < shape.ndim:
        return None
    return shape.outlines(theta, n)


def outline(model: str, theta: Sequence[float], n: int = 48) -> np.ndarray | None:
    """Outline of one hypothesis as (k, 2) points in cm, or None for an unknown model."""
    out = outlines(model, np.asarray(theta, dtype=float)[None, :], n)
    return None if out is None else out[0]


def _points(xy: np.ndarray, z: float = 0.001) -> list[fm.Point3]:
    """(m, 2) cm -> foxglove points in metres at height ``z`` m."""
    m = np.asarray(xy, dtype=float).reshape(-1, 2) * CM
    return [fm.Point3(x=px, y=py, z=z) for px, py in m.tolist()]


def _loops(polys: np.ndarray, thickness: float, color: fm.Color) -> fm.LinePrimitive:
    """Closed polygons (K, k, 2) in cm as one indexed LineList primitive."""
    kk, k = polys.shape[0], polys.shape[1]
    ring = np.stack([np.arange(k), (np.arange(k) + 1) % k], axis=1).ravel()
    idx = (np.arange(kk)[:, None] * k + ring[None, :]).ravel()
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=thickness,
                            scale_invariant=True, points=_points(polys), color=color,
                            indices=idx.tolist())


def _gray(value: float, lo: float, hi: float) -> fm.Color:
    u = 0.5 if hi == lo else min(1.0, max(0.0, (value - lo) / (hi - lo)))
    return _color(u, u, u, 1.0)


def _viridis_like(u: float) -> fm.Color:
    """A blue -> green -> yellow ramp for u in [0, 1]."""
    u = min(1.0, max(0.0, u))
    blue = 0.33 + 0.2 * math.sin(math.pi * u) - 0.2 * u
    return _color(0.27 + 0.72 * u, 0.9 * u**0.8, blue, 0.8)


# --------------------------------------------------------------------------- lookup in plain data


def _first(d: dict | None, *keys: str, default: Any = None) -> Any:
    if not isinstance(d, dict):
        return default
    for k in keys:
        if k in d and d[k] is not None:
            return d[k]
    return default


def _field_ranges(cfg: dict) -> tuple[tuple[float, float], tuple[float, float]]:
    f = _first(cfg, "field", default=None)
    if isinstance(f, dict):
        fx = _first(f, "x", default=FIELD_X)
        fy = _first(f, "y", default=FIELD_Y)
        return (float(fx[0]), float(fx[1])), (float(fy[0]), float(fy[1]))
    return FIELD_X, FIELD_Y


def _levels(cfg: dict) -> tuple[float, float]:
    lv = _first(cfg, "levels", default={})
    return (float(_first(lv, "d_black", default=D_BLACK)),
            float(_first(lv, "d_white", default=D_WHITE)))


def _truth(t: dict | None) -> tuple[str, list[float]] | None:
    """(model name, theta) of a true shape described as ``sim.scene.Scene.describe()`` does:
    ``{"shape": "circle", "params": {"x0": .., "y0": .., "r": ..}, ...}``."""
    if not isinstance(t, dict):
        return None
    name, params = t.get("shape"), t.get("params")
    if isinstance(params, dict):
        params = list(params.values())
    if not isinstance(name, str) or not isinstance(params, list):
        return None
    try:
        return name, [float(v) for v in params]
    except (TypeError, ValueError):
        return None


def step_point(step: dict) -> tuple[float, float] | None:
    """The point (cm) chosen at a step (``Step.chosen``), or None when the mission stops."""
    c = step.get("chosen")
    if isinstance(c, list | tuple) and len(c) == 2 and None not in c:
        return float(c[0]), float(c[1])
    return None


def step_candidates(step: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The coarse candidate grid x, y (cm) of a step and its entropy (the entropy map), or None.

    Uses ``candidates_x``, ``candidates_y``, ``entropy`` and ``n_coarse`` of
    ``ground.mission.loop.Step`` (the first ``n_coarse`` candidates are the coarse grid).
    """
    x, y, e = step.get("candidates_x"), step.get("candidates_y"), step.get("entropy")
    if x is None or y is None or e is None:
        return None
    x, y, e = (np.asarray(v, dtype=float).ravel() for v in (x, y, e))
    if not (len(x) == len(y) == len(e)) or len(x) == 0:
        return None
    k = step.get("n_coarse")
    if isinstance(k, int) and 0 < k <= len(x):
        x, y, e = x[:k], y[:k], e[:k]
    return x, y, e


def step_hypotheses(step: dict) -> np.ndarray | None:
    """The K posterior hypotheses (K, d) of a step (``Step.hypotheses``), or None."""
    h = step.get("hypotheses")
    if h is None:
        return None
    a = np.asarray(h, dtype=float)
    return a if a.ndim == 2 and a.size else None


def step_mean(step: dict) -> list[float] | None:
    """Posterior mean of a step (``Step.mean``, parameter order), or None."""
    m = step.get("mean")
    if isinstance(m, dict):
        return [float(v) for v in m.values()]
    if isinstance(m, list):
        return [float(v) for v in m]
    return None


def regular_lattice(x: np.ndarray, y: np.ndarray):
    """If points lie on a regular lattice, return (x0, y0, dx, dy, nx, ny, ix, iy); else None.

    ``ix``, ``iy`` are each point's integer column and row.  Holes (points missing from the
    lattice) are allowed.
    """
    ux, uy = np.unique(np.round(x, 9)), np.unique(np.round(y, 9))
    if len(ux) < 2 or len(uy) < 2:
        return None
    dx, dy = float(np.min(np.diff(ux))), float(np.min(np.diff(uy)))
    ix = (x - ux[0]) / dx
    iy = (y - uy[0]) / dy
    off = max(np.max(np.abs(ix - np.round(ix))), np.max(np.abs(iy - np.round(iy))))
    if off > 1e-3:
        return None
    ix, iy = np.round(ix).astype(int), np.round(iy).astype(int)
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    if nx * ny > 4 * len(x) + 16:  # too sparse to be a lattice worth drawing as a grid
        return None
    return float(ux[0]), float(uy[0]), dx, dy, nx, ny, ix, iy


# --------------------------------------------------------------------------- state


@dataclass
class DisplayState:
    """Turns the mission's plain records into display messages (keeps the readings so far)."""

    field_x: tuple[float, float] = FIELD_X
    field_y: tuple[float, float] = FIELD_Y
    d_black: float = D_BLACK
    d_white: float = D_WHITE
    model: str | None = None
    truth: tuple[str, list[float]] | None = None
    readings: list[tuple[float, float, float]] = field(default_factory=list)
    max_hypotheses: int = K_HYPOTHESES
    plan_shown: bool = False

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any],
                    scene: Mapping[str, Any] | None = None) -> DisplayState:
        """Build from the mission config's plain data (field, levels, model) and the scene's
        description (the true shape; default ``cfg["scene"]``; None for a real arm)."""
        fx, fy = _field_ranges(cfg)
        lo, hi = _levels(cfg)
        model = _first(cfg, "model", default=None)
        if scene is None:
            scene = cfg.get("scene")
        return cls(field_x=fx, field_y=fy, d_black=lo, d_white=hi,
                   model=model if isinstance(model, str) else None, truth=_truth(scene))

    def on_start(self, t_ns: int = 0) -> list[DisplayMessage]:
        """The static scene: the field and (if known) the true shape."""
        ts = _stamp(t_ns)
        (x0, x1), (y0, y1) = self.field_x, self.field_y
        field_entity = fm.SceneEntity(
            timestamp=ts, frame_id=FRAME, id="field",
            cubes=[fm.CubePrimitive(
                pose=_pose((x0 + x1) / 2, (y0 + y1) / 2, -0.001),
                size=fm.Vector3(x=(x1 - x0) * CM, y=(y1 - y0) * CM, z=0.002),
                color=_color(0.05, 0.05, 0.05, 1.0),
            )],
            texts=[fm.TextPrimitive(pose=_pose(x0, y1 + 1.0, 0.0), billboard=True,
                                    font_size=14.0, scale_invariant=True,
                                    color=_color(1, 1, 1, 1),
                                    text=f"field {x1 - x0:g} x {y1 - y0:g} cm")],
        )
        out = [encode(TOPIC_FIELD, fm.SceneUpdate(entities=[field_entity]))]
        if self.truth is not None:
            name, theta = self.truth
            polys = outlines(name, np.asarray([theta]), n=64)
            if polys is not None:
                ent = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="truth",
                                     lines=[_loops(polys, 3.0, _color(0.1, 0.9, 0.2, 1.0))])
                out.append(encode(TOPIC_TRUTH, fm.SceneUpdate(entities=[ent])))
        return out

    def on_step(self, step: Mapping[str, Any], t_ns: int = 0,
                emit: bool = True) -> list[DisplayMessage]:
        """Hypotheses, entropy map, next point and posterior numbers of one step."""
        model = _first(step, "model", default=self.model)
        if isinstance(model, str):
            self.model = model
        if not emit:
            return []
        ts = _stamp(t_ns)
        out: list[DisplayMessage] = []
        hyp = step_hypotheses(step)
        if hyp is not None and self.model is not None:
            lines = []
            polys = outlines(self.model, hyp[: self.max_hypotheses])
            if polys is not None:
                lines.append(_loops(polys, 1.0, _color(0.3, 0.6, 1.0, 0.25)))
            mean = step_mean(step)
            mpoly = outlines(self.model, np.asarray([mean]), n=48) if mean is not None else None
            if mpoly is not None:
                lines.append(_loops(mpoly, 3.0, _color(1.0, 0.6, 0.1, 1.0)))
            ent = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="hypotheses", lines=lines)
            out.append(encode(TOPIC_HYPOTHESES, fm.SceneUpdate(entities=[ent])))
        cand = step_candidates(step)
        if cand is not None:
            out.append(self._entropy(cand, ts))
        nxt = step_point(step)
        if nxt is not None:
            ent = fm.SceneEntity(
                timestamp=ts, frame_id=FRAME, id="next",
                spheres=[fm.SpherePrimitive(pose=_pose(nxt[0], nxt[1], 0.004),
                                            size=fm.Vector3(x=0.008, y=0.008, z=0.008),
                                            color=_color(1.0, 0.1, 0.1, 1.0))],
            )
            out.append(encode(TOPIC_NEXT, fm.SceneUpdate(entities=[ent])))
        else:
            out.append(encode(TOPIC_NEXT, fm.SceneUpdate(
                deletions=[fm.SceneEntityDeletion(timestamp=ts, id="next",
                                                  type=fm.SceneEntityDeletionType.MatchingId)])))
        plan = self._plan(step, ts)
        if plan is not None:
            out.append(plan)
        plot: dict[str, Any] = {"n": _first(step, "n", default=len(self.readings))}
        names = step.get("names") or []
        for key in ("mean", "sd"):
            v = step.get(key)
            if isinstance(v, list) and len(v) == len(names):
                plot[key] = {str(k): float(x) for k, x in zip(names, v, strict=True)
                             if isinstance(x, int | float) and math.isfinite(x)}
        models = step.get("models")
        if isinstance(models, dict):
            plot["log_evidence"] = {
                str(k): float(m["log_evidence"]) for k, m in models.items()
                if isinstance(m, dict) and isinstance(m.get("log_evidence"), int | float)
                and math.isfinite(m["log_evidence"])}
        if cand is not None and np.isfinite(cand[2]).any():
            plot["max_entropy"] = float(np.max(cand[2][np.isfinite(cand[2])]))
        ci = step.get("chosen_information")
        if isinstance(ci, int | float) and math.isfinite(ci):
            plot["chosen_information"] = float(ci)
        out.append(encode(TOPIC_PLOT_POSTERIOR, plot))
        return out

    def _plan(self, step: Mapping[str, Any], ts: fm.Timestamp) -> DisplayMessage | None:
        """The step's plan on ``/display/plan``: its points and branches; a deletion when the
        step has none but an earlier one was shown; None when there is nothing to say."""
        nodes = plan_nodes(step)
        if not nodes:
            if not self.plan_shown:
                return None
            self.plan_shown = False
            return encode(TOPIC_PLAN, fm.SceneUpdate(deletions=[fm.SceneEntityDeletion(
                timestamp=ts, id="plan", type=fm.SceneEntityDeletionType.MatchingId)]))
        self.plan_shown = True
        spheres = [fm.SpherePrimitive(pose=_pose(x, y, 0.0035),
                                      size=fm.Vector3(x=0.005, y=0.005, z=0.005),
                                      color=_color(1.0, 0.2, 0.8, 0.25 + 0.75 * reach))
                   for x, y, parent, reach in nodes if parent >= 0]
        ends = [(nodes[p][:2], (x, y)) for x, y, p, _ in nodes if 0 <= p < len(nodes)]
        lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=1.0,
                                  scale_invariant=True, points=_points(np.array(ends), 0.0035),
                                  color=_color(1.0, 0.2, 0.8, 0.6))] if ends else []
        ent = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="plan", spheres=spheres,
                             lines=lines)
        return encode(TOPIC_PLAN, fm.SceneUpdate(entities=[ent]))

    def _entropy(self, cand: tuple[np.ndarray, np.ndarray, np.ndarray],
                 ts: fm.Timestamp) -> DisplayMessage:
        x, y, e = cand
        lat = regular_lattice(x, y)
        if lat is not None:
            gx0, gy0, dx, dy, nx, ny, ix, iy = lat
            cells = np.full((ny, nx), np.nan, dtype=np.float32)
            cells[iy, ix] = e
            grid = fm.Grid(
                timestamp=ts, frame_id=FRAME,
                pose=_pose(gx0 - dx / 2, gy0 - dy / 2, 0.0005),
                column_count=nx,
                cell_size=fm.Vector2(x=dx * CM, y=dy * CM),
                row_stride=4 * nx, cell_stride=4,
                fields=[fm.PackedElementField(name="entropy", offset=0,
                                              type=fm.PackedElementFieldNumericType.Float32)],
                data=cells.astype("<f4").tobytes(),
            )
            return encode(TOPIC_ENTROPY, grid)
        finite = e[np.isfinite(e)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        span = hi - lo if hi > lo else 1.0
        cubes = [
            fm.CubePrimitive(pose=_pose(px, py, 0.0005),
                             size=fm.Vector3(x=0.004, y=0.004, z=0.001),
                             color=_viridis_like((pe - lo) / span if math.isfinite(pe) else 0.0))
            for px, py, pe in zip(x.tolist(), y.tolist(), e.tolist(), strict=True)
        ]
        ent = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="entropy", cubes=cubes)
        return encode(TOPIC_ENTROPY_POINTS, fm.SceneUpdate(entities=[ent]))

    def on_reading(self, rec: Mapping[str, Any], t_ns: int = 0,
                   emit: bool = True) -> list[DisplayMessage]:
        """All readings so far (spheres shaded by value), the sensor frame and joint angles."""
        px, py = reading_point(rec)
        value = float(rec["value"])
        self.readings.append((px, py, value))
        if not emit:
            return []
        ts = _stamp(t_ns)
        lo, hi = sorted((self.d_black, self.d_white))
        spheres = [
            fm.SpherePrimitive(pose=_pose(x, y, 0.003), size=fm.Vector3(x=0.006, y=0.006, z=0.006),
                               color=_gray(v, lo, hi))
            for x, y, v in self.readings
        ]
        ring = fm.SpherePrimitive(pose=_pose(px, py, 0.003),
                                  size=fm.Vector3(x=0.009, y=0.009, z=0.002),
                                  color=_color(1.0, 0.1, 0.1, 0.6))
        ent = fm.SceneEntity(timestamp=ts, frame_id=FRAME, id="readings", spheres=[*spheres, ring])
        out = [encode(TOPIC_READINGS, fm.SceneUpdate(entities=[ent]))]
        tf = fm.FrameTransform(timestamp=ts, parent_frame_id=FRAME, child_frame_id=SENSOR_FRAME,
                               translation=fm.Vector3(x=px * CM, y=py * CM, z=0.01),
                               rotation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        out.append(encode(TOPIC_ARM, fm.FrameTransforms(transforms=[tf])))
        joints = _first(rec, "joints", default=None)
        if joints is None and isinstance(rec.get("extras"), dict):
            joints = _first(rec["extras"], "joints", "joint_angles", default=None)
        if isinstance(joints, dict):
            names, angles = list(joints), list(joints.values())
        elif isinstance(joints, list | tuple):
            names = ["base", "elbow", "wrist"][: len(joints)] + [
                f"joint{i}" for i in range(3, len(joints))]
            angles = list(joints)
        else:
            names, angles = [], []
        if angles and all(isinstance(a, int | float) for a in angles):
            js = fm.JointStates(timestamp=ts, joints=[
                fm.JointState(name=str(nm), position=math.radians(float(a)))
                for nm, a in zip(names, angles, strict=False)])
            out.append(encode(TOPIC_JOINTS, js))
        out.append(encode(TOPIC_PLOT_READING, {"n": int(rec.get("n", len(self.readings))),
                                               "x": px, "y": py, "value": value}))
        return out


# --------------------------------------------------------------------------- log plug-in


class FoxgloveChannels:
    """The display channels as a plug-in of the mission log writer
    (:class:`ground.logs.writer.LogChannels`): ``MissionLogWriter(path,
    channels=[FoxgloveChannels()])`` writes, next to each mission record, the display messages
    :class:`DisplayState` makes of it.  One instance per log (it keeps the readings so far)."""

    def __init__(self) -> None:
        self.state: DisplayState | None = None

    def on_start(self, config: MissionConfigRecord, scene: SceneRecord | None,
                 log_time_ns: int) -> list[DisplayMessage]:
        """The field and the true shape; starts the display state."""
        self.state = DisplayState.from_config(config, scene)
        return self.state.on_start(log_time_ns)

    def on_step(self, step: StepRecord, log_time_ns: int) -> list[DisplayMessage]:
        """Hypotheses, entropy map, next point and posterior numbers (none before the start)."""
        if self.state is None:
            return []
        return self.state.on_step(step, log_time_ns)

    def on_reading(self, reading: ReadingRecord, log_time_ns: int) -> list[DisplayMessage]:
        """The readings so far, the sensor frame and the joints (none before the start)."""
        if self.state is None:
            return []
        return self.state.on_reading(reading, log_time_ns)

    def on_resume(self, config: MissionConfigRecord, scene: SceneRecord | None,
                  steps: Sequence[StepRecord], readings: Sequence[ReadingRecord]) -> None:
        """Rebuild the display state of a log being resumed (nothing is written)."""
        self.state = DisplayState.from_config(config, scene)
        for s in steps:
            self.state.on_step(s, emit=False)
        for r in readings:
            self.state.on_reading(r, emit=False)
