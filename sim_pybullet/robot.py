"""The Khepera III as a PyBullet body, built from ``khepera3`` (../shared/khepera3.md).

A URDF string, written to a temporary file once per process: a base link with
the body cylinder and the caster sphere, two continuous wheel joints. The robot
frame is khepera3.md's: x forward, y left, z up, the floor contact plane at
``z = WHEEL_Z - WHEEL_RADIUS`` (so the frame's origin sits that far below the floor).

The wheels collide as spheres of the wheel radius, and with the floor only.
What the floor feels of a wheel is one contact point under its centre, which a
sphere gives exactly, and a sphere's collision margin is its radius, so it
rolls at the wheel's radius as it is. With 3 mm wide cylinders (their radius
cut by Bullet's 1 mm margin to roll right) the robot drove 4 cm to the side in
64 cm commanded straight. The sphere's 21 mm half-width is never felt: the real
wheels lie inside the body's footprint, so nothing but the floor touches them.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pybullet as p

from irmap.framework.mapping import khepera3 as k3

#: Collision groups (bits). A ray's own group is Bullet's default, 1
#: (GROUP_RAY), and a body whose mask has that bit gets every ray tested
#: against it (``rayTestBatch``'s collisionFilterMask only sorts the hits
#: afterwards): only obstacles have it, so rays skip the robot, on whose body
#: the sensors sit, in Bullet's broadphase. With the robot in the rays' mask a
#: ray test in the physics client took 3 times as long.
GROUP_RAY, GROUP_ROBOT, GROUP_FLOOR, GROUP_OBSTACLE = 1, 2, 4, 8
#: Height of the robot frame's origin above the floor: negative (khepera3.md, "Frame").
FRAME_Z = -k3.FLOOR_Z


def _cyl_inertia(m: float, r: float, h: float) -> tuple[float, float]:
    """(about the axis, about a diameter) of a solid cylinder."""
    return m * r * r / 2, m * (3 * r * r + h * h) / 12


def _urdf() -> str:
    body_mass = k3.MASS - 2 * k3.WHEEL_MASS  # khepera3.md's 0.69 kg is the whole robot
    bz, bd = _cyl_inertia(body_mass, k3.BODY_RADIUS, k3.BODY_HEIGHT)
    # The wheels' inertia is the real (cylindrical) wheel's, whatever shape collides.
    wa, wd = _cyl_inertia(k3.WHEEL_MASS, k3.WHEEL_RADIUS, k3.WHEEL_WIDTH)
    bx, by, bzc = k3.BODY_CENTER
    cx, cy, cz = k3.CASTER_CENTER

    def wheel(name: str, y: float) -> str:
        return f"""
  <link name="{name}_wheel">
    <inertial><mass value="{k3.WHEEL_MASS}"/>
      <inertia ixx="{wd}" iyy="{wa}" izz="{wd}" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><geometry><sphere radius="{k3.WHEEL_RADIUS}"/></geometry></collision>
  </link>
  <joint name="{name} wheel motor" type="continuous">
    <parent link="body"/><child link="{name}_wheel"/>
    <origin xyz="0 {y} {k3.WHEEL_Z}"/><axis xyz="0 1 0"/>
  </joint>"""

    return f"""<?xml version="1.0"?>
<robot name="khepera3">
  <link name="body">
    <inertial><origin xyz="{k3.COM[0]} {k3.COM[1]} {k3.COM[2]}"/><mass value="{body_mass}"/>
      <inertia ixx="{bd}" iyy="{bd}" izz="{bz}" ixy="0" ixz="0" iyz="0"/></inertial>
    <collision><origin xyz="{bx} {by} {bzc}"/>
      <geometry><cylinder radius="{k3.BODY_RADIUS}" length="{k3.BODY_HEIGHT}"/></geometry></collision>
    <collision><origin xyz="{cx} {cy} {cz}"/>
      <geometry><sphere radius="{k3.CASTER_RADIUS}"/></geometry></collision>
  </link>{wheel("left", k3.WHEEL_Y)}{wheel("right", -k3.WHEEL_Y)}
