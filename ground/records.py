"""The records of a mission, their topics and fields, and the defaults: each named once, here.

Modelled on bluesky/event-model's ``documents``: one ``TypedDict`` per record, every field
documented with its unit.  These are the plain-data maps (msgpack in the MCAP mission log, JSON in
the summary and on the Foxglove plot channels) that other programs read, so their names are a
contract: a field may be added, but none is renamed or changes meaning without the reader
(:mod:`ground.logs.reader`) still understanding the old spelling.

This is the lowest layer of ``ground``: it imports nothing from the project.

Spelling, one per quantity:

* the log evidence of a model is ``log_evidence`` / ``log_evidence_err`` (nats) everywhere; logs
  written before issue 11 spell it ``log_z`` / ``log_z_err`` in their steps
  (:data:`OLD_EVIDENCE_KEYS`, upgraded when read);
* the name of the true shape of a simulated scene is ``shape`` in the logs (as
  ``sim.scene.Scene.describe()`` gives it; a scene map spelling it ``model`` is upgraded when
  read, :data:`OLD_SCENE_KEYS`), and ``model`` in the summary JSON's ``scene`` field only
  (:data:`SUMMARY_SCENE_SHAPE`): that file is a published contract (versions 1 and 2) and
  keeps it.

Units: lengths in cm, angles in degrees, log evidences and information in nats, times in
seconds (``*_s``), wall-clock stamps in seconds (``time``) or nanoseconds (``*_ns``) since the
Unix epoch, readings in the sensor's units.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, NotRequired, TypedDict

# =============================================================================================
# Defaults (lengths cm, readings in sensor units)

FIELD_X = (0.0, 20.0)
"""x range of the playing field, cm (the 20 cm side)."""
FIELD_Y = (0.0, 30.0)
"""y range of the playing field, cm (the 30 cm side)."""
RADIUS = (1.0, 15.0)
"""Prior range of a circle's radius, cm."""

D_WHITE = 1.0
"""Expected reading on white (sensor units)."""
D_BLACK = 0.0
"""Expected reading on black (sensor units)."""
SIGMA = 0.1
"""Sensor noise standard deviation (sensor units)."""

# the sensor model's broad default priors (``SensorModel.calibrating()``, ``--calibrate``): wide
# enough for a LEGO light sensor scaled so that white reads about 1 and black about 0, and for the
# simulated scenes of the issue-12 goals (d_white 0.5-0.9, d_black 0.05-0.4, sigma 0.03-0.12,
# FWHM 0.3-2.5 cm), which sit well inside them
D_WHITE_PRIOR = (0.3, 1.2)
"""Uniform prior range of an inferred level on white (sensor units)."""
D_BLACK_PRIOR = (-0.1, 0.6)
"""Uniform prior range of an inferred level on black (sensor units)."""
SIGMA_PRIOR = (0.01, 0.3)
"""Uniform prior range of an inferred noise sd (sensor units)."""
PSF_FWHM_PRIOR = (0.0, 3.5)
"""Uniform prior range of an inferred footprint FWHM, cm (0: a point)."""
SENSOR_CARRY_SD = 2.0
"""Half-width, in posterior sds, of the prior range a carried calibration gives each sensor
parameter an earlier mission inferred (``--sensor-from``: mean +- 2 sd, within the broad default
range): a uniform range whose sd is 2 / sqrt(3) = 1.15 times the earlier posterior's, so little
of what the earlier mission learned is lost (measured against 3 and 4 sd: README); a sensor
that left it since is caught by the model check's calibration bounds."""
PATCHES = ((5.0, -10.0, "white"), (15.0, -10.0, "black"))
"""Calibration reference patches of the simulated workspace: (x cm, y cm, colour), the centres of
cards of radius 5 cm whose edge is 5 cm below the field's lower edge (so a footprint read at a
centre sees only the card, and one read on the field does not see it), within the default arm's
reach (``protocol.kinematics``); ``sim.scene.DEFAULT_PATCHES`` places the same cards."""
CALIBRATION_COST = 1.0
"""Cost of a reading on a reference patch, in field readings: a candidate's score is its expected
information divided by its cost in readings (a field reading costs 1)."""

