"""Facts about the Khepera III, defined once.

Source: ../shared/khepera3.md (figures of the Webots Khepera III model and the
K-Team user manual v2.2), and the reference paper (Yatim & Buniyamin) for the
range and grid cell size. Pure data: no PyBullet import.
"""

from __future__ import annotations

import math

import numpy as np

#: IR sensor names, in the order Webots and the real robot number them.
IR_NAMES = tuple(f"ds{i}" for i in range(9))

#: IR sensor poses in the robot frame: x (m), y (m), z (m), heading (deg).
#: ds7 really points at -140.8 deg, not the mirror of ds0 (khepera3.md).
IR_POSES = np.array(
    [
        [-0.0404, 0.0496, 0.027, 129.2],
        [0.0148, 0.0630, 0.027, 76.7],
        [0.0488, 0.0454, 0.027, 42.8],
        [0.0656, 0.0155, 0.027, 13.3],
        [0.0656, -0.0155, 0.027, -13.4],
        [0.0488, -0.0454, 0.027, -42.9],
        [0.0148, -0.0630, 0.027, -76.8],
        [-0.0404, -0.0496, 0.027, -140.8],
        [-0.0550, 0.0, 0.027, 180.0],
    ]
)
IR_XY = IR_POSES[:, :2]
IR_HEADING = np.radians(IR_POSES[:, 3])

#: Lookup table: distance (m) -> raw value, relative noise. White obstacle,
#: black floor, calibrated on a real Khepera III (khepera3.md).
IR_LOOKUP = np.array(
    [
        [0.0, 3983, 0.0015],
        [0.0045, 3967, 0.0010],
        [0.0090, 3947, 0.0024],
        [0.0135, 3561, 0.0955],
        [0.0180, 2645, 0.1913],
        [0.0225, 1945, 0.2228],
        [0.0270, 1426, 0.2336],
        [0.0315, 1093, 0.2315],
        [0.0360, 841, 0.2403],
        [0.0405, 653, 0.2669],
        [0.0495, 420, 0.2315],
        [0.0585, 284, 0.2059],
        [0.0675, 193, 0.1462],
        [0.0765, 138, 0.1477],
        [0.0855, 101, 0.1195],
        [0.0945, 78, 0.1478],
        [0.1035, 60, 0.2162],
        [0.1530, 23, 0.5235],
        [0.2520, 11, 0.8371],
        [0.3510, 10, 0.9243],
        [0.4455, 7, 1.0],
    ]
)
#: Ray length: the last row of the lookup table.
IR_RAY_LENGTH = float(IR_LOOKUP[-1, 0])
#: Useful IR range (the paper, section III-B: "a maximum range of 30 cm").
IR_MAX_RANGE = 0.30

#: Body cylinder (khepera3.md).
BODY_RADIUS = 0.064
BODY_HEIGHT = 0.062
BODY_CENTER = (0.0035, 0.0, 0.042)
MASS = 0.69
COM = (0.011, 0.0, 0.032)
#: Caster sphere.
CASTER_RADIUS = 0.0027
CASTER_CENTER = (0.0449, 0.0, 0.006)
#: Wheels.
WHEEL_RADIUS = 0.0212
WHEEL_WIDTH = 0.003
WHEEL_MASS = 0.01
WHEEL_Y = 0.0458
WHEEL_Z = 0.0245
AXLE_LENGTH = 2 * WHEEL_Y
#: The floor contact plane in the robot frame (khepera3.md: z = +0.0033 m):
#: the bottom of the wheels.
FLOOR_Z = WHEEL_Z - WHEEL_RADIUS
#: Height of the IR sensors above the floor (khepera3.md: "about 0.0237 m"):
#: their frame height less the floor plane's.
IR_HEIGHT = float(IR_POSES[0, 2]) - FLOOR_Z
MAX_WHEEL_SPEED = 19.1  # rad/s, about 0.405 m/s at the rim
MAX_WHEEL_TORQUE = 0.057  # N m
#: Encoder resolution (Webots): 2*pi/440 rad per tick.
ENCODER_RESOLUTION = 2 * math.pi / 440
#: Friction in the Webots worlds.
WHEEL_FRICTION = 0.45
BODY_FRICTION = 0.1
#: Webots' basic time step for the Khepera III worlds (s).
STEP_S = 0.016

#: Grid cell size used by the paper (2.5 cm).
PAPER_RESOLUTION = 0.025
