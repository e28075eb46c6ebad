"""``onnx_learner``: a learned inverse sensor model served from an ONNX file (the paper's section IV).

For every ``Scan`` it computes the features of the cells in range
(:mod:`learners_onnx.features`, with the model's own feature set and
parameters), runs the model once on the whole batch, turns P(occupied) into
log-odds and publishes one ``IsmPatch`` on ``<robot>/ism/<node name>`` (model
hash: the file's, :func:`learners_onnx.contract.file_hash`), then a
``Progress``. The model is checked against the contract when the node starts
(:func:`learners_onnx.contract.load_model`): a model that does not fit stops
the node with the :class:`~framework.errors.ModelError` (exit code 2) before
it is alive, so the session fails at once instead of at the first scan.

**From classifier to inverse sensor model.** A classifier trained on cells in
range returns the posterior P(occ | features) *under its training class
balance*: most cells in range are free (class prior pi, ``irmap.class_prior``,
about 0.1), so a cell about which the features say nothing gets p = pi, not
0.5. Equation (8) adds l(m | z_t) for every scan; fed logit(p) raw (the
paper's Figure 8 does so), each scan adds the prior's logit(pi), about -2.2,
once more, and after the hundreds of scans a cell gets as the robot passes
(a cell stays in range for ~170 scans at cruise speed) every cell in range,
walls included, is driven to "free". Thrun's formulation (Probabilistic
Robotics, 9.2; Thrun 1998, the paper's [1]) uses the log-odds relative to the
prior the model was trained under::

    l = clamp(gain * (logit(p) - logit(prior)), +-max_abs_logodds)

``prior: training`` (the default) takes pi from the model's metadata, so a
cell the features are silent about adds 0 and only evidence moves the map; a
float sets another prior; ``null`` uses logit(p) raw (the paper's recipe, kept
to show the drift).

**gain** (default: the model's tuned value, else :data:`DEFAULT_GAIN`): equation (8) assumes scans
independent given the map; these are not. A scan comes every 16 ms while the
robot cruises at ~0.22 m/s (``sim_pybullet.controller.CRUISE``), i.e. it moves
one 2.5 cm cell in about 7 scans, and scans within that stretch see the same
cell from the same place: their errors are the same error (same surface, same
geometry, same feature vector) and only the sensor noise differs. Counting
each of them at full weight claims 7 times the evidence there is and lets one
wrong glance saturate the map. 1/7 weights ~7 near-identical scans as one
observation; 0.15 rounds that, and puts a confident learner (p = 0.9 at pi =
0.1: 4.4 before the gain, 0.66 after) on the scale of the hand-written model's
0.85 per hit (``plugins.classic_ism.L_OCC``).

**max_abs_logodds** (default: the model's tuned value, else :data:`DEFAULT_MAX_ABS_LOGODDS`): a per-scan
clamp. Naive Bayes and boosted trees return p of 1e-30 or 1 - 1e-9 for
inputs far from their training data; even after the gain that is 10 log-odds,
the grid's own clamp (10), so one scan could decide a cell for ever.
1.0 bounds one scan to p 0.27..0.73 of a fresh cell, and 10 agreeing scans
reach the grid's clamp.

**dead_zone** (default: the model's, fitted by ``irmap tune`` on training
arenas and stored in its ``irmap.ism``; none for an untuned model): cells
whose p lies strictly between ``free_below`` and ``occupied_above`` get no
term and are left out of the patch. A classifier is unsure about the cells
next to a surface (is it in this cell or the next?) in the same way from
every pose, so a p a little above the prior, summed over a hundred scans,
draws walls two cells thick; :mod:`learners_onnx.ism` has the reasoning and
``docs/results.md`` the measurements. ``gain`` and ``max_abs_logodds`` too
default to the model's tuned values, else to the values above.

Cells whose probability comes back non-finite (a model broken on inputs the
load-time test did not cover) are left out of the patch (no information) and
counted (``nonfinite_cells`` in the metrics): the map never receives NaN and
the scan still counts as processed. Timing of each scan's step (features + inference)
is in ``metrics.json`` (``learners.<node>``) and the status ``extra``.

**Hot swap and restarts** (:mod:`plugins.onnx_swap`): a running node serves
another model when asked in two steps, prepare then commit (``irmap swap``,
``docs/protocol.md`` 5.7 and 5.8), or at the simulated times of its
``swap:`` schedule; a swapped-in model must be at most ``max_model_bytes``
and do one scan's step within ``max_step_ms``. The history of the run's
models, by the seq each took over at, is kept in the node's state file, so
a restarted process serves the model in service and answers every scan with
the model that answered that seq. Each swap is listed in ``metrics.json``
(``learners.<node>.swaps``).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, FilePath, field_validator

from irmap.framework.messages import DEFAULT_ROBOT_ID, IsmPatch, Name, Progress, Scan, SwapCommit, SwapRequest
from irmap.framework.paths import InFile
from irmap.framework.node import Node
from irmap.learners_onnx.contract import MAX_MODEL_BYTES
from irmap.learners_onnx.ism import DEFAULT_GAIN, DEFAULT_MAX_ABS_LOGODDS, IsmParams, scan_logodds
from irmap.plugins.onnx_swap import ModelHistory, Serving
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION

if TYPE_CHECKING:
    from irmap.learners_onnx.contract import ServedModel

__all__ = ["DEFAULT_GAIN", "DEFAULT_MAX_ABS_LOGODDS", "DEFAULT_MAX_STEP_MS", "Config", "OnnxLearnerNode",
           "scan_logodds"]
#: Step times kept for the once-a-second status (the metrics use every one).
_RECENT_STEPS = 500
#: How long a swap query may wait for the node thread: longer than ``irmap swap``'s
#: default wait, so the CLI gives up first (flow control keeps the wait to a few scans).
SWAP_ANSWER_TIMEOUT_S = 60.0
#: The default budget of one scan's step for a swapped-in model (ms). The shipped models
#: take 0.4 to 1.7 ms (median, ``irmap bench learners``; AdaBoost the slowest, p99 up to
#: 7 ms on a loaded 2-core machine); 10 ms leaves them 6x, and is still under the 16 ms
#: control step, so a model within it keeps up with the simulator (framework/mapping/robot.py STEP_S).
DEFAULT_MAX_STEP_MS = 10.0
#: How long a prepared swap waits for its commit by default (s): ``irmap swap`` commits at once.
DEFAULT_PREPARE_TTL_S = 60.0


class ScheduledSwap(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: simulated time (the Scan's ``t``, s): the model takes over at the first scan with t >= at_s
    at_s: Annotated[float, Field(ge=0, allow_inf_nan=False)]
    #: the .onnx file, checked against the contract in setup()
    model: Annotated[FilePath, InFile]


class Config(BaseModel):
    model_config = ConfigDict(extra="forbid")

    #: the .onnx file (learners_onnx/contract.py)
    model: Annotated[FilePath, InFile]
    robot: Name = DEFAULT_ROBOT_ID
    #: the ``learner`` of its patches (key ``<robot>/ism/<learner>``); default the node's name. Nodes of
    #: different robots (a world with ``robots:``) give the same one, and a grid fuses their maps
    learner: Name | None = None
    resolution: Annotated[float, Field(gt=0)] = PAPER_RESOLUTION
    #: which pose places the patch: the true pose (the paper assumes known poses) or odometry
    pose: Literal["true", "odom"] = "true"
    #: the prior whose logit is subtracted: "training" = the model's irmap.class_prior; None = logit(p) raw
    prior: Literal["training"] | Annotated[float, Field(gt=0, lt=1)] | None = "training"
    #: weight of one scan's log-odds (scans from nearly the same pose are not
    #: independent); "model": the model's tuned value (irmap.ism), else DEFAULT_GAIN
    gain: Literal["model"] | Annotated[float, Field(gt=0, le=1)] = "model"
    #: per-scan clamp of |log-odds|; "model": the tuned value, else DEFAULT_MAX_ABS_LOGODDS
    max_abs_logodds: Literal["model"] | Annotated[float, Field(gt=0)] = "model"
    #: [free_below, occupied_above]: cells whose P(occupied) lies strictly between get no
    #: term (learners_onnx/ism.py); "model": the model's tuned zone, else none; null: none
    dead_zone: Literal["model"] | tuple[Annotated[float, Field(ge=0, le=1)], Annotated[float, Field(ge=0, le=1)]] | None = "model"
    #: cells whose |log-odds| is below this are left out of the patch: the model
    #: has no opinion on them, and a cell "observed" at p = 0.5 still costs
    #: 0.5 of error in equation (10)
    min_abs_logodds: Annotated[float, Field(ge=0)] = 0.0
    #: models to serve from given simulated times on, at_s strictly ascending
    swap: list[ScheduledSwap] = Field(default_factory=list)
    #: a model swapped in (by query or schedule) must do one scan's step (features + inference on the
    #: cells in range) within this many ms (learners_onnx.contract.step_ms), or it is refused
    max_step_ms: Annotated[float, Field(gt=0, allow_inf_nan=False)] = DEFAULT_MAX_STEP_MS
    #: the largest model file a swap may send (bytes); a bigger one is refused before it is stored
    max_model_bytes: Annotated[int, Field(gt=0)] = MAX_MODEL_BYTES
    #: how long a prepared swap waits for its commit (s, wall clock)
    prepare_ttl_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = DEFAULT_PREPARE_TTL_S

    @field_validator("dead_zone")
    @classmethod
    def _zone_ordered(cls, zone):
        if isinstance(zone, tuple) and not zone[0] <= zone[1]:
            raise ValueError(f"dead_zone [{zone[0]:g}, {zone[1]:g}]: free_below must not exceed occupied_above")
        return zone

    @field_validator("swap")
    @classmethod
    def _schedule_ascending(cls, swap: list[ScheduledSwap]) -> list[ScheduledSwap]:
        times = [s.at_s for s in swap]
        for i, (a, b) in enumerate(zip(times, times[1:])):
            if not a < b:
                raise ValueError(f"swap[{i + 1}].at_s is {b:g}, not after swap[{i}].at_s {a:g}: "
                                 f"list the swaps in the order they happen, each at its own time")
        return swap


class OnnxLearnerNode(Node):
    Config = Config

    def setup(self) -> None:
        from irmap.learners_onnx.contract import load_model
        from irmap.learners_onnx.features import cells_in_range

        cfg: Config = self.config
        first = load_model(cfg.model, resolution=cfg.resolution)  # ModelError: the node does not start
        # its swaps and schedule; restored when this process is a restart within the run (ModelError: a
        # scheduled model that does not fit, or a state file that cannot be served)
        self.models = ModelHistory(self.ctx, cfg, first, self._serving_of)
        self._cells_in_range = cells_in_range
        self.last_seq = -1
        self.steps_ms: list[float] = []
        # the status thread reads what the node thread appends
        self._recent: collections.deque[float] = collections.deque(maxlen=_RECENT_STEPS)
        self._recent_lock = threading.Lock()
        self.nonfinite_cells = 0
        s = self.models.current
        self.ctx.log.info("serving %s (hash %s, %s features v%d, class prior %.4f); prior %s, %s",
                          s.model.path, s.model.hash, s.model.feature_set.name, s.model.feature_set.version,
                          s.model.class_prior, "none" if s.prior is None else f"{s.prior:.4f}", s.ism)
        for at_s, m in self.models.schedule:
            self.ctx.log.info("scheduled: %s (hash %s) from simulated t = %g s", m.path, m.hash, at_s)
        # every scan once, in order; after a restart, from the slowest consumer's progress on (framework/replay.py)
        self.robot = None  # the scans' robot description, asked of the bus at the first scan
        self.ctx.subscribe_stream(Scan, self._on_scan, Scan.key_pattern(self.ctx.session, robot=cfg.robot),
                                  start_seq=self.ctx.resume_point(cfg.robot), gate=self._gate,
                                  on_lost=self._lost, many=self._on_scans)
        self.ctx.serve(self.models.key(SwapRequest), self.models.prepare, timeout=SWAP_ANSWER_TIMEOUT_S)
        self.ctx.serve(self.models.key(SwapCommit), self.models.commit, timeout=SWAP_ANSWER_TIMEOUT_S)

    def _prior_of(self, model: ServedModel) -> float | None:
        return model.class_prior if self.config.prior == "training" else self.config.prior

    def _ism_of(self, model: ServedModel) -> IsmParams:
        """The model's tuned parameters (or the defaults), with what the config sets instead."""
        cfg: Config = self.config
        base = model.ism or IsmParams()
        lo, hi = base.free_below, base.occupied_above
        if cfg.dead_zone != "model":
            lo, hi = cfg.dead_zone if cfg.dead_zone is not None else (None, None)
        return IsmParams(gain=base.gain if cfg.gain == "model" else cfg.gain,
                         max_abs_logodds=base.max_abs_logodds if cfg.max_abs_logodds == "model" else cfg.max_abs_logodds,
                         free_below=lo, occupied_above=hi)

    def _serving_of(self, model: ServedModel) -> Serving:
        return Serving(model, self._prior_of(model), self._ism_of(model))

    def _lost(self, first: int, n: int) -> None:
        """A refused or lost scan is processed too: the simulator's pacing must not wait for it."""
        self.last_seq = max(self.last_seq, first + n - 1)
        self.ctx.publish(Progress(robot=self.config.robot, node=self.ctx.name, seq=self.last_seq))

    def _gate(self, scan: Scan, _replayed: bool = False) -> str | None:
        """Why a scan cannot be served (its robot is unknown, is not what it says, or is not the robot
        the model in service was trained for), or None."""
        robot, why = self.ctx.scan_robot(scan)
        if why is not None:
            return why
        trained_for = self.models.current.model.robot
        if trained_for != robot.name:
            return (f"wrong_robot: {self.models.current.model.path} was trained for the {trained_for}, the scans "
                    f"come from a {robot.name}: serve a model trained for it (docs/robots.md)")
        self.robot = robot
        return None

    def _on_scan(self, scan: Scan) -> None:
        self._on_scans([scan])

    def _on_scans(self, scans: list[Scan]) -> None:
        """Scans that arrived together (a batch, a replay), in seq order: each run of them served by one
        model is computed in one go (one inference for all of their cells), and each still gets its own patch."""
        run: list[Scan] = []
        serving = None
        for scan in scans:
            s = self.models.for_scan(scan)  # a swap due by the schedule happens here, in seq order
            if run and s is not serving:
                self._serve(run, serving)
                run = []
            run.append(scan)
            serving = s
        self._serve(run, serving)
        self.last_seq = scans[-1].seq
        self.ctx.publish(Progress(robot=self.config.robot, node=self.ctx.name, seq=self.last_seq))

    def _serve(self, scans: list[Scan], s) -> None:
        cfg: Config = self.config
        m = s.model
        t0 = time.perf_counter()
        poses = [scan.pose_true if cfg.pose == "true" else scan.pose_odom for scan in scans]
        cells = [self._cells_in_range(pose, cfg.resolution, robot=self.robot) for pose in poses]
        # each scan's features alone (its sensor frames broadcast: cheaper per row than compute_many's
        # gathered ones, and the same numbers), then one inference for them all
        xs = [m.feature_set.compute(scan.ir, pose, c, cfg.resolution, m.feature_params, robot=self.robot)
              for scan, pose, c in zip(scans, poses, cells)]
        p_all = m.predict(xs[0] if len(xs) == 1 else np.concatenate(xs))
        # a scan's step is its share of the run's: features and inference of all of them, over how many
        step_ms = (time.perf_counter() - t0) * 1e3 / len(scans)
        self.steps_ms.extend([step_ms] * len(scans))
        with self._recent_lock:
            self._recent.extend([step_ms] * len(scans))
        start = 0
        for scan, c in zip(scans, cells):
            p = p_all[start:start + len(c)]
            start += len(c)
            l, keep, bad = scan_logodds(p, s.prior, s.ism)
            if bad:
                if not self.nonfinite_cells:
                    self.ctx.log.warning("%s gave non-finite P(occupied) for %d cells of scan %d: left out "
                                         "of its patch (counted in nonfinite_cells)", m.path, bad, scan.seq)
                self.nonfinite_cells += bad
            if cfg.min_abs_logodds > 0:
                keep &= np.abs(l) >= cfg.min_abs_logodds
            if not keep.all():
                c, l = c[keep], l[keep]
            self.ctx.publish(IsmPatch(robot=cfg.robot, seq=scan.seq, learner=cfg.learner or self.ctx.name,
                                      model_hash=m.hash, resolution=cfg.resolution, cells=c, logodds=l), batch=True)

    @staticmethod
    def _stats(ms) -> tuple[float, float]:
        if not len(ms):
            return float("nan"), float("nan")
        a = np.asarray(ms, dtype=np.float64)
        return float(np.median(a)), float(np.percentile(a, 99))

    def metrics(self) -> dict:
        if not hasattr(self, "models"):
            return {}
        med, p99 = self._stats(self.steps_ms)
        s = self.models.current
        m, ism = s.model, s.ism
        return {"learners": {self.ctx.name: {
            "model": m.hash, "model_path": str(m.path), "learner": m.learner,
            "feature_set": f"{m.feature_set.name} v{m.feature_set.version}",
            "class_prior": m.class_prior, "prior": s.prior, "gain": ism.gain,
            "max_abs_logodds": ism.max_abs_logodds,
            "dead_zone": None if ism.free_below is None else [ism.free_below, ism.occupied_above],
            "ism_tuned": m.ism is not None,
            "scans": len(self.steps_ms), "nonfinite_cells": self.nonfinite_cells,
            "step_ms_median": med, "step_ms_p99": p99, "max_step_ms": self.config.max_step_ms,
            # every turn of the run, those of a previous process of this node included
            "swaps": self.models.swaps(),
            "swaps_refused": self.models.swaps_refused, "swaps_expired": self.models.swaps_expired,
        }}}

    def status_extra(self) -> dict[str, float]:
        if not hasattr(self, "_recent"):  # setup() refused the model
            return {}
        with self._recent_lock:
            recent = list(self._recent)
        out = {"seq": float(self.last_seq)}
        if recent:
            out["step_ms_median"], out["step_ms_p99"] = self._stats(recent)
        return out


NODE = OnnxLearnerNode