MODEL = "circle"
"""Hypothesis family fitted by default."""
MODEL_AUTO = "auto"
"""``--model auto``: compare the models throughout and report the winner's estimate."""
AUTO_DECIDE_NATS = 3.0
"""Lead in nats (about 20 to 1) a ``--model auto`` mission waits for when ``decide_models`` is
0."""
AUTO_MAX_PHASES = 3
"""Most models a ``--model auto`` mission fits in turn (the leader changing) before it stops."""
COMPARE_MODELS = ("circle", "square")
"""Models whose evidences a mission compares by default."""
SEED = 0
"""Default mission seed."""
TOLERANCE_CM = 0.25
"""Stop when every parameter's posterior sd is below this, cm (angles: the rotation that moves
the shape's edge by this much)."""
MAX_MEASUREMENTS = 200
"""Stop after this many readings."""
N_LIVE = 400
"""Nested-sampling live points of a step's inference."""
SENSOR_MAX_CALLS = 3_000_000
"""Likelihood-call budget of one nested-sampling run under a sensor model (a footprint or
inferred sensor parameters): a posterior whose mass lies on a thin curved shell (circles through
a few white readings, seen with a sharp footprint) can cost ellipsoid bounds 1e-5 acceptance;
the run then stops early (``NestedResult.converged`` False) instead of taking minutes."""
SENSOR_LIVE_FRACTION = 0.25
"""Under a sensor model that infers sensor parameters (levels, noise or footprint) a step's
inference runs
nested sampling with this fraction of ``n_live`` live points (at least
:data:`SENSOR_MIN_LIVE`, or ``n_live`` if that is fewer): its posterior only
chooses the next reading, and a step that may stop is decided by the confirming run
(:data:`CONFIRM_N_LIVE`); the last step allowed (``max_measurements``) and the compared models'
evidences keep ``n_live``.  A known sensor (the point sensor with known levels, the plateau
path, and a known footprint) is not affected: on 20 known-footprint scenes (``ii bench
measurements --family footprint --strategies known --scenes 20``) a quarter of the live points
took a median of 12.5 readings against 11, and covered the truth in 19 of 20 against 20."""
SENSOR_MIN_LIVE = 50
"""The fewest live points :data:`SENSOR_LIVE_FRACTION` leaves a step's inference (the sampler's
cluster bounds need ``2 ndim + 2`` points per cluster: 12 for the calibrating circle's 5)."""
SENSOR_REUSE_ESS = 0.25
"""Under a sensor model a step may, instead of running nested sampling, reweight the last step's
posterior by the new readings' likelihood (:func:`ground.science.reuse.reweighted`: exact
importance weights, the evidence times their mean), as long as the weights' effective sample
size stays at least this fraction of the nested run's they came from; never at a possible stop
(the stopping rule's or the confirming margin's), after a model-check alarm or a pressed prior
bound, nor at the last reading allowed: those see a nested run."""
SENSOR_DLOGZ = 0.5
"""Nested sampling under a sensor model that infers sensor parameters stops when the live points
could add at most this many nats to ``ln Z`` (Skilling's rule; a known sensor and the plateau
path keep ``run_nested``'s 0.01).  The live points left at the stop are then counted as dead
points, so ``ln Z`` and the posterior keep them; on recorded 20-reading calibrating data sets
(scenes 0 and 2, seeds 1-3) ``ln Z`` moved by at most 0.002 nats against 0.01 and the likelihood
calls fell 9-20 %."""
CONFIRM_N_LIVE = 4 * N_LIVE
"""Live points of the finer run that confirms a stop (0: no confirmation)."""
CONFIRM_MARGIN = 1.1
"""The finer run also decides when every sd is below this many times its tolerance."""
DECIDE_MODELS = 0.0
"""Lead in nats the best compared model must reach before a mission stops (0: do not wait)."""
SPACING_CM = 1.0
"""Spacing of the coarse candidate grid, cm."""
SEARCH_SPACING_CM = 0.5
"""Spacing of the candidate grid while the shape is still searched for, cm."""
K_HYPOTHESES = 150
"""K: equally weighted posterior hypotheses kept per step (figures, logs, the display)."""
MISFIT_ALPHA = 0.05
"""False-alarm budget of the model check over a whole mission (``ground.science.check``)."""
PLAN_DEPTH = 1
"""Readings a contingent plan holds along each branch (1: one reading per round trip, the
behaviour before issue 13)."""
PLAN_DEPTH_AUTO = "auto"
"""``--plan-depth auto``: the depth from the measured round trip, move and compute times."""
PLAN_MAX_DEPTH = 12
"""Deepest plan the mission makes (1 + 11 readings: a round trip of 10 s at the arm's 1 s per
reading).  Down to ``PLAN_FULL_DEPTH`` levels every branch is planned; deeper plans within
``PLAN_MAX_NODES`` nodes, the likeliest branches first."""
PLAN_FULL_DEPTH = 6
"""Plans up to this deep hold every probable branch (a binary tree of 63 nodes at most)."""
PLAN_MAX_NODES = 63
"""Nodes of a plan deeper than ``PLAN_FULL_DEPTH`` (what a full tree of that depth holds): it is
grown best first, the node the walk most probably reaches first (``ground.science.plan.grow``'s
``max_nodes``)."""
PLAN_KEEP = 0.85
"""The next planned node is kept (its subtree extended rather than replaced) when its expected
information under the full posterior is at least this fraction of the best candidate's (the
variance criterion's own floor, ``InquiryConfig.entropy_floor``)."""
PLAN_STOP_MARGIN = 1.1
"""A plan branch ends (the edge waits for the ground) when every sd of the posterior
reweighted on the path is below this many tolerances: the ground's full inference, which
confirms stops from ``CONFIRM_MARGIN`` tolerances on, decides there."""
PLAN_REFRESH_ESS = 0.0
"""0: off. Above 0, a plan node whose reweighted samples' effective size falls below this many is
chosen from ``PLAN_REFRESH_SIZE`` fresh samples of its posterior instead
(``ground.science.plan.rejuvenate``: the heavy samples copied and moved by
``PLAN_REFRESH_STEPS`` Metropolis steps under the readings and the path's outcome classes): the
4000 scoring samples halve at each binary level, about 100 left 5 levels down. Only plans up to
``PLAN_FULL_DEPTH`` deep: at 5 s one way (``ii bench link --profiles delay-5s --skip-d1``, plans
12 deep, one run each) the missions took 49.1 and 55.7 s with it and 39.3 s without (main: 37.7
s), the refreshed best-first nodes slowing every step. Off since: with 400 at D = 4 and the edge
2 ahead (``ii bench measurements --scenes 20 --strategies ours-d4-ahead2``) the median was 18.0
readings and every parameter covered in 0.80 of the scenes, against 17.5 and 1.00 without
(``ours``: 17.5, 0.95): no gain measured."""
PLAN_REFRESH_SIZE = 2000
PLAN_REFRESH_STEPS = 5
PLAN_TAIL = 8
"""Readings of the tail below each plan leaf that deploy/README advised for a link with cuts
before plan policies (``--plan-tail``; the default is 0): a chain of points fixed in advance
(``ground.science.plan.tail_points``) that the edge reads instead of waiting when the next plan
is late -- a cut of the link, a stalled stream."""
PLAN_TAIL_NODES = 64
"""Most tail nodes in one plan (the likeliest leaves get theirs first)."""
PLAN_TAIL_CANDIDATES = 96
"""Candidates a tail chooses among: the step's most informative ones."""
PLAN_MAX_TAIL = 32
"""Longest tail ``--plan-tail`` takes (readings)."""
PLAN_POLICY = 12
"""Readings of the policy below each plan's tree that deploy/README advises for a link with
cuts (``--plan-policy``; the default is 0): the edge chooses them itself, each the greedy
choice given the readings of its walk, from the hypotheses the ground sent with the plan
(``ground.science.plan.Policy``), when the next plan is late."""
PLAN_MAX_POLICY = 64
"""Longest policy ``--plan-policy`` takes (readings; ``protocol.messages.MAX_POLICY_READINGS``)."""
PLAN_POLICY_SAMPLES = 2048
"""Hypotheses a policy carries: each binary reading halves those that agree with the walk, so
2048 hold about 11 readings of maximum entropy."""
PLAN_POLICY_POINTS = 400
"""Most candidate points of a policy (with the tree's nodes, at most
``protocol.messages.MAX_POLICY_COLUMNS`` columns): 2048 x 463 bits, a plan message of about
147 KB (base64)."""
PLAN_POLICY_SPACING = 0.5
"""Spacing (cm) of the jittered grid over the field a policy's candidate points come from (the
points where its hypotheses disagree, ``PLAN_POLICY_POINTS`` of them at most).  Measured in
process (circle 11, 16, 4.5, seeds 1-12, tolerance 0.25 cm, 10 readings chosen by the policy
after the 5th): 196 readings in all from this grid, 197 with the ground choosing every one; a
1 cm grid's 448 most informative points 202, the 0.5 cm grid's 192 most informative 208."""
PLAN_POLICY_STEPS = 20
"""Metropolis steps that spread the policy's hypotheses (``ground.science.plan.rejuvenate``)."""
PLAN_POLICY_MIN_ALIVE = 2
"""A policy's walk ends when fewer hypotheses than this agree with its readings."""
PLAN_MIN_BRANCH = 1e-3
"""A branch the walk reaches with a smaller predicted probability gets no node."""
LOOKAHEAD = 0
"""Candidate points the two-step lookahead compares (0: the one-step choice, the default)."""
MISFIT_OFFSET = 10
"""Where the model check spends its budget: step ``n`` tests at ``alpha (k + 1) / ((n + k) (n +
k + 1))`` with ``k`` this offset, which sums to ``alpha`` over all ``n >= 1`` and puts the
largest levels near ``n = k``, where missions stop (``ground.science.check.misfit_level``)."""
BOUNDARY_Z = 3.0
"""The prior-boundary check looks at a bound when the posterior mean lies fewer than this many
posterior sds from it (``ground.science.check``)."""
BOUNDARY_SD_FACTOR = 2.0
"""... and the parameter's sd is below this many tolerances (early posteriors are not judged)."""
BOUNDARY_MASS = 0.5
"""A bound is pressed when, the box widened there, more than this posterior mass lies beyond;
the truth is outside the box when, the mission done in the widened box, more than this lies
beyond."""
BOUNDARY_WIDENINGS = 2
"""How many times a mission may widen its prior box at pressed bounds before it stops as
``prior_boundary``."""

