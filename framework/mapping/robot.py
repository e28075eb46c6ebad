"""Robot descriptions: the robot as data (format ``irmap.robot/1``, docs/robots.md).

A robot description file gives a differential-drive robot's body, casters,
wheels, encoders, IR sensor poses and lookup table (with its noise), and how
the simulator's wandering controller reads the sensors. The simulator builds
its body from it and serves it on the bus (``irmap/<session>/<robot>/description``,
docs/protocol.md), so that the learners, the classic model and the logger on
another host read the robot's facts from there and need no file. This module is
its one definition; the shipped files are ``deploy/robots/*.yaml``.

Pure (numpy + pydantic): no PyBullet, torch or scikit-learn.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field

from irmap.framework.errors import ManifestError
from irmap.framework.paths import ValidFile, shipped
from irmap.framework.yamlconf import load_model, parse_yaml, validate

FORMAT = "irmap.robot/1"
#: The robot the paper maps with, and every default of irmap.
DEFAULT_ROBOT = "khepera3"
#: At most this many IR sensors: a scan's readings are bounded by it (docs/protocol.md).
MAX_SENSORS = 64
#: A description file or message holds at most this many bytes.
MAX_DESCRIPTION_BYTES = 64 * 1024
#: The simulator's control step (s): Webots' basic time step of the Khepera III worlds
#: (../shared/khepera3.md); one scan per step at ``publish_every: 1``.
STEP_S = 0.016

Finite = Annotated[float, Field(allow_inf_nan=False)]
Length = Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
RobotName = Annotated[str, Field(pattern=r"^[A-Za-z][A-Za-z0-9_-]{0,62}$")]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Body(_Model):
    """The body cylinder, vertical, centred at ``center``."""

    radius: Length
    height: Length
    center: Vec3
    #: the whole robot's mass (kg), wheels included
    mass: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    center_of_mass: Vec3
    friction: Annotated[float, Field(ge=0, allow_inf_nan=False)]


class Caster(_Model):
    """A ball that carries the body on the floor."""

    radius: Length
    center: Vec3


class Wheels(_Model):
    """Two wheels, left at ``+y`` and right at ``-y``, their centres at height ``z``."""

    radius: Length
    width: Length
    mass: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    y: Length
    z: Length
    #: rad/s
    max_speed: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    #: N m
    max_torque: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    friction: Annotated[float, Field(ge=0, allow_inf_nan=False)]


class Encoders(_Model):
    ticks_per_revolution: Annotated[int, Field(ge=1, le=1_000_000)]


class IrSensor(_Model):
    name: Annotated[str, Field(min_length=1, max_length=32)]
    x: Finite
    y: Finite
    z: Finite
    heading_deg: Annotated[float, Field(ge=-180, le=180, allow_inf_nan=False)]


class Ir(_Model):
    sensors: Annotated[list[IrSensor], Field(min_length=1, max_length=MAX_SENSORS)]
    #: rows of (distance m, raw value, relative noise): distances increase, values decrease
    lookup: Annotated[list[tuple[Finite, Finite, Annotated[float, Field(ge=0, allow_inf_nan=False)]]],
                      Field(min_length=2, max_length=1024)]
    #: the useful range (m): what the inverse sensor models trust
    max_range: Length

    @pydantic.field_validator("lookup")
    @classmethod
    def _monotone(cls, rows):
        d = [r[0] for r in rows]
        v = [r[1] for r in rows]
        if d[0] < 0 or any(b <= a for a, b in zip(d, d[1:])):
            raise ValueError("lookup distances must start at 0 or more and strictly increase")
        if any(b >= a for a, b in zip(v, v[1:])):
            raise ValueError("lookup values must strictly decrease with distance (the table is inverted to a range)")
        return rows

    @pydantic.model_validator(mode="after")
    def _names_and_range(self) -> Ir:
        names = [s.name for s in self.sensors]
        if len(set(names)) != len(names):
            raise ValueError(f"sensor names repeat: {names}")
        if self.max_range > self.lookup[-1][0]:
            raise ValueError(f"max_range {self.max_range} is beyond the lookup table's last distance "
                             f"{self.lookup[-1][0]}")
        return self


class Wanderer(_Model):
    """How the simulator's wandering controller reads the sensors (indices into ``ir.sensors``)."""

    #: Braitenberg turn weights, one per sensor, left side positive
    side_weights: list[Finite]
    #: the sensors that see ahead (a close reading there makes the robot back off)
    front: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)]
    #: near, diagonal and ahead sensors on each side, for wall following
    left: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=3, max_length=3)]
    right: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=3, max_length=3)]
    #: proximity is 0 at and beyond ``far_m``, 1 at ``near_m``, log-linear between
    far_m: Length
    near_m: Length
    max_wheel_accel: Annotated[float, Field(gt=0, allow_inf_nan=False)]


