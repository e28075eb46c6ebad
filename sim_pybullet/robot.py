"""A robot as a PyBullet body, built from its description (framework/mapping/robot.py).

A URDF string, written to a temporary file once per process and robot: a base
link with the body cylinder and the caster spheres, two continuous wheel joints.
The robot frame is the description's: x forward, y left, z up, the floor contact
plane at ``z = wheels.z - wheels.radius`` (for the Khepera III the frame's origin
sits that far below the floor, khepera3.md).

The wheels collide as spheres of the wheel radius, and with the floor only.
What the floor feels of a wheel is one contact point under its centre, which a
sphere gives exactly, and a sphere's collision margin is its radius, so it
rolls at the wheel's radius as it is. With 3 mm wide cylinders (their radius
cut by Bullet's 1 mm margin to roll right) the robot drove 4 cm to the side in
64 cm commanded straight. The sphere's 21 mm half-width is never felt: the real
wheels lie inside the body's footprint, so nothing but the floor touches them.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile

import numpy as np
import pybullet as p

from irmap.framework.mapping.robot import RobotDescription

#: Collision groups (bits). A ray's own group is Bullet's default, 1
#: (GROUP_RAY), and a body whose mask has that bit gets every ray tested
#: against it (``rayTestBatch``'s collisionFilterMask only sorts the hits
#: afterwards): only obstacles have it, so rays skip the robot, on whose body
#: the sensors sit, in Bullet's broadphase. With the robot in the rays' mask a
#: ray test in the physics client took 3 times as long.
GROUP_RAY, GROUP_ROBOT, GROUP_FLOOR, GROUP_OBSTACLE = 1, 2, 4, 8


def _cyl_inertia(m: float, r: float, h: float) -> tuple[float, float]:
    """(about the axis, about a diameter) of a solid cylinder."""
    return m * r * r / 2, m * (3 * r * r + h * h) / 12


def _urdf(robot: RobotDescription) -> str:
    body, wh = robot.body, robot.wheels
    body_mass = body.mass - 2 * wh.mass  # the description's mass is the whole robot's
    bz, bd = _cyl_inertia(body_mass, body.radius, body.height)
    # The wheels' inertia is the real (cylindrical) wheel's, whatever shape collides.
    wa, wd = _cyl_inertia(wh.mass, wh.radius, wh.width)
    bx, by, bzc = body.center
    com = body.center_of_mass
    casters = "".join(f"""
    <collision><origin xyz="{c.center[0]} {c.center[1]} {c.center[2]}"/>
      <geometry><sphere radius="{c.radius}"/></geometry></collision>""" for c in robot.casters)

    def wheel(name: str, y: float) -> str:
        return f"""
  <link name="{name}_wheel">
    <inertial><mass value="{wh.mass}"/>
      <inertia ixx="{wd}" iyy="{wa}" izz="{wd}" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><geometry><sphere radius="{wh.radius}"/></geometry></collision>
  </link>
  <joint name="{name} wheel motor" type="continuous">
    <parent link="body"/><child link="{name}_wheel"/>
    <origin xyz="0 {y} {wh.z}"/><axis xyz="0 1 0"/>
  </joint>"""

    return f"""<?xml version="1.0"?>
<robot name="{robot.name}">
  <link name="body">
    <inertial><origin xyz="{com[0]} {com[1]} {com[2]}"/><mass value="{body_mass}"/>
      <inertia ixx="{bd}" iyy="{bd}" izz="{bz}" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><origin xyz="{bx} {by} {bzc}"/>
      <geometry><cylinder radius="{body.radius}" length="{body.height}"/></geometry></collision>{casters}
  </link>{wheel("left", wh.y)}{wheel("right", -wh.y)}