EDGE_WAIT_S = 30.0
"""Seconds a ground waits for its instrument's edge to appear before the mission ends with an
error naming the instrument."""
FLEET_CONNECT_TIMEOUT_S = 5.0
"""Seconds ``ii submit`` and ``ii missions`` (client mode, no ``--config``) wait at open for a
Zenoh router at their ``--connect`` address before they exit 1 with one line naming it
(``--connect-timeout`` sets another bound; -1 waits forever)."""
PLAN_RIDE_OUT_S = 0.0
"""A cut of the link (s) that ``--plan-depth auto`` plans to read through: the depth covers the
round trip, the compute and this many seconds of readings (``choose_depth``'s ``outage_s``; a
plan deeper than ``PLAN_FULL_DEPTH`` costs no more nodes).  0: measured with 10 s (``ii bench
link``, one scene), the edge took 9 readings through a 10 s cut, but the readings of a
63-node plan 7-9 levels deep, chosen on ever fewer reweighted samples, left the mission
needing 15 readings instead of 12-13, and its wall time went up (1.84 x loopback, 1.51 on main).
Again with the plans kept for an edge ahead and the deep nodes' samples refreshed (h19b, one
bench, load 8-9): outage-10s 2.36 (15 readings, 14 unused), delay-250ms 1.32 (15 readings): a
12-deep plan's extension costs more than the arm's 0.95 s per reading, the ground falls behind."""
PLAN_COMPUTE_GUESS_S = 2.0
"""The ground's compute time per step (s) the remote ground assumes for the first plan of
``--plan-depth auto`` (made before any step was timed: its depth covers the round trip and this
much thinking before the next plan reaches the edge; about a step with a 63-node plan on the
loaded 2-core machine)."""
PLAN_MOVE_GUESS_S = 1.0
"""The arm's time per reading (s) the remote ground assumes for ``--plan-depth auto`` until
readings say (the simulated NXT arm at time scale 1 takes about 1 s with ``home`` motion)."""
PLAN_RTT_WAIT_S = 30.0
"""Seconds a planned remote mission waits at its start for a measured round trip to the edge
(its ``MissionStart`` answered by the edge's status, or an answered catch-up query) before the
first plan, whose depth (``--plan-depth auto``) and re-send timing depend on it; without one
within this time, or when nothing is being timed (a resumed ground whose edge's status named the
mission already), it goes on with the round trip unknown (the first plan 1 deep)."""

