"""Simulated robots in one world: physics, IR sensors, odometry, controller.

One robot by default (the world's ``start``); a world with ``robots:`` holds
several, which collide with each other and see each other with their IR
sensors (:meth:`Simulation.step_all`). The first robot's draws are those of a
world of its own, so a one-robot world is simulated exactly as before.

Each :class:`Simulation` owns its PyBullet client (``p.DIRECT``), so several can
live in one process (training generates data from many worlds at once). Same
world and seed give a bit-identical sequence of :class:`SimStep`.

Physics (:class:`Physics`): one Bullet step per 16 ms control step, Webots'
basic time step for the Khepera III worlds (khepera3.md), with the friction
pyramid instead of Bullet's cone friction. With cone friction the solver does
not converge on the wheels' contacts in 10 iterations: driving an arc the
robot turned 23 % more than its wheels' kinematics say at 16 ms, and 2 % at the
4 ms substeps used before; with the pyramid it turns, spins and drives
straight within 0.2 % of them at 16 ms (tests/sim_pybullet/test_simulation.py),
which is what made the substeps unnecessary. The IR rays are cast in a scene
of their own (:class:`IRScene`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pybullet as p

from irmap.framework.mapping.robot import STEP_S, RobotDescription, shipped_robot
from irmap.sim_pybullet.controller import CONTROLLERS, DEFAULT_CONTROLLER
from irmap.sim_pybullet.robot import GROUP_FLOOR, GROUP_OBSTACLE, GROUP_RAY, GROUP_ROBOT, RayFan, Robot
from irmap.sim_pybullet.sensors import RED_BASE, RED_GAIN, IRCone, IRModel
from irmap.framework.mapping.geometry import triangulate
from irmap.framework.mapping.world import Shape, World

#: ``(ir, t) -> (left, right)`` wheel speeds (rad/s); one that also has ``see(pose, ir)`` is told the robot's true
#: pose before each call (controller.Explorer). Looked up each step: a test or bench may swap the controller.
Controller = Callable[[np.ndarray, float], tuple[float, float]]
#: Physics substeps per control step: one, of 16 ms (Webots' basic time step,
#: khepera3.md). The robot still cannot pass through a wall: Bullet keeps
#: contacts from 2 cm away (its contact breaking threshold), and at full
#: speed the robot covers 0.405 m/s * 16 ms = 6.5 mm in a step.
SUBSTEPS = 1
#: Contact solver iterations (Bullet's default is 50): with the friction
#: pyramid the wheels' rolling converges in 10 (module doc). The velocity
#: motors do not quite: the wheels turn 5 to 15 % slower than commanded (3 to
#: 11 % with the former 4 substeps), which odometry does not see (it counts
#: turns). Bullet's 50 bring that to 1 to 6 %, but cost a quarter more time and
#: let a body that hits a wall at full speed sink 6 mm into it for a step.
SOLVER_ITERATIONS = 10


@dataclass(frozen=True)
class Physics:
    """How Bullet integrates one control step; the defaults are the simulator's."""

    substeps: int = SUBSTEPS
    solver_iterations: int = SOLVER_ITERATIONS
    #: Bullet's cone friction (its default) instead of the friction pyramid.
    cone_friction: bool = False

    def __post_init__(self):
        if self.substeps < 1 or self.solver_iterations < 1:
            raise ValueError(f"substeps and solver_iterations must be >= 1: {self}")


#: The physics before it was made faster (4 substeps of 4 ms, cone friction):
#: kept so that ``irmap bench sim`` measures both side by side.
PHYSICS_BEFORE = Physics(substeps=4, solver_iterations=10, cone_friction=True)


@dataclass(frozen=True, slots=True)
class SimStep:
    t: float  # seconds after this step
    ir: np.ndarray  # float32[n] raw readings, one per sensor of the robot
    pose_true: np.ndarray  # float64[3] x, y (m), yaw (rad)
    pose_odom: np.ndarray  # float64[3] from the wheel encoders


class Odometry:
    """Differential-drive dead reckoning from encoder ticks (the robot description's encoders and wheels)."""

    def __init__(self, pose, angles: np.ndarray, robot: RobotDescription):
        self._res = robot.encoder_resolution
        self._wheel_r, self._axle = robot.wheels.radius, robot.axle_length
        self._x, self._y, self._th = (float(v) for v in pose)
        self._tl, self._tr = self._ticks(angles)

    def _ticks(self, angles) -> tuple[int, int]:
        return math.floor(angles[0] / self._res), math.floor(angles[1] / self._res)

    @property
    def pose(self) -> np.ndarray:
        return np.array([self._x, self._y, self._th])

    def update(self, angles) -> np.ndarray:
        tl, tr = self._ticks(angles)
        dl = (tl - self._tl) * self._res * self._wheel_r
        dr = (tr - self._tr) * self._res * self._wheel_r
        self._tl, self._tr = tl, tr
        ds, dth = (dl + dr) / 2, (dr - dl) / self._axle
        mid = self._th + dth / 2  # midpoint rule: exact for constant curvature to 2nd order
        self._x += ds * math.cos(mid)
        self._y += ds * math.sin(mid)
        th = self._th + dth
        self._th = math.atan2(math.sin(th), math.cos(th))
        return np.array([self._x, self._y, self._th])


