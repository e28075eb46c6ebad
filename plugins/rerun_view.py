"""What the Rerun logger node draws: a pure logging layer over one ``rr.RecordingStream``.

No bus here: the node decodes messages and hands them to :class:`RerunView`,
which turns each into Rerun archetypes. Entity paths mirror the key expressions
(``irmap/<session>/`` dropped; the recording's name is the session, its id
the launch's run id, see :mod:`plugins.rerun_logger`):

================================  =============================================
bus key expression                Rerun entity path
================================  =============================================
``<robot>/scan``                  ``world/robot`` (Transform3D of the true pose),
                                  ``world/robot/body`` (static outline),
                                  ``world/robot/ir`` (the nine beams, robot frame),
                                  ``world/odom`` (odometry pose),
                                  ``scan/ir`` (raw values, one series per sensor);
                                  the other robots of a world with several:
                                  ``world/robots/<id>`` (pose), ``.../body``, ``.../ir``
``<robot>/ism/<learner>``         ``world/ism/<learner>`` (cell centres)
``<robot>/map/<learner>``         ``maps/<learner>`` (image, +y up),
                                  ``world/map/<learner>`` (GridMap in the world)
``<robot>/quality/<learner>``     ``quality/<learner>/fitness_all|fitness_occupied|coverage``
``@status/<node>``                ``nodes/<node>/received|rejected|published``,
                                  ``nodes/<node>/extra/<key>``
(ground truth, from the world)    ``world/truth`` (GridMap), ``maps/truth`` (image)
(swap and other events)           ``events``
================================  =============================================

Timelines: ``sim_time`` (duration, the scan's ``t``) and ``scan`` (sequence,
the scan's ``seq``). A patch, a map or a quality carries the ``seq`` of its
scan, and gets that scan's ``sim_time`` when the view has seen it (else one
extrapolated from the last two scans it saw: the logger may log one scan in
N, or drop some); a status is stamped with the latest scan seen, an event with
its own scan when it has one. Rerun keeps the time per thread, so every
call sets the time it logs at.

The world view is a Spatial3D view looking straight down: Rerun's 2D view has
image axes (+y down), and a ``GridMap`` is placed in metric scene units in 3D.

Logging never takes the node down: every public method catches what it raises,
counts it in :attr:`RerunView.errors` and reports it through :mod:`logging`
(the first failure of each method as a warning, the rest at debug level).
"""

from __future__ import annotations

import functools
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.error_utils import catch_and_log_exceptions

from irmap.framework.messages import IsmPatch, MapQuality, MapSnapshot, NodeStatus, Scan
from irmap.plugins import map_image
from irmap.framework.mapping.occupancy import probability
from irmap.framework.mapping.robot import RobotDescription, shipped_robot

log = logging.getLogger(__name__)

SIM_TIME = "sim_time"
SCAN_SEQ = "scan"
#: The entity of the robot's pose: one row per scan logged (the logger counts a crash's gap on it).
ROBOT_ENTITY = "world/robot"
#: Where the other robots of a world with several are drawn: ``world/robots/<id>``.
OTHER_ROBOTS_ENTITY = "world/robots"
#: Map image colour of a cell no scan has observed (distinct from p = 0.5).
UNOBSERVED_RGB = (150, 170, 200)
#: ISM point colours at p = 0 (free), 0.5 and 1 (occupied).
FREE_RGB, PRIOR_RGB, OCCUPIED_RGB = (40, 150, 255), (170, 170, 170), (230, 40, 40)
BEAM_HIT_RGB, BEAM_MISS_RGB = (255, 140, 0), (120, 120, 120)
#: The odometry pose's arrow.
ODOM_RGB = (0, 200, 120)
#: Scans held by RerunView.log_scan before they are sent as columns (at most a tick's worth, 0.1 s, at live pace).
SCAN_BATCH = 32
TRUTH_RGBA = (30, 30, 30, 255)
#: The quality series of a learner, as named in ``MapQuality`` (equation 10, and coverage).
QUALITY_FIELDS = ("fitness_all", "fitness_occupied", "coverage")