LOG_DIR = "missions"
"""Directory of a mission log whose path is not given."""

# =============================================================================================
# The MCAP mission log: topics and names

MESSAGE_ENCODING = "msgpack"
"""MCAP message encoding of the mission and protocol channels (the MCAP registry's ``msgpack``,
schemaless: schema id 0)."""
PROFILE = ""
"""MCAP header profile (none of the registered profiles applies)."""
LIBRARY = "intelligent-instrument missionlog"
"""MCAP header library of the files this package writes."""
METADATA_MISSION = "mission"
"""Name of the MCAP metadata record holding :class:`MissionMetadata`."""

TOPIC_CONFIG = "/mission/config"
"""Once at the start: :class:`ConfigRecord`."""
TOPIC_STEP = "/mission/step"
"""Every step of the ground's reasoning: :class:`StepRecord`."""
TOPIC_READING = "/mission/reading"
"""Every reading the ground accepted: :class:`ReadingRecord`."""
TOPIC_RESULT = "/mission/result"
"""Once at the end: :class:`ResultRecord`."""
TOPIC_EVENT = "/mission/event"
"""Notes such as "resumed from a log": :class:`EventRecord`."""
MISSION_TOPICS = (TOPIC_CONFIG, TOPIC_STEP, TOPIC_READING, TOPIC_RESULT, TOPIC_EVENT)
PROTOCOL_PREFIX = "/protocol"
"""``/protocol/<side>/<direction>/<key>``: protocol messages byte for byte (the protocol's own
msgpack bytes)."""
SIDES = ("ground", "edge")
"""Who sent or received a logged protocol message."""
DIRECTIONS = ("sent", "received")

# Foxglove display channels (foxglove-sdk protobuf schemas; lengths in metres there, = cm / 100)
TOPIC_FIELD = "/display/field"
"""SceneUpdate: the black field."""
TOPIC_TRUTH = "/display/truth"
"""SceneUpdate: the true shape, when known (simulation)."""
TOPIC_HYPOTHESES = "/display/hypotheses"
"""SceneUpdate: outlines of the K posterior hypotheses and of the posterior mean."""
TOPIC_READINGS = "/display/readings"
"""SceneUpdate: every reading so far, a sphere shaded by its value."""
TOPIC_NEXT = "/display/next"
"""SceneUpdate: the point chosen for the next reading."""
TOPIC_ENTROPY = "/display/entropy"
"""Grid: entropy of the predicted reading over the candidate lattice (float32 ``entropy``)."""
TOPIC_ENTROPY_POINTS = "/display/entropy_points"
"""SceneUpdate: the entropy of candidates off a lattice, as coloured cubes."""
TOPIC_PLAN = "/display/plan"
"""SceneUpdate: the contingent plan of the step (its nodes, the root first, and the branches
from each node to its children)."""
TOPIC_ARM = "/display/arm"
"""FrameTransforms: ``field`` -> ``sensor`` at the point of the last reading."""
TOPIC_JOINTS = "/display/joints"
"""JointStates: the arm's joint angles (radians) when the reading has them."""
# schemaless JSON for Foxglove's Plot panel
TOPIC_PLOT_POSTERIOR = "/plot/posterior"
""":class:`PlotPosterior` every step."""
TOPIC_PLOT_READING = "/plot/reading"
""":class:`PlotReading` every reading."""
# ``ii log export``: a JSON copy of a log (every msgpack channel as JSON with its JSON Schema)
TOPIC_UNCONVERTED = "/export/unconverted"
""":class:`UnconvertedRecord`: a msgpack message of the source log that is not JSON of its
schema (not msgpack, bytes, NaN, or failing the schema), kept as it was."""
EXPORT_ENCODING = "json"
"""Message encoding of the converted channels (schema encoding ``jsonschema``)."""
DISPLAY_TOPICS = (TOPIC_FIELD, TOPIC_TRUTH, TOPIC_HYPOTHESES, TOPIC_READINGS, TOPIC_NEXT,
                  TOPIC_PLAN, TOPIC_ENTROPY, TOPIC_ENTROPY_POINTS, TOPIC_ARM, TOPIC_JOINTS,
                  TOPIC_PLOT_POSTERIOR, TOPIC_PLOT_READING)

# =============================================================================================
# Old spellings (read, never written)

