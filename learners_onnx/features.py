"""The learners' inputs: one feature code for training and serving.

Pure numpy (the serving node imports this; torch and scikit-learn never). A
:class:`FeatureSet` turns one IR scan (nine raw readings and the robot pose)
and the cells it covers into an ``float32[N, n_inputs]`` matrix; training calls
:meth:`FeatureSet.compute_many` over many scans at once, serving
:meth:`FeatureSet.compute` for one, and ``compute`` *is* ``compute_many`` with
a single scan, so the two cannot drift apart.

Feature sets are named and versioned (``get_feature_set(name, version)``): an
ONNX model records the pair it was trained with (``irmap.feature_set``,
``irmap.feature_version``), and a change of what a set computes must bump its
version, never silently change an existing one.

Conventions (docs/protocol.md): global cell ``(i, j)`` covers
``x in [j*res, (j+1)*res)``, ``y in [i*res, (i+1)*res)``; a pose is
``x, y (m), yaw (rad)``; sensor poses, the body radius and the lookup table are
the robot description's (framework/mapping/robot.py; every function takes
``robot``, default the shipped Khepera III, the robot the shipped models are for).
"""

from __future__ import annotations

import math

import numpy as np

from irmap.framework.mapping.robot import RobotDescription, shipped_robot

#: Rows per chunk in compute_many: bounds the (rows x 9) temporaries to ~20 MB.
_CHUNK = 1 << 18


def _sensor_frames(pose: np.ndarray, robot: RobotDescription):
    """Sensor positions (..., n, 2) and headings (..., n) in the world frame, for poses (..., 3)."""
    x, y, yaw = pose[..., 0:1], pose[..., 1:2], pose[..., 2:3]
    c, s = np.cos(yaw), np.sin(yaw)
    xy = robot.ir_xy
    sx = x + c * xy[:, 0] - s * xy[:, 1]
    sy = y + s * xy[:, 0] + c * xy[:, 1]
    return sx, sy, yaw + robot.ir_heading


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def cells_in_range(pose, resolution: float, max_range: float | None = None,
                   robot: RobotDescription | None = None) -> np.ndarray:
    """The global cells one scan can say something about: ``int32[N, 2]`` of ``(i, j)``, sorted, unique.

    A cell is in range when its centre is within ``max_range`` of at least one
    IR sensor's position and in front of it (at most 90 deg off its heading),
    and not inside the robot's body disc (``body.radius`` about the pose's
    x, y, as ``framework.mapping.world`` places the robot): a cell under the robot
    is free by construction and says nothing about the sensors. ``max_range``
    defaults to the robot's useful range (the paper's 30 cm for the Khepera III).
    """
    robot = robot or shipped_robot()
    max_range = robot.ir_max_range if max_range is None else max_range
    x, y, yaw = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    res = float(resolution)
    reach = robot.reach + float(max_range)
    j = np.arange(math.floor((x - reach) / res), math.floor((x + reach) / res) + 1)
    i = np.arange(math.floor((y - reach) / res), math.floor((y + reach) / res) + 1)
    cx, cy = (j + 0.5) * res, (i + 0.5) * res
    sx, sy, h = _sensor_frames(np.array([x, y, yaw]), robot)
    # Separable: a cell's offset from a sensor is (column's dx, row's dy), so each term is computed per
    # column or per row and summed over the (rows, columns, sensors) box: the same numbers, bit for bit,
    # as per cell, at a fraction of the work.
    dx, dy = cx[:, None] - sx, cy[:, None] - sy  # (columns, sensors), (rows, sensors)
    ax, ay = dx * np.cos(h), dy * np.sin(h)
    front = ay[:, None, :] + ax[None, :, :] >= 0.0
    near = (dy * dy)[:, None, :] + (dx * dx)[None, :, :] <= max_range * max_range
    body = (cy - y)[:, None] ** 2 + ((cx - x) ** 2)[None, :] > robot.body.radius**2
    keep = (front & near).any(axis=2) & body  # (rows, columns): row-major over (i, j), already sorted
    ki, kj = np.nonzero(keep)
    return np.stack([i[ki], j[kj]], axis=1).astype(np.int32)


def _frames(pose: np.ndarray, robot: RobotDescription) -> tuple[np.ndarray, ...]:
    """Per scan, (S, n) each: the sensors' x, y, heading, and the heading's cosine and sine.

    Each scan's are computed alone, exactly as :meth:`FeatureSet.compute` computes
    them for one, so that a scan's features never depend on the scans computed with
    it (a vectorised cosine may round a lane differently from its tail), and the
    trigonometry is done once per scan rather than once per row.
    """
    parts = []
    for p in np.asarray(pose, dtype=np.float64).reshape(-1, 3):
        sx, sy, h = _sensor_frames(p.reshape(1, 3), robot)
        parts.append((sx, sy, h, np.cos(h), np.sin(h)))
    return tuple(np.concatenate(column) for column in zip(*parts))