_F = TypeVar("_F", bound=Callable[..., Any])


def ir_range(raw: np.ndarray, robot: RobotDescription | None = None) -> np.ndarray:
    """Distance (m) each raw IR value implies: the robot's mean lookup table inverted, clipped to its useful range."""
    robot = robot or shipped_robot()
    return np.clip(robot.range_from_value(raw), 0.0, robot.ir_max_range)


def map_rgb(logodds: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """RGB image of a map (free white, occupied black, :data:`UNOBSERVED_RGB` never observed), +y up, contiguous."""
    return np.ascontiguousarray(map_image.map_rgb(logodds, observed, UNOBSERVED_RGB))


def _prob_colors(logodds: np.ndarray) -> np.ndarray:
    p = probability(logodds)[:, None]
    free, prior, occ = (np.array(c, dtype=float) for c in (FREE_RGB, PRIOR_RGB, OCCUPIED_RGB))
    rgb = np.where(p < 0.5, free + (prior - free) * (2 * p), prior + (occ - prior) * (2 * p - 1))
    return np.round(rgb).astype(np.uint8)


def _grid_map(image: np.ndarray, origin: Sequence[float], resolution: float, z: float, **kw: Any) -> rr.GridMap:
    """A flipped image (row 0 = highest y) placed with its lower-left corner at ``origin``."""
    height, width, channels = image.shape
    return rr.GridMap(
        data=image.tobytes(),
        format=rr.components.ImageFormat(
            width=width, height=height, color_model="RGBA" if channels == 4 else "RGB", channel_datatype="U8"
        ),
        cell_size=float(resolution),
        translation=[float(origin[0]), float(origin[1]), z],
        **kw,
    )


def _never_raises(method: _F) -> _F:
    """Run ``method`` with Rerun in strict mode (so bad data raises here), and swallow what it raises."""

    @functools.wraps(method)
    def wrapper(self: RerunView, *args: Any, **kwargs: Any) -> Any:
        try:
            with catch_and_log_exceptions(context=method.__name__, strict=True):
                return method(self, *args, **kwargs)
        except Exception:
            with self._lock:
                self.errors += 1
                first = method.__name__ not in self._failed
                self._failed.add(method.__name__)
            level = logging.WARNING if first else logging.DEBUG
            log.log(level, "RerunView.%s failed (errors so far: %d)", method.__name__, self.errors, exc_info=True)
            return None

    return wrapper  # type: ignore[return-value]


class RerunView:
    """Logs irmap messages into ``stream`` (application id ``irmap``; its recording id is the caller's).

    ``ir_every`` thins the raw IR scalars (one scan in ``ir_every``); ``seq_memory``
    bounds how many scans' times are kept to stamp patches and maps with. The
    robot's outline and beams are drawn from ``robot``'s description (default the
    shipped Khepera III; :meth:`set_robot` changes it, as the logger does once the
    bus has told it which robot the scans come from).
    """

    def __init__(self, stream: rr.RecordingStream, *, ir_every: int = 1, seq_memory: int = 4096,
                 robot: RobotDescription | None = None):
        self.robot = robot or shipped_robot()
        self._stream = stream
        self._ir_every = max(1, int(ir_every))
        self._seq_memory = max(1, int(seq_memory))
        self._lock = threading.Lock()
        self._failed: set[str] = set()
        self._times: OrderedDict[int, float] = OrderedDict()
        self._last: tuple[int, float] | None = None
        self._static_sent = False
        self._others_drawn: set[str] = set()  # robots of world/robots/ whose outline is logged
        self._scans: list[Scan] = []  # held by log_scan until flush
        self._patches: dict[str, list[tuple]] = {}  # learner -> patches held by log_patch until flush
        self._quality_named: set[str] = set()
        self._bounds: tuple[float, float, float, float] | None = None
        #: Number of calls that failed (and were swallowed).
        self.errors = 0

    # -- helpers -----------------------------------------------------------------

    def _log(self, path: str | list[str], *archetypes: Any, static: bool = False) -> None:
        # strict=True: a bad archetype raises into _never_raises instead of a RerunWarning.
        self._stream.log(path, *archetypes, static=static, strict=True)

    def _send_columns(self, path: str, *, indexes: list, columns: Any) -> None:
        self._stream.send_columns(path, indexes=indexes, columns=columns, strict=True)

    def _time_of(self, seq: int) -> float | None:
        """The scan's time if seen, else extrapolated from the last two scans seen (caller holds the lock)."""
        t = self._times.get(seq)
        if t is not None or len(self._times) < 2:
            return t
        newest = reversed(self._times.items())
        (s1, t1), (s0, t0) = next(newest), next(newest)
        if s1 == s0:
            return None
        return max(0.0, t1 + (seq - s1) * (t1 - t0) / (s1 - s0))

    def _at(self, seq: int | None = None, t: float | None = None) -> None:
        """Set this thread's time: ``seq`` (and its scan's time if known), else the latest scan."""
        with self._lock:
            if seq is None and t is None and self._last is not None:
                seq, t = self._last
            elif t is None and seq is not None and seq >= 0:
                t = self._time_of(seq)
        self._stream.reset_time()
        if seq is not None and seq >= 0:
            self._stream.set_time(SCAN_SEQ, sequence=int(seq))
        if t is not None:
            self._stream.set_time(SIM_TIME, duration=float(t))

    def _send_static(self) -> None:
        if self._static_sent:
            return
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log("world/robot/body", self._outline(self.robot), static=True)
        self._log("scan/ir", rr.SeriesLines(names=list(self.robot.ir_names)), static=True)
        self._static_sent = True
        self._others_drawn.clear()  # a new robot description: the others' outlines again

    @staticmethod
    def _outline(robot: RobotDescription) -> rr.LineStrips3D:
        """The body's circle and a heading tick, at the sensors' height, in the robot frame."""
        cx, cy, _ = robot.body.center
        z = float(robot.ir_poses[0, 2])
        a = np.linspace(0.0, 2 * np.pi, 49)
        r = robot.body.radius
        outline = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full_like(a, z)])
        heading = np.array([[cx, cy, z], [cx + r, cy, z]])
        return rr.LineStrips3D([outline, heading], radii=0.001)

    @staticmethod
    def _beam_segments(robot: RobotDescription, ir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One segment per sensor, as long as its reading implies, and its colour (hit or miss)."""
        rng = ir_range(ir, robot)
        start = robot.ir_poses[:, :3]
        direction = np.column_stack([np.cos(robot.ir_heading), np.sin(robot.ir_heading), np.zeros(robot.n_ir)])
        beams = np.stack([start, start + rng[:, None] * direction], axis=1)
        colors = np.where((rng < robot.ir_max_range)[:, None], BEAM_HIT_RGB, BEAM_MISS_RGB).astype(np.uint8)
        return beams, colors

    @classmethod
    def _beams(cls, robot: RobotDescription, ir: np.ndarray) -> rr.LineStrips3D:
        beams, colors = cls._beam_segments(robot, ir)
        return rr.LineStrips3D(beams, radii=0.0015, colors=colors, labels=list(robot.ir_names))

    def set_robot(self, robot: RobotDescription) -> None:
        """Draw ``robot`` from now on (its outline is logged again when it differs)."""
        if robot.content_hash != self.robot.content_hash:
            self.robot, self._static_sent = robot, False

    # -- the public API ------------------------------------------------------------

    @_never_raises
    def log_world(self, ground_truth_occupied: np.ndarray | None, origin: Sequence[float], resolution: float) -> None:
        """Static scene: axes, robot outline and, when given, the ground-truth occupancy ``[H, W]``.

        Cell ``[i, j]`` covers ``x in origin[0] + [j, j+1) * resolution`` and likewise
        ``y`` with ``i`` (the :class:`~framework.messages.MapSnapshot` convention).
        """
        self._send_static()
        if ground_truth_occupied is None:
            return
        occ = np.asarray(ground_truth_occupied, dtype=bool)
        if occ.ndim != 2:
            raise ValueError(f"ground truth has shape {occ.shape}, expected [H, W]")
        ox, oy, res = float(origin[0]), float(origin[1]), float(resolution)
        flipped = occ[::-1]
        rgba = np.zeros(occ.shape + (4,), dtype=np.uint8)
        rgba[flipped] = TRUTH_RGBA
        # a GridMap blends its alpha only when its opacity is below 1 (Rerun 0.41): else free cells hide the map
        self._log("world/truth", _grid_map(rgba, (ox, oy), res, 0.001, opacity=0.99, draw_order=1.0), static=True)
        grey = np.where(flipped, 0, 255).astype(np.uint8)
        self._log("maps/truth", rr.Image(grey, color_model="L"), static=True)
        self._bounds = (ox, oy, ox + occ.shape[1] * res, oy + occ.shape[0] * res)

    @_never_raises
    def log_scan(self, scan: Scan) -> None:
        """The robot's true pose, its beams (as long as the readings imply), odometry, raw values.

        Scans are held and sent as columns (``rr.send_columns``), SCAN_BATCH at
        a time or at :meth:`flush`: a quarter of the CPU of one ``log`` call per
        entity and scan. The rows are those ``log`` would write, on the same
        timelines.
        """
        self._send_static()
        seq, t = int(scan.seq), float(scan.t)
        with self._lock:
            self._times[seq] = t
            self._times.move_to_end(seq)
            while len(self._times) > self._seq_memory:
                self._times.popitem(last=False)
            self._last = (seq, t)
        self._scans.append(scan)
        if len(self._scans) >= SCAN_BATCH:
            self.flush()

    @_never_raises
    def flush(self) -> None:
        """Send the scans and patches held by :meth:`log_scan` and :meth:`log_patch` (the logger calls it
        every tick and when it stops)."""
        for learner in list(self._patches):
            self._flush_patches(learner)
        if not self._scans:
            return
        scans, self._scans = self._scans, []
        seqs = np.array([sc.seq for sc in scans], np.int64)
        ts = np.array([sc.t for sc in scans], np.float64)
        true = np.array([sc.pose_true for sc in scans], np.float64)
        odom = np.array([sc.pose_odom for sc in scans], np.float64)
        n = len(scans)

        def index(keep: np.ndarray) -> list[rr.TimeColumn]:
            return [rr.TimeColumn(SCAN_SEQ, sequence=seqs[keep]), rr.TimeColumn(SIM_TIME, duration=ts[keep])]

        every = index(np.ones(n, bool))  # every row: the pose and the odometry
        half = true[:, 2] / 2
        quat = np.column_stack([np.zeros(n), np.zeros(n), np.sin(half), np.cos(half)])
        translation = np.column_stack([true[:, :2], np.zeros(n)])
        self._send_columns(ROBOT_ENTITY, indexes=every, columns=rr.Transform3D.columns(
            translation=translation, quaternion=quat))
        robot = self.robot
        known = np.array([len(sc.ir) == robot.n_ir for sc in scans])  # beams only for the robot the view knows
        if known.any():
            strips, colors = [], []
            for sc in (sc for sc, k in zip(scans, known) if k):
                beams, color = self._beam_segments(robot, sc.ir)
                strips.extend(beams)
                colors.append(color)
            labels = list(robot.ir_names) * int(known.sum())
            self._send_columns("world/robot/ir", indexes=index(known), columns=rr.LineStrips3D.columns(
                strips=strips, colors=np.concatenate(colors), labels=labels, radii=np.full(len(strips), 0.0015)).partition([robot.n_ir] * int(known.sum())),
                )
        arrows = robot.body.radius * np.column_stack([np.cos(odom[:, 2]), np.sin(odom[:, 2]), np.zeros(n)])
        self._send_columns("world/odom", indexes=every, columns=rr.Arrows3D.columns(
            origins=np.column_stack([odom[:, :2], np.zeros(n)]), vectors=arrows,
            colors=np.tile(np.array([ODOM_RGB], np.uint8), (n, 1))))
        raw = seqs % self._ir_every == 0
        if raw.any():
            values = [np.asarray(sc.ir, dtype=float) for sc, k in zip(scans, raw) if k]
            self._send_columns("scan/ir", indexes=index(raw), columns=rr.Scalars.columns(
                scalars=np.concatenate(values)).partition([len(v) for v in values]))

    @_never_raises
    def log_other_robot(self, scan: Scan) -> None:
        """Another robot of the world (``world/robots/<id>``): its true pose, outline and beams, on the same timeline."""
        seq, t = int(scan.seq), float(scan.t)
        self._at(seq, t)
        path = f"{OTHER_ROBOTS_ENTITY}/{scan.robot}"
        x, y, yaw = (float(v) for v in scan.pose_true)
        self._log(path, rr.Transform3D(translation=[x, y, 0.0],
                                       rotation_axis_angle=rr.RotationAxisAngle([0, 0, 1], radians=yaw)))
        robot = self.robot
        if scan.robot not in self._others_drawn:
            self._others_drawn.add(scan.robot)
            self._log(f"{path}/body", self._outline(robot), static=True)
        if len(scan.ir) == robot.n_ir:
            self._log(f"{path}/ir", self._beams(robot, scan.ir))

    @_never_raises
    def log_patch(self, patch: IsmPatch) -> None:
        """The ISM's answer for one scan: cell centres coloured by p (blue free, grey 0.5, red occupied).

        Held and sent as columns, as the scans are (:meth:`log_scan`)."""
        seq = int(patch.seq)
        with self._lock:
            t = self._time_of(seq) if seq >= 0 else None
        res = float(patch.resolution)
        cells = np.asarray(patch.cells).reshape(-1, 2)
        centres = np.column_stack([(cells[:, 1] + 0.5) * res, (cells[:, 0] + 0.5) * res, np.full(len(cells), 0.003)])
        # checked here: a bad patch is counted now, and never spoils the batch it would join
        colors = np.asarray(_prob_colors(np.asarray(patch.logodds).reshape(-1)), dtype=np.uint8).reshape(len(cells), 3)
        held = self._patches.setdefault(patch.learner, [])
        held.append((seq, t, centres, colors, 0.45 * res))
        if len(held) >= SCAN_BATCH:
            self._flush_patches(patch.learner)

    def _flush_patches(self, learner: str) -> None:
        held = self._patches.pop(learner, [])
        for timed in (True, False):  # a patch whose scan's time is unknown is on the scan timeline only
            rows = [h for h in held if (h[1] is not None) == timed]
            if not rows:
                continue
            index = [rr.TimeColumn(SCAN_SEQ, sequence=[r[0] for r in rows])]
            if timed:
                index.append(rr.TimeColumn(SIM_TIME, duration=[r[1] for r in rows]))
            lengths = [len(r[2]) for r in rows]
            self._send_columns(f"world/ism/{learner}", indexes=index, columns=rr.Points3D.columns(
                positions=np.concatenate([r[2] for r in rows]), colors=np.concatenate([r[3] for r in rows]),
                radii=np.concatenate([np.full(n, r[4]) for n, r in zip(lengths, rows)])).partition(lengths),
                )

    @_never_raises
    def log_map(self, snapshot: MapSnapshot) -> None:
        """A learner's whole map: an image under ``maps/<learner>`` and a GridMap in the world."""
        self._at(int(snapshot.seq))
        rgb = map_rgb(snapshot.logodds, snapshot.observed)
        self._log(["maps", snapshot.learner], rr.Image(rgb, color_model="RGB"))
        grid = _grid_map(rgb, snapshot.origin, snapshot.resolution, 0.0, opacity=0.8, draw_order=0.0)
        self._log(["world", "map", snapshot.learner], grid)

    @_never_raises
    def log_quality(self, quality: MapQuality) -> None:
        """A learner's live fitness (equation 10) and coverage, one series each, at its last scan integrated."""
        learner = str(quality.learner)
        if learner not in self._quality_named:  # legend names, once per learner
            for name in QUALITY_FIELDS:
                label = f"{learner} {name.replace('_', ' ')}"
                self._log(["quality", learner, name], rr.SeriesLines(names=label), static=True)
            self._quality_named.add(learner)
        self._at(int(quality.seq))
        for name in QUALITY_FIELDS:
            self._log(["quality", learner, name], rr.Scalars([float(getattr(quality, name))]))

    @_never_raises
    def log_status(self, status: NodeStatus) -> None:
        """A node's counters, at the latest scan the view has seen."""
        self._at()
        node = status.node
        for name in ("received", "rejected", "published"):
            self._log(["nodes", node, name], rr.Scalars([float(getattr(status, name))]))
        for key, value in status.extra.items():
            self._log(["nodes", node, "extra", str(key)], rr.Scalars([float(value)]))

    @_never_raises
    def log_text(self, text: str, level: str = "INFO", seq: int | None = None) -> None:
        """An event (a swap, a node joining or leaving) in the ``events`` log, at scan ``seq`` or the latest."""
        if not isinstance(text, str):
            raise TypeError(f"text must be a str, not {type(text).__name__}")
        self._at(None if seq is None else int(seq))
        level = {"WARNING": "WARN", "FATAL": "CRITICAL"}.get(level.upper(), level.upper())
        self._log("events", rr.TextLog(text, level=level))

    @_never_raises
    def blueprint(self, learners: Sequence[str]) -> rrb.Blueprint:
        """Layout: the ground truth and every learner's map side by side; the world seen from above
        (robot, beams, the first learner's map and ISM patch); fitness curves, events, raw IR values and
        node counters. ``None`` if it cannot be built."""
        return self._blueprint(learners)

    @_never_raises
    def send_blueprint(self, learners: Sequence[str]) -> None:
        """Send :meth:`blueprint` with the recording, as its default and active layout (e.g. after a swap)."""
        self._stream.send_blueprint(self._blueprint(learners), make_active=True, make_default=True)

    def _blueprint(self, learners: Sequence[str]) -> rrb.Blueprint:
        learners = [str(name) for name in learners]
        maps = [rrb.Spatial2DView(origin="maps/truth", name="ground truth")]
        maps += [rrb.Spatial2DView(origin=f"maps/{name}", name=name) for name in learners]
        contents = ["$origin/**", "- world/map/**", "- world/ism/**"]
        if learners:  # the learners' maps overlap in the world: show the first one
            contents += [f"+ world/map/{learners[0]}/**", f"+ world/ism/{learners[0]}/**"]
        eye = None
        if self._bounds is not None:
            x0, y0, x1, y1 = self._bounds
            cx, cy, span = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0)
            eye = rrb.EyeControls3D(position=[cx, cy, 1.5 * span], look_target=[cx, cy, 0.0], eye_up=[0, 1, 0])
        world = rrb.Spatial3DView(origin="world", contents=contents, name="world (top-down)", eye_controls=eye)
        side = rrb.Vertical(
            rrb.TimeSeriesView(origin="quality", name="fitness and coverage", axis_y=rrb.ScalarAxis(range=(0.0, 1.0)),
                               plot_legend=rrb.PlotLegend(corner="RightBottom")),  # where the rising curves are not
            rrb.TextLogView(origin="events", name="events"),
            rrb.Tabs(
                rrb.TimeSeriesView(origin="scan/ir", name="raw IR"), rrb.TimeSeriesView(origin="nodes", name="nodes")
            ),
        )
        return rrb.Blueprint(
            rrb.Vertical(rrb.Horizontal(*maps), rrb.Horizontal(world, side), row_shares=[1, 2]),
            # the maps get the room: side panels folded away; simulated time, following the newest data
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(timeline=SIM_TIME, state="collapsed", play_state="following"),
        )