OLD_EVIDENCE_KEYS = {"log_z": "log_evidence", "log_z_err": "log_evidence_err"}
"""Old -> current keys of a :class:`ModelEvidence` in a step's ``models`` (logs before issue 11)."""
OLD_SCENE_KEYS = {"model": "shape"}
"""Old -> current keys of a :class:`SceneRecord` (a scene described as the summary does)."""
SUMMARY_SCENE_SHAPE = "model"
"""Key of the true shape's name in the summary's ``scene`` (the summary's contract since
version 1; the logs say ``shape``)."""

# =============================================================================================
# Records shared by several others

StopReason = Literal["converged", "max_measurements", "uninformative", "model_misfit",
                     "prior_boundary", "inference_incomplete"]
"""Why a mission stopped (``model_misfit``, ``prior_boundary``: the model check failed,
:mod:`ground.science.check`; ``inference_incomplete``: a step's nested sampling ran out of its
likelihood-call budget, :data:`SENSOR_MAX_CALLS`, twice, so its posterior cannot be trusted)."""
STOP_REASONS: tuple[StopReason, ...] = ("converged", "max_measurements", "uninformative",
                                        "model_misfit", "prior_boundary", "inference_incomplete")


class FieldRecord(TypedDict):
    """The rectangular field, cm."""

    #: x range [low, high], cm.
    x: list[float]
    #: y range [low, high], cm.
    y: list[float]


class LevelsRecord(TypedDict):
    """Sensor levels (sensor units)."""

    #: Expected reading on white.
    d_white: float
    #: Expected reading on black.
    d_black: float
    #: Noise standard deviation (> 0).
    sigma: float


class SceneRecord(TypedDict):
    """A simulated scene as ``sim.scene.Scene.describe()`` gives it (the truth; None for a real
    arm)."""

    #: Name of the true shape: ``circle`` or ``square``.
    shape: str
    #: True parameters by name: circle ``x0``, ``y0``, ``r`` (cm); square ``x0``, ``y0``,
    #: ``half`` (cm), ``angle`` (degrees).
    params: dict[str, float]
    #: Level on white (sensor units).
    d_white: float
    #: Level on black (sensor units).
    d_black: float
    #: Noise sd (sensor units).
    sigma: float
    #: FWHM of the sensor's Gaussian footprint, cm (0: a point sensor).
    psf_width: NotRequired[float]
    #: The field the scene lies on, cm.
    field: NotRequired[FieldRecord]


class ModelEvidence(TypedDict):
    """The evidence of one model on the readings so far."""

    #: Natural log of the evidence, nats.
    log_evidence: float
    #: Its standard error, nats.
    log_evidence_err: float


class MissionConfigRecord(TypedDict):
    """``ground.mission.config.MissionConfig.to_dict()``: everything that decides a mission."""

    #: Hypothesis family fitted (``circle`` or ``square``).
    model: str
    #: Sensor levels and noise (the truth's, or what the ground is told when ``sensor`` is
    #: None).
    levels: LevelsRecord
    #: The sensor model (``ground.science.sensor.SensorModel.to_dict()``: each of ``d_white``,
    #: ``d_black``, ``sigma``, ``psf_fwhm`` as ``{"value"}`` or ``{"low", "high"}``); None: the
    #: point sensor with ``levels`` known (configs before issue 12 have no such field).
    sensor: NotRequired[dict[str, dict[str, float]] | None]
    #: Calibration reference patches the ground may read: ``{"x_cm", "y_cm", "colour"}``.
    patches: NotRequired[list[dict[str, Any]]]
    #: The field, cm.
    field: FieldRecord
    #: Stopping tolerance on every posterior sd, cm.
    tolerance_cm: float
    #: Per-parameter overrides of the tolerance (model units).
    tolerances: dict[str, float]
    #: Stop after this many readings.
    max_measurements: int
    #: Mission seed (step n draws from ``default_rng([seed, n, purpose])``).
    seed: int
    #: Live points of a step's inference.
    n_live: int
    #: Live points of the confirming run (0: none).
    confirm_n_live: int
    #: The confirming run also decides below this many tolerances.
    confirm_margin: float
    #: Lead (nats) the best model must reach before stopping (0: do not wait).
    decide_models: float
    #: ``ground.science.inquiry.InquiryConfig.to_dict()`` (grid spacings in cm, ...).
    inquiry: dict[str, Any]
    #: Models whose evidence is compared.
    compare_models: list[str]
    #: Compute every compared model's evidence at every step.
    evidence_every_step: bool
    #: Name of the arm's workspace (``field``: the whole field).
    reachable: str
    #: Mission id (12 hex digits) or None.
    mission_id: str | None
    #: The simulated scene carried into logs and figures (None for a real arm).
    scene: SceneRecord | None
    #: Readings planned ahead (1 to ``PLAN_MAX_DEPTH``) or ``"auto"`` (configs before issue 13
    #: have no such field: 1).
    plan_depth: NotRequired[int | str]
    #: Candidates the two-step lookahead compares (0: one-step; configs before have none).
    lookahead: NotRequired[int]
    #: Plans go through the predicted stop (written only when true: ``--edge-lag``).
    plan_past_stop: NotRequired[bool]
    #: Readings of the tail below each plan leaf (written only when above 0).
    plan_tail: NotRequired[int]
    #: Readings of the policy below each plan's tree (written only when above 0).
    plan_policy: NotRequired[int]


# =============================================================================================
# The mission log's records