</robot>
"""


_URDF_PATH: str | None = None


def _urdf_path() -> str:
    global _URDF_PATH
    if _URDF_PATH is None or not os.path.exists(_URDF_PATH):
        fd, path = tempfile.mkstemp(prefix="khepera3_", suffix=".urdf")
        with os.fdopen(fd, "w") as f:
            f.write(_urdf())
        _URDF_PATH = path
    return _URDF_PATH


def sensor_poses(pose) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of the nine IR sensors and their headings (rad) for a robot pose (x, y, yaw)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    xy = k3.IR_XY @ np.array([[c, s], [-s, c]]) + (x, y)
    return xy, k3.IR_HEADING + yaw


class RayFan:
    """The IR rays in the robot frame: ``n`` per sensor at heading offsets ``offsets`` (rad), sensor-major.

    ``world(pose)`` gives their start and end points (lists of ``9 n``
    ``(x, y, z)``), horizontal at the sensors' height. Each ray reaches
    ``IR_RAY_LENGTH`` past its sensor and starts ``backoff`` behind it.
    Plain floats: for a few dozen rays a Python loop beats numpy's per-call cost.
    """

    def __init__(self, offsets=(0.0,), backoff: float = 0.0):
        offsets = np.asarray(offsets, float).ravel()
        self.n, self.backoff = len(offsets), float(backoff)
        self.length = k3.IR_RAY_LENGTH + self.backoff
        heading = (k3.IR_HEADING[:, None] + offsets[None, :]).ravel()
        unit = np.column_stack([np.cos(heading), np.sin(heading)])
        start = np.repeat(k3.IR_XY, self.n, axis=0) - self.backoff * unit
        self._rays = [(float(sx), float(sy), float(ux), float(uy))
                      for (sx, sy), (ux, uy) in zip(start, self.length * unit)]

    def world(self, pose) -> tuple[list[tuple[float, float, float]], list[tuple[float, float, float]]]:
        x, y, yaw = (float(v) for v in pose)
        c, s = math.cos(yaw), math.sin(yaw)
        z = k3.IR_HEIGHT
        start, end = [], []
        for sx, sy, vx, vy in self._rays:
            px, py = x + c * sx - s * sy, y + s * sx + c * sy
            start.append((px, py, z))
            end.append((px + c * vx - s * vy, py + s * vx + c * vy, z))
        return start, end


_CENTRE_RAYS = RayFan()


class Robot:
    """One Khepera III in a PyBullet client; wheels 0 (left) and 1 (right)."""

    def __init__(self, client: int, pose):
        self.client = client
        self.id = p.loadURDF(_urdf_path(), flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        self.wheels = (0, 1)
        self._wheel_list = list(self.wheels)
        self._forces = [k3.MAX_WHEEL_TORQUE] * 2
        # The body and caster meet walls, obstacles and the floor; the wheels the floor only (module doc).
        p.setCollisionFilterGroupMask(self.id, -1, GROUP_ROBOT, GROUP_OBSTACLE | GROUP_FLOOR, physicsClientId=client)
        for w in self.wheels:
            p.setCollisionFilterGroupMask(self.id, w, GROUP_ROBOT, GROUP_FLOOR, physicsClientId=client)
        # Webots' contact friction (khepera3.md): wheels 0.45, body and caster 0.1.
        # Bullet multiplies the two bodies' coefficients; floor and walls are 1.
        p.changeDynamics(self.id, -1, lateralFriction=k3.BODY_FRICTION, physicsClientId=client)
        for w in self.wheels:
            p.changeDynamics(self.id, w, lateralFriction=k3.WHEEL_FRICTION, physicsClientId=client)
        # The base's PyBullet position is its centre of mass, not the robot frame.
        self._com = tuple(p.getDynamicsInfo(self.id, -1, physicsClientId=client)[3])
        self.reset(pose)
        self.set_wheels(0.0, 0.0)

    def reset(self, pose) -> None:
        x, y, yaw = pose
        quat = p.getQuaternionFromEuler((0, 0, yaw))
        rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        com = np.array([x, y, FRAME_Z]) + rot @ np.asarray(self._com)
        p.resetBasePositionAndOrientation(self.id, com.tolist(), quat, physicsClientId=self.client)
        for w in self.wheels:
            p.resetJointState(self.id, w, 0.0, 0.0, physicsClientId=self.client)

    def set_wheels(self, left: float, right: float) -> None:
        """Wheel speeds (rad/s), clipped to the motors' maximum, at the motors' torque."""
        m = k3.MAX_WHEEL_SPEED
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
        """Start and end points (9 x 3) of the horizontal IR rays, at the sensors' height."""
        start, end = _CENTRE_RAYS.world(pose)
        return np.array(start), np.array(end)