def _geometry(frames: tuple[np.ndarray, ...], cells: np.ndarray, resolution: float):
    """Per row: offsets (dx, dy) from each sensor to the cell centre, (N, n) each, and the sensors'
    heading, its cosine and sine (``frames``: :func:`_frames` of one scan, or gathered one per row)."""
    cells = np.asarray(cells)
    cx = (cells[:, 1].astype(np.float64) + 0.5) * resolution
    cy = (cells[:, 0].astype(np.float64) + 0.5) * resolution
    sx, sy, h, ch, sh = frames
    return cx[:, None] - sx, cy[:, None] - sy, h, ch, sh


class FeatureSet:
    """A named, versioned map from (scan, cells) to learner inputs; subclasses set the class fields."""

    name: str = ""
    version: int = 0
    input_names: list[str] = []

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    def fit(self, ir, pose, scan_index, cells, labels, resolution, robot: RobotDescription | None = None) -> dict:
        """Parameters learnt from training data (JSON-able); ``{}`` when the set has none."""
        return {}

    def compute(self, ir, pose, cells, resolution, params, robot: RobotDescription | None = None) -> np.ndarray:
        """Inputs of one scan: ``ir`` float[n sensors], ``pose`` float[3], ``cells`` int[N, 2] -> float32[N, n_inputs]."""
        robot = robot or shipped_robot()
        ir = np.asarray(ir, dtype=np.float64).reshape(1, robot.n_ir)
        cells = np.asarray(cells).reshape(-1, 2)
        return self._rows(ir, _frames(pose, robot), cells, float(resolution), params, robot)

    def compute_many(self, ir, pose, scan_index, cells, resolution, params,
                     robot: RobotDescription | None = None) -> np.ndarray:
        """Inputs of many scans: row n is cell ``cells[n]`` seen by scan ``scan_index[n]``."""
        robot = robot or shipped_robot()
        ir = np.asarray(ir, dtype=np.float64).reshape(-1, robot.n_ir)
        pose = np.asarray(pose, dtype=np.float64).reshape(-1, 3)
        scan_index = np.asarray(scan_index, dtype=np.int64).reshape(-1)
        cells = np.asarray(cells).reshape(-1, 2)
        out = np.empty((len(cells), self.n_inputs), np.float32)
        frames = _frames(pose, robot)
        for a in range(0, len(cells), _CHUNK):
            s = scan_index[a:a + _CHUNK]
            out[a:a + _CHUNK] = self._rows(ir[s], tuple(f[s] for f in frames), cells[a:a + _CHUNK],
                                           float(resolution), params, robot)
        return out

    def _rows(self, ir: np.ndarray, frames: tuple[np.ndarray, ...], cells: np.ndarray, res: float, params: dict,
              robot: RobotDescription) -> np.ndarray:
        """``ir`` (S, n sensors) and ``frames`` (:func:`_frames`, (S, n) each) with S = 1 (broadcast) or
        S = N (one per row)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<FeatureSet {self.name} v{self.version}: {', '.join(self.input_names)}>"


class PaperFeatures(FeatureSet):
    """The paper's section IV-A (after Thrun 1998): ``[z_t, d, theta]``.

    - ``z_t = c + sum_i alpha_i z_i`` (equation 6), ``z_1..z_4`` the raw
      readings of the four sensors whose positions are nearest the cell centre,
      nearest first (ties: lower sensor index first); ``c, alpha`` fitted by
      least squares of the label on those readings (``fit``);
    - ``d``: distance (m) from the nearest sensor to the cell centre;
    - ``theta``: angle (rad, in [-pi, pi)) of the cell centre as seen from the
      nearest sensor, relative to *that sensor's heading* (the paper says
      "relative to the robot"; the sensor's heading is the robot's heading
      plus a constant per sensor, and says directly whether the cell is in its
      beam).
    """

    name = "paper"
    version = 1
    input_names = ["z_t", "d", "theta"]
    K = 4

    def _nearest(self, ir, frames, cells, res, robot):
        dx, dy, h, _, _ = _geometry(frames, cells, res)
        d2 = dx * dx + dy * dy
        order = np.argsort(d2, axis=1, kind="stable")[:, : self.K]  # (N, 4) sensor indices
        rows = np.arange(len(cells))[:, None]
        z = np.broadcast_to(ir, (len(cells), robot.n_ir))[rows, order]  # (N, 4) readings, nearest first
        k = order[:, 0]
        r = rows[:, 0]
        ddx, ddy = dx[r, k], dy[r, k]
        hk = np.broadcast_to(h, dx.shape)[r, k]
        return z, np.sqrt(ddx * ddx + ddy * ddy), _wrap(np.arctan2(ddy, ddx) - hk)

    def fit(self, ir, pose, scan_index, cells, labels, resolution, robot: RobotDescription | None = None) -> dict:
        robot = robot or shipped_robot()
        ir = np.asarray(ir, np.float64)
        pose = np.asarray(pose, np.float64)
        s = np.asarray(scan_index, np.int64)
        frames = _frames(pose, robot)
        zs = []
        for a in range(0, len(cells), _CHUNK):
            rows = s[a:a + _CHUNK]
            z, _, _ = self._nearest(ir[rows], tuple(f[rows] for f in frames), np.asarray(cells)[a:a + _CHUNK],
                                    float(resolution), robot)
            zs.append(z)
        z = np.concatenate(zs) if zs else np.zeros((0, self.K))
        a_mat = np.column_stack([np.ones(len(z)), z])
        coef, *_ = np.linalg.lstsq(a_mat, np.asarray(labels, np.float64), rcond=None)
        return {"c": float(coef[0]), "alpha": [float(v) for v in coef[1:]]}

    def _rows(self, ir, frames, cells, res, params, robot):
        z, d, theta = self._nearest(ir, frames, cells, res, robot)
        a = params["alpha"]
        # Written out (not a matmul) so the result per row does not depend on how many rows there are.
        zt = params["c"] + a[0] * z[:, 0] + a[1] * z[:, 1] + a[2] * z[:, 2] + a[3] * z[:, 3]
        return np.stack([zt, d, theta], axis=1).astype(np.float32)


class BeamFeatures(FeatureSet):
    """Where the cell lies relative to the beams that could have seen it: ``K = 3`` beams.

    For each of the three sensors whose heading points most nearly at the
    cell centre (smallest ``|angle|`` between the heading and the sensor-to-cell
    direction; ties: lower index), ordered so, five numbers:

    - ``log1p(v)`` of its raw reading (the readings span 7 to 3983);
    - ``r``, the range the reading implies for a white surface
      (the robot's ``range_from_value``, its lookup table's mean curve inverted:
      0 to 0.4455 m for the Khepera III);
    - ``along`` and ``across``: the cell centre's coordinates in the beam's
      frame (m; ``across`` as an absolute value: left and right are alike);
    - ``along - r``: negative before the implied hit, about 0 at it,
      positive behind it.

    All of it is relative to the sensors: nothing a learner could use to
    memorise where a training arena's obstacles were along its path (no
    absolute position or heading, no sensor index).
    """

    name = "beams"
    version = 1
    K = 3
    input_names = [f"{f}{k}" for k in range(K) for f in ("log_v", "range", "along", "across", "behind")]

    def _rows(self, ir, frames, cells, res, params, robot):
        dx, dy, _, ch, sh = _geometry(frames, cells, res)
        along = dx * ch + dy * sh
        across = np.abs(dy * ch - dx * sh)
        off = np.abs(np.arctan2(across, along))  # angle off each beam, [0, pi]
        order = np.argsort(off, axis=1, kind="stable")[:, : self.K]
        rows = np.arange(len(cells))[:, None]
        n = len(cells)
        v = np.broadcast_to(ir, (n, robot.n_ir))[rows, order]
        r = robot.range_from_value(v)
        al, ac = along[rows, order], across[rows, order]
        out = np.stack([np.log1p(np.maximum(v, 0.0)), r, al, ac, al - r], axis=2)  # (N, K, 5)
        return out.reshape(n, self.K * 5).astype(np.float32)


class NearestBeamFeatures(BeamFeatures):
    """:class:`BeamFeatures` of the one beam that points most nearly at the cell: five inputs.

    For naive Bayes, which multiplies its inputs' likelihoods as if they were
    independent: three beams' worth of one geometry counts the same evidence
    three times (``beams`` v1 gave it a held-out MSE worse than the class
    prior's), one beam does not.
    """

    name = "beam1"
    version = 1
    K = 1
    input_names = [f"{f}0" for f in ("log_v", "range", "along", "across", "behind")]


FEATURE_SETS: dict[str, FeatureSet] = {fs.name: fs for fs in (PaperFeatures(), BeamFeatures(), NearestBeamFeatures())}


def get_feature_set(name: str, version: int) -> FeatureSet:
    """The feature set ``name`` at ``version``; ``KeyError`` naming the known pairs otherwise."""
    fs = FEATURE_SETS.get(name)
    if fs is None or fs.version != int(version):
        known = ", ".join(f"({f.name!r}, {f.version})" for f in FEATURE_SETS.values())
        raise KeyError(f"unknown feature set ({name!r}, {version}); known: {known}")
    return fs