class ConfigRecord(TypedDict):
    """``/mission/config``: once, at the start of a mission."""

    #: Mission id (12 hex digits).
    mission_id: str
    #: The mission's configuration (with its seed).
    config: MissionConfigRecord
    #: Versions of this package and of the libraries that shape the results, and the git commit.
    software: dict[str, str]
    #: Start time, ISO 8601 UTC.
    started_utc: str
    #: Command line of the writing process.
    argv: list[str]
    #: The true scene when simulated, else None.
    scene: SceneRecord | None
    #: Other plain data worth keeping (source kind, instrument, host names).
    context: dict[str, Any]


class MissionMetadata(TypedDict):
    """The MCAP metadata record :data:`METADATA_MISSION` (all values strings, as MCAP wants)."""

    mission_id: str
    #: Mission seed.
    seed: str
    #: Model fitted.
    model: str
    #: Version of this package.
    software_version: str
    #: Start time, ISO 8601 UTC.
    started_utc: str


class PlanNodeRecord(TypedDict):
    """One node of a contingent plan (``ground.science.plan.PlanNode``)."""

    #: Stable id of the node within the mission (the edge's request id is made from it).
    key: int
    #: The point, cm.
    x: float
    y: float
    #: Index of the parent node in the plan's nodes (-1: the root).
    parent: int
    #: Outcome class of the parent's reading that leads here.
    branch: int
    #: Ascending class boundaries of this node's own reading (sensor units).
    bounds: list[float]
    #: Level in the tree (0: the root).
    depth: int
    #: Predicted probability that the walk reaches this node from the root.
    reach: float
    #: Mean and sd of the reweighted posterior this node was chosen with (model units).
    mean: list[float]
    sd: list[float]
    #: White fraction of the calibration patch at the node (None: on the field).
    known_f: float | None
    #: Expected information of the node's reading, nats.
    information: float


class PlanRecord(TypedDict):
    """A contingent plan (``ground.science.plan.PlanTree``)."""

    #: Nodes, parents before children; ``nodes[0]`` is the root, the step's ``chosen`` point.
    nodes: list[PlanNodeRecord]
    #: Plan version (1, 2, ... within a mission).
    version: int
    #: Readings the root's posterior was conditioned on.
    n: int
    #: The mission's plan depth and edge-ahead settings it was grown with (logs before have
    #: none: a replay keeps its own).
    plan_depth: NotRequired[int]
    edge_ahead: NotRequired[int]
    #: The policy the edge walks below the tree (``--plan-policy``; None or absent: none).
    policy: NotRequired[PolicyRecord | None]


class PolicyRecord(TypedDict):
    """The policy below a plan's tree (``ground.science.plan.Policy``), without the hypotheses'
    classes (``ii replay`` draws them again from the mission's seed)."""

    #: Mission keys of its readings, in walk order (a reading's ``plan_node``).
    keys: list[int]
    #: Its candidate points, ``[x, y]`` cm.
    points: list[list[float]]
    #: Hypotheses it carries.
    samples: int
    #: Class boundary of a reading, sensor units.
    bound: float
    #: The walk ends when fewer hypotheses than this agree with its readings.
    min_alive: int


class ReweightedRecord(TypedDict):
    """The posterior a plan predicted for a step: its samples reweighted by the outcome
    classes of the readings told since (model units)."""

    #: Readings reweighted on.
    readings: int
    mean: list[float]
    sd: list[float]


class StepRecord(TypedDict):
    """``/mission/step``: the ground's reasoning at one step (``ground.mission.loop.Step``)."""

    #: Readings so far.
    n: int
    #: Fitted model and its parameters' names and units.
    model: str
    names: list[str]
    units: list[str]
    #: Posterior mean, sd and 95% interval per parameter (model units: cm, degrees).
    mean: list[float]
    sd: list[float]
    lo95: list[float]
    hi95: list[float]
    #: The stopping rule's tolerance on each sd (model units).
    tolerances: list[float]
    #: Evidence per model computed at this step.
    models: dict[str, ModelEvidence]
    #: The K equally weighted posterior hypotheses, K rows of parameters (model units).
    hypotheses: list[list[float]]
    #: Every candidate scored (cm); the first ``n_coarse`` are the jittered coarse grid.
    candidates_x: list[float]
    candidates_y: list[float]
    #: Entropy of the predicted reading at each candidate, nats.
    entropy: list[float]
    #: Expected information of each candidate, nats.
    information: list[float]
    #: How many of the candidates are the coarse grid (the entropy map).
    n_coarse: int
    #: The next reading's point (x, y), cm; None when the mission stops here.
    chosen: list[float] | None
    #: Its expected information, nats.
    chosen_information: float | None
    #: The stopping decision (``stop_reason`` None while going on).
    stop: bool
    converged: bool
    stop_reason: str | None
    #: Which hypotheses scored the candidates, and how many.
    scoring_source: str
    scoring_size: int
    #: Inquiry criterion used (``entropy``, ``variance``, ``discriminate`` or ``information``:
    #: mutual information under a sensor model with a footprint or inferred parameters;
    #: ``calibrate-first``: a calibration patch read before the field).
    criterion: str
    #: The chosen point is a calibration patch (logs before issue 12 have no such field).
    calibration: NotRequired[bool]
    #: Compute time of this step's inference and inquiry, s.
    inference_s: float
    inquiry_s: float
    #: The contingent plan this step made (``plan_depth`` > 1), else None (logs before issue
    #: 13 have no plan fields).
    plan: NotRequired[PlanRecord | None]
    #: Its compute time, wall clock and CPU, s.
    plan_s: NotRequired[float]
    plan_cpu_s: NotRequired[float]
    #: CPU time of this step's inference and inquiry (the plan not included), s.
    step_cpu_s: NotRequired[float]
    #: The plan's prediction of this step's posterior (None without a plan).
    reweighted: NotRequired[ReweightedRecord | None]
    #: A step of a takeover's fast replay: inference, stopping rule and model check computed,
    #: no inquiry (no candidates; ``chosen`` is where its reading had been requested).
    replayed: NotRequired[bool]