</robot>
"""


@contextlib.contextmanager
def _urdf_file(robot: RobotDescription):
    """The robot's URDF in a temporary file while PyBullet loads it (it loads robots from files only), removed
    once loaded: a node leaves with os._exit, past atexit, and every simulator process left one in /tmp."""
    fd, path = tempfile.mkstemp(prefix=f"{robot.name}_", suffix=".urdf")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(_urdf(robot))
        yield path
    finally:
        try:
            os.unlink(path)
        except OSError:
            pass


class RayFan:
    """The IR rays in the robot frame: ``n`` per sensor at heading offsets ``offsets`` (rad), sensor-major.

    ``world(pose)`` gives their start and end points (lists of ``sensors x n``
    ``(x, y, z)``), horizontal at the sensors' height. Each ray reaches the
    robot's ``ir_ray_length`` past its sensor and starts ``backoff`` behind it.
    Plain floats: for a few dozen rays a Python loop beats numpy's per-call cost.
    """

    def __init__(self, robot: RobotDescription, offsets=(0.0,), backoff: float = 0.0):
        offsets = np.asarray(offsets, float).ravel()
        self.n, self.backoff = len(offsets), float(backoff)
        self.length = robot.ir_ray_length + self.backoff
        self.z = robot.ir_height
        heading = (robot.ir_heading[:, None] + offsets[None, :]).ravel()
        unit = np.column_stack([np.cos(heading), np.sin(heading)])
        start = np.repeat(robot.ir_xy, self.n, axis=0) - self.backoff * unit
        self._rays = [(float(sx), float(sy), float(ux), float(uy))
                      for (sx, sy), (ux, uy) in zip(start, self.length * unit)]

    def world(self, pose) -> tuple[list[tuple[float, float, float]], list[tuple[float, float, float]]]:
        x, y, yaw = (float(v) for v in pose)
        c, s = math.cos(yaw), math.sin(yaw)
        z = self.z
        start, end = [], []
        for sx, sy, vx, vy in self._rays:
            px, py = x + c * sx - s * sy, y + s * sx + c * sy
            start.append((px, py, z))
            end.append((px + c * vx - s * vy, py + s * vx + c * vy, z))
        return start, end


class Robot:
    """One robot in a PyBullet client, built from its description; wheels 0 (left) and 1 (right)."""

    def __init__(self, client: int, pose, robot: RobotDescription):
        self.client = client
        self.description = robot
        #: height of the robot frame's origin above the floor: negative for the Khepera III (khepera3.md, "Frame")
        self.frame_z = -robot.floor_z
        self._centre_rays = RayFan(robot)
        with _urdf_file(robot) as urdf:
            self.id = p.loadURDF(urdf, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        self.wheels = (0, 1)
        self._wheel_list = list(self.wheels)
        self._forces = [robot.wheels.max_torque] * 2
        self._max_speed = robot.wheels.max_speed
        # The body and caster meet walls, obstacles and the floor; the wheels the floor only (module doc).
        p.setCollisionFilterGroupMask(self.id, -1, GROUP_ROBOT, GROUP_OBSTACLE | GROUP_FLOOR, physicsClientId=client)
        for w in self.wheels:
            p.setCollisionFilterGroupMask(self.id, w, GROUP_ROBOT, GROUP_FLOOR, physicsClientId=client)
        # Webots' contact friction (khepera3.md for the Khepera III: wheels 0.45, body and caster 0.1).
        # Bullet multiplies the two bodies' coefficients; floor and walls are 1.
        p.changeDynamics(self.id, -1, lateralFriction=robot.body.friction, physicsClientId=client)
        for w in self.wheels:
            p.changeDynamics(self.id, w, lateralFriction=robot.wheels.friction, physicsClientId=client)
        # The base's PyBullet position is its centre of mass, not the robot frame.
        self._com = tuple(p.getDynamicsInfo(self.id, -1, physicsClientId=client)[3])
        self.reset(pose)
        self.set_wheels(0.0, 0.0)

    def reset(self, pose) -> None:
        x, y, yaw = pose
        quat = p.getQuaternionFromEuler((0, 0, yaw))
        rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        com = np.array([x, y, self.frame_z]) + rot @ np.asarray(self._com)
        p.resetBasePositionAndOrientation(self.id, com.tolist(), quat, physicsClientId=self.client)
        for w in self.wheels:
            p.resetJointState(self.id, w, 0.0, 0.0, physicsClientId=self.client)

    def set_wheels(self, left: float, right: float) -> None:
        """Wheel speeds (rad/s), clipped to the motors' maximum, at the motors' torque."""
        m = self._max_speed
        v = [min(max(float(left), -m), m), min(max(float(right), -m), m)]
        p.setJointMotorControlArray(self.id, self._wheel_list, p.VELOCITY_CONTROL, targetVelocities=v,
                                    forces=self._forces, physicsClientId=self.client)

    def _state(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        return p.getBasePositionAndOrientation(self.id, physicsClientId=self.client)

    def pose(self) -> np.ndarray:
        """True pose (x, y, yaw) of the robot frame, projected on the floor."""
        return np.array(self.pose_tuple())

    def pose_tuple(self) -> tuple[float, float, float]:
        """:meth:`pose` as plain floats."""
        (px, py, _pz), (qx, qy, qz, qw) = self._state()
        # The first two rows of the rotation matrix of the (unit) quaternion.
        r00, r01, r02 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qz * qw), 2.0 * (qx * qz + qy * qw)
        r10, r11, r12 = 2.0 * (qx * qy + qz * qw), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qx * qw)
        cx, cy, cz = self._com
        return px - (r00 * cx + r01 * cy + r02 * cz), py - (r10 * cx + r11 * cy + r12 * cz), math.atan2(r10, r00)

    def tilt(self) -> float:
        """Angle (rad) between the body's up axis and the vertical: 0 on a flat floor."""
        _, (qx, qy, _qz, _qw) = self._state()
        return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy))))

    def wheel_angles(self) -> np.ndarray:
        return np.array(self.wheel_angles_tuple())

    def wheel_angles_tuple(self) -> tuple[float, float]:
        """:meth:`wheel_angles` (rad, left and right) as plain floats."""
        (left, *_), (right, *_) = p.getJointStates(self.id, self._wheel_list, physicsClientId=self.client)
        return left, right

    def rays(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """Start and end points (sensors x 3) of the horizontal IR rays, at the sensors' height."""
        start, end = self._centre_rays.world(pose)
        return np.array(start), np.array(end)
