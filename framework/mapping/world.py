"""World files: the arena, its obstacles and the start pose of each robot; and their ground truth.

Pure (numpy + pydantic, no PyBullet): the mapping side imports it to score maps
against :func:`ground_truth`. Units are metres and degrees in the files.

Shape API: every obstacle (and each wall) is a :class:`Shape`, either a polygon
(``Shape.polygon``, an ``N x 2`` array, counter-clockwise) or a circle
(``Shape.circle``, ``(centre, radius)``), plus its IR reflectance ``red`` and
height. The simulator extrudes them; the ground truth rasterises them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import numpy as np
import pydantic
import yaml
from pydantic import BaseModel, ConfigDict, Field, PlainValidator
from pydantic_core import PydanticCustomError

from irmap.framework.errors import ManifestError
from irmap.framework.messages import Name
from irmap.framework.paths import ValidFile
from irmap.framework.yamlconf import SourceMap, load_model, validate
from irmap.framework.mapping.geometry import (cells_overlapping_polygon, clip_area, disc_polygon_distance, is_simple,
                                             rect, signed_area)
from irmap.framework.mapping.robot import shipped_robot

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()

# Limits: beyond them a world would not load within about a second and a few
# tens of MB (ground truth at occupancy.PAPER_RESOLUTION, the simulator's two
# scenes), so it is refused. Measured as docs/worlds.md ("Limits") describes.
MAX_ARENA_SIDE = 20.0  # m
MAX_OBSTACLES = 250
MAX_POLYGON_POINTS = 16
#: The obstacles' axis-aligned bounding boxes, summed (m^2): the raster tests
#: every cell of each box against each vertex.
MAX_OBSTACLE_AREA = 100.0
#: The obstacles' outlines, summed (m): the raster clips each cell along them
#: one by one, and a cylinder's IR outline has more vertices the larger it is.
MAX_OBSTACLE_PERIMETER = 150.0
MAX_WALL_THICKNESS = 1.0  # m
MAX_HEIGHT = 2.0  # m; a Khepera III is 0.07 m tall
#: Smallest length (m): well below the 2.5 cm cells and the IR sensors'
#: resolution, and keeps a cylinder's IR outline (simulation.CIRCLE_TOLERANCE) defined.
MIN_LENGTH = 0.001
#: Largest |x| or |y| of a centre, point or start position (m); the
#: placement rules then keep everything inside the arena.
MAX_COORD = 100.0
MAX_YAW = 360.0  # deg

_LIMITS = "docs/worlds.md, Limits"


def _within(lo: float, hi: float, unit: str, why: str = ""):
    def check(v: float) -> float:
        if lo == MIN_LENGTH and v <= 0:
            raise ValueError("must be > 0")
        if lo < 0 and not lo <= v <= hi:
            raise ValueError(f"must be between {lo:g} and {hi:g} {unit}")
        if v < lo:
            raise ValueError(f"must be at least {lo:g} {unit}")
        if v > hi:
            raise ValueError(f"must be at most {hi:g} {unit}{why}")
        return v

    return pydantic.AfterValidator(check)


def _length(hi: float, why: str = ""):
    return _within(MIN_LENGTH, hi, "m", why)


Coord = Annotated[float, _within(-MAX_COORD, MAX_COORD, "m")]
Vec2 = tuple[Coord, Coord]
Yaw = Annotated[float, _within(-MAX_YAW, MAX_YAW, "degrees")]
Red = Annotated[float, Field(ge=0.0, le=1.0)]
Pos = Annotated[float, _length(MAX_ARENA_SIDE)]
Side = Annotated[float, _length(MAX_ARENA_SIDE, f" (a larger arena would not load within ~1 s; {_LIMITS})")]
Height = Annotated[float, _length(MAX_HEIGHT)]
Thickness = Annotated[float, _length(MAX_WALL_THICKNESS)]


def _at_most(n: int, what: str):
    """Refuse a list over ``n`` items before its items are validated, so the refusal is quick."""
    def check(value: Any) -> Any:
        if isinstance(value, list) and len(value) > n:
            raise ValueError(f"at most {n} {what} ({len(value)} given; more would not load within ~1 s; {_LIMITS})")
        return value

    return pydantic.BeforeValidator(check)


class _Model(BaseModel):
    # No inf or nan anywhere, also when a model is built from data that did
    # not come through framework.yamlconf (which refuses them in files).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


@dataclass(frozen=True)
class Shape:
    """One footprint: exactly one of ``polygon`` / ``circle`` is set."""

    red: float
    height: float
    polygon: np.ndarray | None = None
    circle: tuple[np.ndarray, float] | None = None

    def bounds(self) -> tuple[float, float, float, float]:
        if self.polygon is not None:
            (x0, y0), (x1, y1) = self.polygon.min(0), self.polygon.max(0)
            return float(x0), float(y0), float(x1), float(y1)
        (cx, cy), r = self.circle
        return cx - r, cy - r, cx + r, cy + r

    def perimeter(self) -> float:
        if self.polygon is not None:
            return float(np.hypot(*(np.roll(self.polygon, -1, axis=0) - self.polygon).T).sum())
        return 2 * math.pi * self.circle[1]

    def disc_overlaps(self, centre: np.ndarray, radius: float) -> bool:
        """Whether an open disc overlaps this footprint with positive area."""
        if self.polygon is not None:
            return disc_polygon_distance(centre, self.polygon) < radius
        c, r = self.circle
        return float(np.hypot(*(np.asarray(centre) - c))) < radius + r


class _Obstacle(_Model):
    height: Height | None = None  # None: the arena's height
    red: Red = 1.0

    def shape(self, default_height: float) -> Shape:
        raise NotImplementedError


class Box(_Obstacle):
    type: Literal["box"]
    center: Vec2
    size: tuple[Pos, Pos]
    yaw_deg: Yaw = 0.0

    def shape(self, default_height: float) -> Shape:
        hx, hy = self.size[0] / 2, self.size[1] / 2
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        rot = np.array([[c, -s], [s, c]])
        poly = local @ rot.T + np.asarray(self.center)
        return Shape(self.red, self.height or default_height, polygon=poly)


class Cylinder(_Obstacle):
    type: Literal["cylinder"]
    center: Vec2
    radius: Pos

    def shape(self, default_height: float) -> Shape:
        return Shape(self.red, self.height or default_height, circle=(np.asarray(self.center, float), self.radius))


class Polygon(_Obstacle):
    type: Literal["polygon"]
    points: Annotated[list[Vec2], _at_most(MAX_POLYGON_POINTS, "points"), Field(min_length=3)]

    @pydantic.field_validator("points")
    @classmethod
    def _simple(cls, pts: list[Vec2]) -> list[Vec2]:
        poly = np.asarray(pts, float)
        if not is_simple(poly):
            raise ValueError("polygon intersects itself (list the points along its outline)")
        if abs(signed_area(poly)) < 1e-9:
            raise ValueError("polygon has no area (points are collinear or repeated)")
        return pts

    def shape(self, default_height: float) -> Shape:
        poly = np.asarray(self.points, float)
        if signed_area(poly) < 0:  # keep every polygon counter-clockwise
            poly = poly[::-1].copy()
        return Shape(self.red, self.height or default_height, polygon=poly)


_KINDS: dict[str, type[_Obstacle]] = {"box": Box, "cylinder": Cylinder, "polygon": Polygon}


def _dispatch(value: Any) -> _Obstacle:
    # Hand-made dispatch instead of a pydantic discriminated union: the union
    # puts its tag into error locations (obstacles.1.cylinder.radius), while a
    # user wants the path as written in the file (obstacles.1.radius).
    if isinstance(value, _Obstacle):
        return value
    if not isinstance(value, dict):
        raise PydanticCustomError("obstacle", "an obstacle is a mapping with a type: box, cylinder or polygon")
    kind = value.get("type")
    if kind not in _KINDS:
        raise _error(("type",), f"unknown obstacle type {kind!r} (allowed: box, cylinder, polygon)", kind)
    return _KINDS[kind].model_validate(value)


Obstacle = Annotated[Union[Box, Cylinder, Polygon], PlainValidator(_dispatch)]


def _error(loc: tuple, msg: str, value: Any) -> pydantic.ValidationError:
    return pydantic.ValidationError.from_exception_data(
        "World", [{"type": PydanticCustomError("world", msg), "loc": loc, "input": value}]
    )


class Arena(_Model):
    size: tuple[Side, Side]
    wall_thickness: Thickness = 0.02
    height: Height = 0.10


class Start(_Model):
    pose: tuple[Coord, Coord, Yaw]  # x (m), y (m), yaw (deg)


#: the most robots one world (and one ``sim`` node) holds
MAX_ROBOTS = 8


class RobotStart(_Model):
    """One robot of a world with several: its id on the bus and its start pose."""

    id: Name  # the <robot> of its bus keys
    pose: tuple[Coord, Coord, Yaw]  # x (m), y (m), yaw (deg)


class World(_Model):
    name: str
    arena: Arena
    obstacles: Annotated[list[Obstacle], _at_most(MAX_OBSTACLES, "obstacles")] = []
    #: the start pose of the one robot (its id is the ``sim`` node's ``robot``) ...
    start: Start | None = None
    #: ... or several robots, each with its id and start pose (one ``sim`` node drives them all)
    robots: Annotated[list[RobotStart], _at_most(MAX_ROBOTS, "robots")] = []

    def starts(self) -> list[tuple[str | None, tuple[float, float, float]]]:
        """``(id, pose)`` per robot, in file order; the id is None for the one robot of ``start``."""
        if self.robots:
            return [(r.id, tuple(r.pose)) for r in self.robots]
        return [(None, tuple(self.start.pose))]

    @pydantic.model_validator(mode="after")
    def _placement(self) -> World:
        # One validator for all placement rules so every problem is reported,
        # each at the obstacle (or start pose) it is about.
        errors = []
        if (self.start is None) == (not self.robots):
            msg = ("give the robot's start pose (start: {pose: [x, y, yaw]}) or several robots "
                   "(robots: [{id: a, pose: [x, y, yaw]}, ...]), not both" if self.start is not None
                   else "no robot: give start: {pose: [x, y, yaw]}, or robots: [{id: a, pose: [x, y, yaw]}, ...]")
            raise _error(("start",) if self.start is not None else (), msg, None)
        sx, sy = self.arena.size
        shapes = [ob.shape(self.arena.height) for ob in self.obstacles]
        for i, sh in enumerate(shapes):
            x0, y0, x1, y1 = sh.bounds()
            eps = 1e-9
            if x0 < -eps or y0 < -eps or x1 > sx + eps or y1 > sy + eps:
                errors.append({"type": PydanticCustomError("world", "obstacle lies outside the arena [0, {sx}] x [0, {sy}]",
                                                            {"sx": sx, "sy": sy}), "loc": ("obstacles", i), "input": None})
        r = K3.body.radius
        locs = [("start", "pose")] if self.start is not None else [("robots", k, "pose") for k in range(len(self.robots))]
        centres = [np.array(pose[:2], float) for _id, pose in self.starts()]
        for k, (loc, centre) in enumerate(zip(locs, centres)):
            for i, sh in enumerate(shapes):
                if sh.disc_overlaps(centre, r):
                    errors.append({"type": PydanticCustomError("world", "robot (radius {r} m) overlaps obstacles.{i}",
                                                                {"r": r, "i": i}), "loc": loc, "input": None})
            if not (r <= centre[0] <= sx - r and r <= centre[1] <= sy - r):
                errors.append({"type": PydanticCustomError("world", "robot (radius {r} m) overlaps a wall", {"r": r}),
                               "loc": loc, "input": None})
            for other in range(k):
                if np.hypot(*(centre - centres[other])) < 2 * r:
                    errors.append({"type": PydanticCustomError("world", "robot overlaps robots.{o} (their centres are "
                                                                "less than 2 x {r} m apart)", {"o": other, "r": r}),
                                   "loc": loc, "input": None})
        ids = [rb.id for rb in self.robots]
        for k, rid in enumerate(ids):
            if rid in ids[:k]:
                errors.append({"type": PydanticCustomError("world", "robot id {id} is given twice", {"id": rid}),
                               "loc": ("robots", k, "id"), "input": rid})
        area = sum((b[2] - b[0]) * (b[3] - b[1]) for b in (sh.bounds() for sh in shapes))
        perimeter = sum(sh.perimeter() for sh in shapes)
        for total, limit, what in ((area, MAX_OBSTACLE_AREA, f"bounding boxes cover {area:.1f} m^2"),
                                   (perimeter, MAX_OBSTACLE_PERIMETER, f"outlines add up to {perimeter:.1f} m")):
            if total > limit:
                msg = (f"the obstacles' {what}, over the limit of {limit:g} "
                       f"(the world would not load within ~1 s; {_LIMITS})")
                errors.append({"type": PydanticCustomError("world", msg), "loc": ("obstacles",), "input": None})
        if errors:
            raise pydantic.ValidationError.from_exception_data("World", errors)
        return self

    def walls(self) -> list[Shape]:
        """The four walls, outside the arena; the x walls own the corners."""
        sx, sy = self.arena.size
        t, h = self.arena.wall_thickness, self.arena.height
        rects = [(-t, -t, sx + t, 0.0), (-t, sy, sx + t, sy + t), (-t, 0.0, 0.0, sy), (sx, 0.0, sx + t, sy)]
        return [Shape(1.0, h, polygon=rect(*r)) for r in rects]

    def footprints(self) -> list[Shape]:
        """Walls first, then the obstacles in file order."""
        return self.walls() + [ob.shape(self.arena.height) for ob in self.obstacles]


def load_world(path: str | Path) -> World:
    """Load a world file; a broken one raises ``ManifestError`` naming file:line and field."""
    return load_model(path, World)


#: A config field naming a world file: it must exist and be a valid world.
WorldFile = ValidFile(load_world, "world file")


@dataclass(frozen=True)
class GroundTruth:
    """Occupancy on the global lattice (see docs/protocol.md).

    ``occupied[r, c]`` is global cell ``(i0 + r, j0 + c)``; global cell ``(i, j)``
    covers ``x in [j*res, (j+1)*res)``, ``y in [i*res, (i+1)*res)``;
    ``origin = (j0*res, i0*res)``.
    """

    occupied: np.ndarray
    origin: tuple[float, float]
    resolution: float
    i0: int
    j0: int

    def inside(self, cells: np.ndarray) -> np.ndarray:
        """Whether global ``(i, j)`` cells lie on this grid (the arena and its walls).

        Cells beyond the walls are not free space, they are outside the world:
        neither labelled for training nor scored.
        """
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        r, c = cells[:, 0] - self.i0, cells[:, 1] - self.j0
        h, w = self.occupied.shape
        return (r >= 0) & (r < h) & (c >= 0) & (c < w)

    def lookup(self, cells: np.ndarray) -> np.ndarray:
        """Occupancy of global ``(i, j)`` cells, ``int[N, 2]``; outside the grid is free."""
        cells = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        r, c = cells[:, 0] - self.i0, cells[:, 1] - self.j0
        h, w = self.occupied.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.zeros(len(cells), bool)
        out[inside] = self.occupied[r[inside], c[inside]]
        return out


#: Cells x vertices per band of :func:`ground_truth` (about 2 MB per float array).
_GT_BAND = 1 << 18


def ground_truth(world: World, resolution: float) -> GroundTruth:
    """Rasterise walls and obstacles: a cell is occupied if it overlaps one with positive area."""
    res = float(resolution)
    sx, sy = world.arena.size
    t = world.arena.wall_thickness
    # The 1e-9 keeps a wall face lying exactly on a lattice line from adding
    # a row of cells that would only touch it.
    j0, i0 = math.floor(-t / res + 1e-9), math.floor(-t / res + 1e-9)
    j1, i1 = math.ceil((sx + t) / res - 1e-9), math.ceil((sy + t) / res - 1e-9)
    occ = np.zeros((i1 - i0, j1 - j0), bool)
    for sh in world.footprints():
        x0, y0, x1, y1 = sh.bounds()
        ja, jb = max(math.floor(x0 / res), j0), min(math.ceil(x1 / res), j1)
        ia, ib = max(math.floor(y0 / res), i0), min(math.ceil(y1 / res), i1)
        if ja >= jb or ia >= ib:
            continue
        # Bands of rows: the polygon test holds a (cells x vertices) array, so a
        # large obstacle in one piece would cost memory in proportion to its area.
        per_cell = 1 if sh.circle is not None else len(sh.polygon)
        rows = max(1, _GT_BAND // ((jb - ja) * per_cell))
        for ra in range(ia, ib, rows):
            jj, ii = np.meshgrid(np.arange(ja, jb), np.arange(ra, min(ra + rows, ib)))
            if sh.circle is not None:
                (cx, cy), r = sh.circle
                dx = np.maximum(np.maximum(jj * res - cx, cx - (jj + 1) * res), 0.0)
                dy = np.maximum(np.maximum(ii * res - cy, cy - (ii + 1) * res), 0.0)
                hit = np.hypot(dx, dy) < r
            else:
                hit = cells_overlapping_polygon(sh.polygon, ii, jj, res)
            occ[ii[hit] - i0, jj[hit] - j0] = True
    return GroundTruth(occ, (j0 * res, i0 * res), res, i0, j0)


#: vertices of the polygon that stands in for a cylinder's circle in :func:`cell_coverage` (area error < 1e-4)
_CIRCLE_VERTICES = 256


def cell_coverage(world: World, truth: GroundTruth) -> np.ndarray:
    """The fraction of each occupied cell of ``truth`` that walls and obstacles cover, float[H, W] on its
    lattice (0 on free cells): each shape's area inside the cell, exact for polygons (a cylinder is a
    256-gon), summed over the shapes and capped at 1. A cell the ground truth calls occupied may hold a
    sliver of a surface only; this says how much (the protocol's ``grazed_*`` scores)."""
    res = truth.resolution
    cover = np.zeros(truth.occupied.shape)
    angles = np.linspace(0.0, 2 * np.pi, _CIRCLE_VERTICES, endpoint=False)
    for sh in world.footprints():
        if sh.circle is not None:
            (cx, cy), r = sh.circle
            poly = np.stack([cx + r * np.cos(angles), cy + r * np.sin(angles)], 1)
        else:
            poly = sh.polygon
        x0, y0, x1, y1 = sh.bounds()
        for i in range(math.floor(y0 / res), math.ceil(y1 / res)):
            for j in range(math.floor(x0 / res), math.ceil(x1 / res)):
                r_, c_ = i - truth.i0, j - truth.j0
                if 0 <= r_ < cover.shape[0] and 0 <= c_ < cover.shape[1] and truth.occupied[r_, c_]:
                    cover[r_, c_] += clip_area(poly, j * res, i * res, (j + 1) * res, (i + 1) * res) / res ** 2
    return np.minimum(cover, 1.0)


def random_world(seed: int, size: Vec2 = (1.6, 1.2), n: int = 8, name: str | None = None) -> World:
    """A random valid arena of ``n`` obstacles (boxes, cylinders, star polygons), deterministic per seed."""
    rng = np.random.default_rng(seed)
    sx, sy = size
    arena = {"size": [sx, sy], "wall_thickness": 0.02, "height": 0.10}
    # A user's mistake (irmap world random --size / --obstacles) is an error message, not a traceback.
    smap = SourceMap("world random")
    smap.overrides[()] = f"world random (--size {sx:g} {sy:g}, --obstacles {n})"
    validate(Arena, arena, smap, ("arena",), what="irmap world random: no such world can be made")
    problems = [f"{smap.where(())} arena.size: at least 0.3 m each (the start lies 0.15 m or more from the walls)"
                ] if min(sx, sy) < 0.3 else []
    if n > MAX_OBSTACLES:
        problems.append(f"{smap.where(())} obstacles: at most {MAX_OBSTACLES} obstacles ({_LIMITS})")
    if problems:
        raise ManifestError("irmap world random: no such world can be made", problems)
    area = perimeter = 0.0

    def r4(v):  # 0.1 mm / 0.0001 deg: what the file says is exactly what was validated
        return round(float(v), 4)

    start = [r4(rng.uniform(0.15, sx - 0.15)), r4(rng.uniform(0.15, sy - 0.15)), r4(rng.uniform(-180, 180))]
    obstacles: list[dict] = []
    clearance = K3.body.radius + 0.08  # room to turn around at the start
    for _ in range(50 * n):
        if len(obstacles) == n:
            break
        kind = rng.choice(["box", "cylinder", "polygon"])
        c = [r4(rng.uniform(0.1, sx - 0.1)), r4(rng.uniform(0.1, sy - 0.1))]
        red = r4(rng.choice([1.0, 1.0, rng.uniform(0.3, 1.0)]))
        if kind == "box":
            ob = {"type": "box", "center": c, "size": [r4(v) for v in rng.uniform(0.03, 0.25, 2)],
                  "yaw_deg": r4(rng.uniform(0, 180)), "red": red}
        elif kind == "cylinder":
            ob = {"type": "cylinder", "center": c, "radius": r4(rng.uniform(0.015, 0.08)), "red": red}
        else:
            # A star-shaped polygon (radius varies with angle) is always simple and often concave.
            k = int(rng.integers(3, 8))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(0.03, 0.14, k)
            pts = np.c_[c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)]
            ob = {"type": "polygon", "points": pts.round(4).tolist(), "red": red}
        try:
            cand = World.model_validate({"name": "x", "arena": arena, "obstacles": [ob], "start": {"pose": start}})
        except pydantic.ValidationError:
            continue
        sh = cand.obstacles[0].shape(0.1)
        if sh.disc_overlaps(np.array(start[:2]), clearance):
            continue
        x0, y0, x1, y1 = sh.bounds()
        if area + (x1 - x0) * (y1 - y0) > MAX_OBSTACLE_AREA or perimeter + sh.perimeter() > MAX_OBSTACLE_PERIMETER:
            continue
        area, perimeter = area + (x1 - x0) * (y1 - y0), perimeter + sh.perimeter()
        obstacles.append(ob)
    return validate(World, {"name": name or f"random_{seed}", "arena": arena, "obstacles": obstacles,
                            "start": {"pose": start}}, smap, what="irmap world random: no such world can be made")


def dump_world(world: World) -> str:
    """The world as YAML in the schema of docs/worlds.md (short lists in flow style)."""
    data = {
        "name": world.name,
        "arena": world.arena.model_dump(mode="json"),
        # obstacles one by one: the list's type is a dispatch pydantic cannot serialise
        "obstacles": [{"type": ob.type, **ob.model_dump(mode="json", exclude={"type"}, exclude_none=True)}
                      for ob in world.obstacles],
        "start": world.start.model_dump(mode="json"),
    }
    header = f"# {world.name}: generated by `irmap world random`; units m and degrees (docs/worlds.md)\n"
    return header + yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