class ReadingRecord(TypedDict):
    """``/mission/reading``: one reading the ground accepted (fsynced before the loop goes on)."""

    #: Number of the reading, 1, 2, ... (also the MCAP sequence).
    n: int
    #: The reading (sensor units).
    value: float
    #: Where it was taken, cm (None: at the requested point).
    x: float | None
    y: float | None
    #: Where the ground asked for it, cm.
    requested_x: float | None
    requested_y: float | None
    #: What else the source knows (request id, joint angles in degrees, ...); a reading of a
    #: calibration patch has ``calibration: true`` and ``patch: "white"|"black"``; a reading of
    #: a plan node ``plan_node`` (its key) and ``plan_version`` (the plan it came from).
    extras: dict[str, Any]


class ParamEstimate(TypedDict):
    """The posterior of one parameter (model units: cm, degrees)."""

    mean: float
    sd: float
    #: 95% credible interval.
    lo95: float
    hi95: float
    unit: str
    #: The stopping rule's bound on sd.
    tolerance: float
    #: sd below the tolerance.
    settled: bool
    #: Period of a periodic parameter (a square's angle: 90 degrees).
    period: NotRequired[float]


class Estimate(TypedDict):
    """The estimate of a mission: model fitted and the posterior of each parameter."""

    model: str
    params: dict[str, ParamEstimate]


class ResultTiming(TypedDict):
    """Times of a mission, s."""

    #: Whole mission, wall clock.
    wall_s: float
    #: Compute time of every step's inference and inquiry.
    inference_s: list[float]
    inquiry_s: list[float]


class ComparedModel(TypedDict):
    """One model of a ``--model auto`` mission, on the final readings."""

    #: Posterior of each parameter (model units).
    params: dict[str, ParamEstimate]
    #: Natural log of the evidence and its standard error, nats.
    log_evidence: float
    log_evidence_err: float


class ModelComparison(TypedDict):
    """The models a ``--model auto`` mission compared and what the readings say of them."""

    #: Every compared model by name.
    models: dict[str, ComparedModel]
    #: The model with the greatest evidence (whose estimate the result reports) and the next.
    winner: str
    runner_up: str
    #: The winner's lead over the runner-up, nats.
    lead_nats: float
    #: The lead the mission waited for, nats.
    decide_nats: float
    #: The lead reached it.
    decided: bool
    #: ``decided``, or why not: ``no reading left can tell them apart``, ``the readings ran
    #: out`` (max_measurements), ``the leader kept changing``.
    verdict: str
    #: The models fitted in turn, with the readings count each started at.
    phases: list[dict[str, Any]]


class ResultRecord(TypedDict):
    """``/mission/result``: once, at the end (``ground.mission.loop.MissionResult``)."""

    #: Every sd below its tolerance.
    converged: bool
    #: Why the mission stopped.
    stop_reason: StopReason
    #: Readings used (prior ones included).
    n_measurements: int
    estimate: Estimate
    #: Evidence of every compared model on the final readings.
    models: dict[str, ModelEvidence]
    #: Every reading in order (the :class:`ReadingRecord` fields without ``n``).
    measurements: list[dict[str, Any]]
    timing: ResultTiming
    #: Steps whose recomputed choice differed from a prior reading's request (resume).
    resume_divergences: list[int]
    seed: int
    config: MissionConfigRecord
    #: ``--model auto``: every compared model's parameters and evidence, and the verdict.
    comparison: NotRequired[ModelComparison | None]


class EventRecord(TypedDict):
    """``/mission/event``: a note; other plain fields depend on the kind."""

    #: ``resumed``, ``restart``, ``resume_mismatch``, ...
    kind: str
    #: When, s since the Unix epoch.
    time: float


class UnconvertedRecord(TypedDict):
    """``/export/unconverted``: a source message ``ii log export`` could not write as JSON of
    its channel's schema."""

    #: The source channel's topic.
    topic: str
    #: Why: not msgpack, a value JSON cannot hold, or the schema error.
    error: str
    #: The message's bytes, base64.
    data_base64: str


# =============================================================================================
# The summary JSON (``ii mission --summary``), version 2 (version 1 files are still read)

SUMMARY_VERSION = 2
SUMMARY_VERSIONS = (1, 2)
"""Summary versions :func:`ground.mission.summary.validate_summary` accepts."""


class SummaryScene(TypedDict):
    """The summary's ``scene``: the true scene when simulated."""

    #: Name of the true shape (the logs' ``shape``; see :data:`SUMMARY_SCENE_SHAPE`).
    model: str
    #: True parameters by name (cm, degrees).
    params: dict[str, float]
    d_white: NotRequired[float]
    d_black: NotRequired[float]
    sigma: NotRequired[float]
    #: Footprint FWHM, cm.
    psf_width: NotRequired[float]