class RobotDescription(_Model):
    """One robot, as the file says; derived figures are properties (``n_ir``, ``ir_xy``, ...)."""

    format: Literal["irmap.robot/1"]
    name: RobotName
    description: Annotated[str, Field(max_length=500)] = ""
    body: Body
    casters: Annotated[list[Caster], Field(max_length=8)] = []
    wheels: Wheels
    encoders: Encoders
    ir: Ir
    wanderer: Wanderer

    @pydantic.model_validator(mode="after")
    def _indices(self) -> RobotDescription:
        n = len(self.ir.sensors)
        w = self.wanderer
        if len(w.side_weights) != n:
            raise ValueError(f"wanderer.side_weights has {len(w.side_weights)} entries for {n} sensors")
        bad = [i for i in [*w.front, *w.left, *w.right] if i >= n]
        if bad:
            raise ValueError(f"wanderer sensor indices {bad} are out of range: the robot has {n} sensors")
        if not w.near_m < w.far_m:
            raise ValueError("wanderer.near_m must be less than far_m")
        return self

    # ---- derived figures: computed here once, used by the simulator, the ISMs and the viewer
    @property
    def n_ir(self) -> int:
        return len(self.ir.sensors)

    @functools.cached_property
    def ir_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.ir.sensors)

    @functools.cached_property
    def ir_poses(self) -> np.ndarray:
        """``n x 4``: x (m), y (m), z (m), heading (deg) of each sensor in the robot frame."""
        return np.array([[s.x, s.y, s.z, s.heading_deg] for s in self.ir.sensors], float)

    @functools.cached_property
    def ir_xy(self) -> np.ndarray:
        return self.ir_poses[:, :2]

    @functools.cached_property
    def ir_heading(self) -> np.ndarray:
        """Sensor headings (rad) in the robot frame."""
        return np.radians(self.ir_poses[:, 3])

    def sensor_poses(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """World (x, y) of the IR sensors and their headings (rad) for a robot pose (x, y, yaw)."""
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        return self.ir_xy @ np.array([[c, s], [-s, c]]) + (x, y), self.ir_heading + yaw

    @functools.cached_property
    def ir_lookup(self) -> np.ndarray:
        """``rows x 3``: distance (m), raw value, relative noise."""
        return np.array(self.ir.lookup, float)

    @property
    def ir_ray_length(self) -> float:
        """How far a sensor sees: the table's last distance (a miss reads its last row, as in Webots)."""
        return float(self.ir.lookup[-1][0])

    @property
    def ir_max_range(self) -> float:
        return float(self.ir.max_range)

    @property
    def floor_z(self) -> float:
        """The floor contact plane in the robot frame: the bottom of the wheels."""
        return self.wheels.z - self.wheels.radius

    @property
    def ir_height(self) -> float:
        """The sensors' height above the floor (their frame height less the floor plane's)."""
        return float(self.ir.sensors[0].z) - self.floor_z

    @property
    def axle_length(self) -> float:
        return 2 * self.wheels.y

    @property
    def encoder_resolution(self) -> float:
        """rad per tick."""
        return 2 * math.pi / self.encoders.ticks_per_revolution

    @property
    def reach(self) -> float:
        """Distance from the robot's origin to its farthest sensor."""
        return float(np.hypot(*self.ir_xy.T).max())

    def range_from_value(self, value) -> np.ndarray:
        """Distance whose mean reading is ``value`` (white surface): :func:`range_from_value` of its table."""
        return range_from_value(value, self.ir_lookup)

    @functools.cached_property
    def content_hash(self) -> str:
        """sha256 of the canonical JSON of the description: the same robot gives the same hash."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def range_from_value(value, table: np.ndarray) -> np.ndarray:
    """Distance whose mean reading is ``value`` (white surface): a lookup table's mean curve inverted.

    ``table`` has rows (distance, value, ...). The curve strictly decreases with
    distance (validated), so the inverse is the same piecewise-linear table read
    the other way; values above the first row give its distance, below the last
    row the last distance (the end rows hold). The one inversion of the table.
    """
    table = np.asarray(table, float)
    return np.interp(np.asarray(value, dtype=np.float64), table[::-1, 1], table[::-1, 0])


def robot_file(name: str) -> Path:
    """The shipped description of a robot by name (``deploy/robots/<name>.yaml``)."""
    return shipped(f"robots/{name}.yaml")


def shipped_robots() -> dict[str, Path]:
    return {p.stem: p for p in sorted(shipped("robots").glob("*.yaml"))}


def load_robot(path: str | Path) -> RobotDescription:
    """Load a robot description file; a broken one raises ``ManifestError`` naming file:line and field."""
    path = Path(path)
    if path.is_file() and path.stat().st_size > MAX_DESCRIPTION_BYTES:
        raise ManifestError(f"{path}: a robot description holds at most {MAX_DESCRIPTION_BYTES} bytes",
                            [f"{path}: {path.stat().st_size} bytes"])
    return load_model(path, RobotDescription)


def parse_robot(text: str, where: str) -> RobotDescription:
    """A description from its YAML text (as the bus serves it); errors name ``where``."""
    if len(text.encode()) > MAX_DESCRIPTION_BYTES:
        raise ManifestError(f"{where}: a robot description holds at most {MAX_DESCRIPTION_BYTES} bytes", [where])
    data, smap = parse_yaml(text, where)
    return validate(RobotDescription, data, smap)


@functools.cache
def shipped_robot(name: str = DEFAULT_ROBOT) -> RobotDescription:
    """A shipped robot's description, loaded once per process (``khepera3`` by default)."""
    path = robot_file(name)
    if not path.is_file():
        raise ManifestError(f"no shipped robot {name!r}", [f"known robots: {', '.join(shipped_robots())}"])
    return load_robot(path)


def robot_arg(value: str) -> RobotDescription:
    """A command line's ``--robot``: a shipped robot's name (``khepera3``, ``epuck``) or a description file."""
    if value in shipped_robots():
        return shipped_robot(value)
    path = Path(value)
    if not path.is_file():
        raise ManifestError(f"no robot {value!r}", [f"give a shipped robot ({', '.join(shipped_robots())}) or a "
                                                    f"description file (docs/robots.md)"])
    return load_robot(path)


#: A config field naming a robot description file: it must exist and be valid.
RobotFile = ValidFile(load_robot, "robot file")