def _static_body(client: int, shape_id: int, pos, yaw: float = 0.0) -> int:
    quat = p.getQuaternionFromEuler((0, 0, yaw))
    body = p.createMultiBody(0, shape_id, basePosition=pos, baseOrientation=quat, physicsClientId=client)
    # Rays (Bullet's default group, GROUP_RAY) must get through the mask as well as the robot.
    p.setCollisionFilterGroupMask(body, -1, GROUP_OBSTACLE, GROUP_ROBOT | GROUP_RAY, physicsClientId=client)
    return body


def build_world(client: int, world: World) -> dict[int, float]:
    """Floor, walls and obstacles as static bodies; returns body id -> red level."""
    plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client), physicsClientId=client)
    p.setCollisionFilterGroupMask(plane, -1, GROUP_FLOOR, GROUP_ROBOT, physicsClientId=client)
    red: dict[int, float] = {}
    shapes: list[Shape] = world.footprints()
    for sh in shapes:
        h = sh.height
        if sh.circle is not None:
            (cx, cy), r = sh.circle
            sid = p.createCollisionShape(p.GEOM_CYLINDER, radius=r, height=h, physicsClientId=client)
            red[_static_body(client, sid, [cx, cy, h / 2])] = sh.red
            continue
        if len(sh.polygon) == 4 and _is_rectangle(sh.polygon):
            # A box shape, not a mesh: Bullet's mesh hull grows by a 1 mm
            # collision margin, which a ray cast in this client would see
            # (the simulator's own rays use IRScene).
            e = sh.polygon[1] - sh.polygon[0]
            half = [np.hypot(*e) / 2, np.hypot(*(sh.polygon[2] - sh.polygon[1])) / 2, h / 2]
            sid = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
            cx, cy = sh.polygon.mean(0)
            red[_static_body(client, sid, [cx, cy, h / 2], math.atan2(e[1], e[0]))] = sh.red
            continue
        # Concave polygons must be solid where they are, not their hull: one
        # extruded convex prism per ear-clipping triangle.
        for piece in triangulate(sh.polygon):
            verts = [[x, y, z] for z in (0.0, h) for x, y in piece]
            sid = p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=client)
            red[_static_body(client, sid, [0, 0, 0])] = sh.red
    return red