class SummaryParam(TypedDict):
    """One parameter of the summary's estimate (model units; a sensor parameter's are reading
    units, ``psf_fwhm`` cm)."""

    mean: float
    sd: float
    lo95: float
    hi95: float
    unit: str
    #: The stopping rule's bound on sd (added within version 1).
    tolerance: NotRequired[float]
    #: sd below it (added within version 1).
    settled: NotRequired[bool]


class SummaryEstimate(TypedDict):
    model: str
    #: The shape's parameters, then (version 2) every inferred sensor parameter by name:
    #: ``d_white``, ``d_black``, ``sigma`` (reading units), ``psf_fwhm`` (cm).
    params: dict[str, SummaryParam]


class SummaryMeasurement(TypedDict):
    """Where a reading was taken (cm) and what it read (sensor units)."""

    x: float
    y: float
    value: float
    #: A reading of a calibration reference patch (version 2; absent on field readings).
    calibration: NotRequired[bool]


class SummaryTiming(TypedDict):
    """Times, s."""

    wall_s: float
    inference_s_median: float
    inquiry_s_median: float


class SummaryBoundary(TypedDict):
    """A prior bound the final posterior presses against (``ground.science.check``)."""

    #: Parameter, ``low`` or ``high``, and the bound (model units).
    name: str
    side: str
    bound: float
    #: The posterior mean's distance from the bound in posterior sds.
    z: float
    #: Posterior mass beyond the bound once the box is widened there.
    beyond: NotRequired[float]
    #: ``outside``: the mission, its box widened, found the truth beyond the given bound;
    #: ``pressed``: the posterior presses against a bound the ground could not widen further.
    kind: str


class SummaryModelCheck(TypedDict):
    """The final model check (version 2): the posterior predictive check of the readings and
    the prior-boundary check."""

    #: Posterior mean of the sum of squared standardized residuals (about ``n`` if the model
    #: is right) and its posterior predictive p-value.
    statistic: float
    p_value: float
    #: The alarm level the p-value was held against.
    level: float
    #: Readings checked.
    n: int
    #: p_value below level.
    misfit: bool
    #: The bounds pressed against (empty: none).
    prior_boundary: list[SummaryBoundary]
    #: Neither a misfit nor a pressed bound.
    ok: bool
    #: What to change (empty when ok).
    advice: str
    #: The prior ranges the ground widened at pressed bounds, ``{name: [lo, hi]}`` (empty: the
    #: box given was kept).
    widened: dict[str, list[float]]


class Summary(TypedDict):
    """The mission summary JSON, version :data:`SUMMARY_VERSION` (see ground.mission.summary)."""

    version: int
    scene: SummaryScene | None
    converged: bool
    stop_reason: StopReason
    n_measurements: int
    estimate: SummaryEstimate
    #: Evidence per compared model, nats.
    models: dict[str, ModelEvidence]
    #: Every reading in order.
    measurements: list[SummaryMeasurement]
    timing: SummaryTiming
    seed: int
    #: The final model check (version 2).
    model_check: NotRequired[SummaryModelCheck]


# =============================================================================================
# The Foxglove plot channels (JSON)


class PlotPosterior(TypedDict, total=False):
    """``/plot/posterior`` every step (keys missing when not known at that step)."""

    #: Readings so far.
    n: int
    #: Posterior mean and sd by parameter name (model units).
    mean: dict[str, float]
    sd: dict[str, float]
    #: Log evidence by model, nats.
    log_evidence: dict[str, float]
    #: Largest entropy over the coarse candidates, nats.
    max_entropy: float
    #: Expected information of the chosen point, nats.
    chosen_information: float


class PlotReading(TypedDict):
    """``/plot/reading`` every reading."""

    n: int
    #: Where it was taken, cm.
    x: float
    y: float
    #: The reading (sensor units).
    value: float


# =============================================================================================
# Field access that every reader of a reading needs

_POINT_KEYS = (("x", "y"), ("reached_x", "reached_y"), ("requested_x", "requested_y"),
               ("target_x", "target_y"))


def reading_point(r: Mapping[str, Any]) -> tuple[float, float]:
    """The point (cm) a reading record was taken at: the reached point if known, else the
    requested one.  Raises ``ValueError`` if it has neither."""
    for kx, ky in _POINT_KEYS:
        if r.get(kx) is not None and r.get(ky) is not None:
            return float(r[kx]), float(r[ky])
    raise ValueError(f"mission log: reading {r.get('n')} has no point (x, y)")


def plan_nodes(step: Any) -> list[tuple[float, float, int, float]]:
    """The nodes of a step's contingent plan as ``(x_cm, y_cm, parent index, reach)`` (parent
    -1 for the root; reach: predicted probability that the walk gets there), from a
    :class:`StepRecord` or a ``ground.mission.loop.Step``; [] when the step made no plan."""
    plan = step.get("plan") if isinstance(step, Mapping) else getattr(step, "plan", None)
    if not plan:
        return []
    nodes = plan.get("nodes", ()) if isinstance(plan, Mapping) else getattr(plan, "nodes", ())
    out = []
    for n in nodes:
        d = n if isinstance(n, Mapping) else {k: getattr(n, k, None)
                                              for k in ("x", "y", "parent", "reach")}
        reach = d.get("reach")
        out.append((float(d["x"]), float(d["y"]), int(d["parent"]),
                    1.0 if reach is None else float(reach)))
    return out