def _is_rectangle(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    return bool(np.all(np.abs((e * np.roll(e, -1, axis=0)).sum(1)) < 1e-12))


#: Circles become polygons for the IR rays with sides this close to the circle (m).
CIRCLE_TOLERANCE = 1e-5
#: The IR rays start this far behind their sensor, inside the robot's body,
#: and their distance is shortened by as much: a sensor touching a face, or
#: pressed a little into it, reads 0 instead of missing it.
RAY_BACKOFF = 0.005


def _outline(sh: Shape) -> np.ndarray:
    if sh.polygon is not None:
        return sh.polygon
    (cx, cy), r = sh.circle
    n = max(8, math.ceil(math.pi / math.acos(1.0 - CIRCLE_TOLERANCE / r)))
    a = np.arange(n) * (2 * math.pi / n)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


#: IR reflectance (``red``, sensors.py) of another robot's body: that of a default wall. The
#: Khepera III's shell is not in khepera3.md; the sensors see it as they see the arena's walls.
ROBOT_RED = 1.0
#: where a robot's own body waits while its own rays are cast (it must not see itself), m below the floor
AWAY_Z = -100.0


class IRScene:
    """The world's surfaces for the IR rays: triangle meshes, in a PyBullet client of their own.

    Bullet casts a ray at a triangle mesh exactly and about twice as fast as
    at the physics client's convex shapes, whose collision margin had every
    polygon obstacle seen 1 mm too near, and grazing rays report hits up to
    0.3 m before any surface. Each footprint is the fence of its outline from
    the floor to its height: a horizontal ray only ever meets the sides. The
    physics client keeps its convex shapes (the robot collides with those).
    """

    def __init__(self, world: World):
        self.client = p.connect(p.DIRECT)
        #: body id -> the divisor of its hit distance, f = 0.2 + 0.8 red (sensors.py).
        self.factor: dict[int, float] = {}
        try:
            self._build(world)
        except BaseException:
            self.close()
            raise

    def _build(self, world: World) -> None:
        for sh in world.footprints():
            xy = _outline(sh)
            n = len(xy)
            verts = [[float(x), float(y), z] for z in (0.0, sh.height) for x, y in xy]
            tris = []
            for i in range(n):
                j = (i + 1) % n
                tris += [i, j, j + n, i, j + n, i + n]
            sid = p.createCollisionShape(p.GEOM_MESH, vertices=verts, indices=tris, physicsClientId=self.client)
            self.factor[p.createMultiBody(0, sid, physicsClientId=self.client)] = RED_BASE + RED_GAIN * sh.red

    def cast(self, start, end) -> list:
        return p.rayTestBatch(start, end, physicsClientId=self.client)

    def add_robots(self, n: int, robot: RobotDescription) -> list[int]:
        """``n`` robot bodies (vertical cylinders across the sensors' plane), away below the floor until placed."""
        z = robot.ir_height
        sid = p.createCollisionShape(p.GEOM_CYLINDER, radius=robot.body.radius, height=robot.body.height,
                                     physicsClientId=self.client)
        bodies = [p.createMultiBody(0, sid, basePosition=[0, 0, AWAY_Z], physicsClientId=self.client)
                  for _ in range(n)]
        for b in bodies:
            self.factor[b] = RED_BASE + RED_GAIN * ROBOT_RED
        self._robot_z = z
        return bodies

    def place(self, body: int, x: float, y: float, away: bool = False) -> None:
        p.resetBasePositionAndOrientation(body, [x, y, AWAY_Z if away else self._robot_z], [0, 0, 0, 1],
                                          physicsClientId=self.client)

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(self.client)
            self.client = None


@dataclass
class _Other:
    """A robot after the first of a world with several: its own body, odometry, controller and noise."""

    robot: Robot
    odom: Odometry
    controller: Controller
    rng: np.random.Generator
    ir: np.ndarray
    last: SimStep | None = None


def robot_seeds(seed: int, k: int) -> tuple[int | list[int], int]:
    """The IR noise seed and the controller seed of a world's robot ``k`` (robot 0: those of a world of its own)."""
    if k == 0:
        return seed, seed + 7919
    return [seed, k], seed + 7919 + 104729 * k


class Simulation:
    """``step()`` runs the controller and one control step of physics; a context manager.

    ``physics`` sets how Bullet integrates a step (:class:`Physics`);
    ``ir_cone`` casts several rays per IR sensor (:class:`~sim_pybullet.sensors.IRCone`;
    default: one ray, Webots' default); ``robot`` is the robot's description
    (default: the shipped Khepera III). Every robot of the world is built from
    it; ``step()`` returns the first robot's step, :meth:`step_all` every robot's.
    ``drive`` names the controller every robot drives with when ``controller``
    is not given (:data:`~sim_pybullet.controller.CONTROLLERS`: ``wander``, the
    default, or ``explore``).
    """

    def __init__(self, world: World, seed: int, step_s: float = STEP_S, controller: Controller | None = None,
                 *, physics: Physics = Physics(), ir_cone: IRCone | None = None,
                 robot: RobotDescription | None = None, drive: str = DEFAULT_CONTROLLER):
        self.world, self.step_s = world, float(step_s)
        self.description = robot = robot or shipped_robot()
        self.n_ir = robot.n_ir
        self.physics = physics
        starts = world.starts()
        self.ids = [rid for rid, _pose in starts]
        self.rng = np.random.default_rng(robot_seeds(seed, 0)[0])
        self.ir_model = IRModel(robot.ir_lookup)
        self.ir_cone = ir_cone if ir_cone is not None else IRCone()
        self._fan = RayFan(robot, self.ir_cone.offsets, backoff=RAY_BACKOFF)
        # A separate stream for the controller, so changing the sensor model
        # does not change the path the robot drives.
        if drive not in CONTROLLERS:
            raise ValueError(f"Simulation: drive={drive!r} is no controller; give one of {', '.join(CONTROLLERS)}")
        steer = CONTROLLERS[drive]
        self.controller = controller if controller is not None else steer(robot_seeds(seed, 0)[1], robot=robot)
        self.ir_scene = IRScene(world)
        self._ir_bodies = self.ir_scene.add_robots(len(starts), robot) if len(starts) > 1 else []
        self.others: list[_Other] = []
        self.client = p.connect(p.DIRECT)
        try:
            p.setGravity(0, 0, -9.81, physicsClientId=self.client)
            p.setPhysicsEngineParameter(fixedTimeStep=self.step_s, numSubSteps=physics.substeps,
                                        deterministicOverlappingPairs=1,
                                        numSolverIterations=physics.solver_iterations,
                                        enableConeFriction=int(physics.cone_friction), physicsClientId=self.client)
            self.red = build_world(self.client, world)
            bots = [Robot(self.client, (x, y, math.radians(yaw_deg)), robot) for _id, (x, y, yaw_deg) in starts]
            self.robot = bots[0]
            self._settle()
            self.odom = Odometry(self.robot.pose(), self.robot.wheel_angles(), robot)
            for k, bot in enumerate(bots[1:], start=1):
                noise, steer_seed = robot_seeds(seed, k)
                self.others.append(_Other(bot, Odometry(bot.pose(), bot.wheel_angles(), robot), steer(steer_seed, robot=robot),
                                          np.random.default_rng(noise), np.zeros(self.n_ir, np.float32)))
        except BaseException:
            p.disconnect(self.client)
            self.ir_scene.close()
            raise
        self.t = 0.0
        if self.others:
            poses = [self.robot.pose_tuple()] + [o.robot.pose_tuple() for o in self.others]
            self._place(poses)
            self.ir = self._read_ir_of(0, poses)
            for k, o in enumerate(self.others, start=1):
                o.ir = self._read_ir_of(k, poses)
        else:
            self.ir = self._read_ir(self.robot.pose())

    def _settle(self) -> None:
        # Let the robot drop onto its wheels and caster before time starts.
        for _ in range(10):
            p.stepSimulation(physicsClientId=self.client)

    def table_distances(self, pose) -> np.ndarray:
        """Per sensor, the distance the lookup table is read at (IRCone's ``D``; the last row's for a miss)."""
        hits = self.ir_scene.cast(*self._fan.world(pose))
        length, back, factor = self._fan.length, self._fan.backoff, self.ir_scene.factor
        if self.ir_cone.single:
            # The default: a plain loop over a few hits beats numpy at this size.
            d = [self.ir_model.max_range] * len(hits)
            for k, (body, _link, frac, _pos, _normal) in enumerate(hits):
                if body >= 0:
                    d[k] = max(frac * length - back, 0.0) / factor[body]
            return np.array(d)
        dist = np.array([max(h[2] * length - back, 0.0) if h[0] >= 0 else math.inf for h in hits]).reshape(self.n_ir, -1)
        f = np.array([factor[h[0]] if h[0] >= 0 else 1.0 for h in hits]).reshape(self.n_ir, -1)
        return self.ir_cone.table_distance(dist, f, self.ir_model.max_range)

    def _read_ir(self, pose, rng: np.random.Generator | None = None) -> np.ndarray:
        return self.ir_model.read(self.table_distances(pose), self.rng if rng is None else rng)

    def _place(self, poses) -> None:
        """Every robot's body where it is, for the others' rays."""
        for body, (x, y, _yaw) in zip(self._ir_bodies, poses):
            self.ir_scene.place(body, x, y)

    def _read_ir_of(self, k: int, poses) -> np.ndarray:
        """Robot ``k``'s readings: the others' bodies in place, its own out of the way."""
        body, (x, y, _yaw) = self._ir_bodies[k], poses[k]
        self.ir_scene.place(body, x, y, away=True)
        try:
            return self._read_ir(poses[k], self.rng if k == 0 else self.others[k - 1].rng)
        finally:
            self.ir_scene.place(body, x, y)

    def _command(self, controller: Controller, robot: Robot, ir: np.ndarray) -> tuple[float, float]:
        """A robot's wheel speeds from its controller, told first where it is if it steers by that (``see``)."""
        see = getattr(controller, "see", None)
        if see is not None:
            see(robot.pose_tuple(), ir)
        return controller(ir, self.t)

    def step(self) -> SimStep:
        """One control step of every robot; the first robot's step (:meth:`step_all`: every robot's)."""
        self.robot.set_wheels(*self._command(self.controller, self.robot, self.ir))
        for o in self.others:
            o.robot.set_wheels(*self._command(o.controller, o.robot, o.ir))
        p.stepSimulation(physicsClientId=self.client)
        self.t += self.step_s
        pose = self.robot.pose_tuple()
        if self.others:
            poses = [pose] + [o.robot.pose_tuple() for o in self.others]
            self._place(poses)
            self.ir = self._read_ir_of(0, poses)
            for k, o in enumerate(self.others, start=1):
                o.ir = self._read_ir_of(k, poses)
                o.last = SimStep(self.t, o.ir.copy(), np.array(poses[k]), o.odom.update(o.robot.wheel_angles_tuple()))
        else:
            self.ir = self._read_ir(pose)
        odom = self.odom.update(self.robot.wheel_angles_tuple())
        return SimStep(self.t, self.ir.copy(), np.array(pose), odom)

    def step_all(self) -> list[SimStep]:
        """One control step; each robot's :class:`SimStep`, in the world's order."""
        first = self.step()
        return [first] + [o.last for o in self.others]

    def close(self) -> None:
        if self.client is not None:
            p.disconnect(self.client)
            self.client = None
        self.ir_scene.close()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
