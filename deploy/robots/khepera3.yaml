# The Khepera III, as irmap simulates and maps with it: an irmap robot description
# (format irmap.robot/1, documented in docs/robots.md).
#
# Source: ../shared/khepera3.md (the Webots Khepera III model and the K-Team user
# manual v2.2); the useful IR range is the reference paper's (Yatim & Buniyamin,
# section III-B). Frame: x forward, y left, z up, lengths in metres, angles in degrees.
format: irmap.robot/1
name: khepera3
description: K-Team Khepera III, nine infra-red proximity sensors (Webots model)
body:
  radius: 0.064
  height: 0.062
  center: [0.0035, 0.0, 0.042]
  mass: 0.69              # the whole robot, wheels included
  center_of_mass: [0.011, 0.0, 0.032]
  friction: 0.1           # Webots' contact friction of the body and caster
casters:
  - radius: 0.0027
    center: [0.0449, 0.0, 0.006]
wheels:
  radius: 0.0212
  width: 0.003
  mass: 0.01
  y: 0.0458               # half the axle: wheel centres at y = +-0.0458
  z: 0.0245               # wheel centres' height in the robot frame
  max_speed: 19.1         # rad/s, about 0.405 m/s at the rim
  max_torque: 0.057       # N m
  friction: 0.45
encoders:
  ticks_per_revolution: 440
ir:
  # x, y, z of each sensor in the robot frame and its heading; ds7 really points at
  # -140.8 deg, not the mirror of ds0 (khepera3.md)
  sensors:
    - {name: ds0, x: -0.0404, y: 0.0496, z: 0.027, heading_deg: 129.2}
    - {name: ds1, x: 0.0148, y: 0.0630, z: 0.027, heading_deg: 76.7}
    - {name: ds2, x: 0.0488, y: 0.0454, z: 0.027, heading_deg: 42.8}
    - {name: ds3, x: 0.0656, y: 0.0155, z: 0.027, heading_deg: 13.3}
    - {name: ds4, x: 0.0656, y: -0.0155, z: 0.027, heading_deg: -13.4}
    - {name: ds5, x: 0.0488, y: -0.0454, z: 0.027, heading_deg: -42.9}
    - {name: ds6, x: 0.0148, y: -0.0630, z: 0.027, heading_deg: -76.8}
    - {name: ds7, x: -0.0404, y: -0.0496, z: 0.027, heading_deg: -140.8}
    - {name: ds8, x: -0.0550, y: 0.0, z: 0.027, heading_deg: 180.0}
  # distance (m), raw value, relative noise: white obstacle, black floor, calibrated on
  # a real Khepera III (khepera3.md). Read as Webots does: linear in distance, end rows held.
  lookup:
    - [0.0, 3983, 0.0015]
    - [0.0045, 3967, 0.0010]
    - [0.0090, 3947, 0.0024]
    - [0.0135, 3561, 0.0955]
    - [0.0180, 2645, 0.1913]
    - [0.0225, 1945, 0.2228]
    - [0.0270, 1426, 0.2336]
    - [0.0315, 1093, 0.2315]
    - [0.0360, 841, 0.2403]
    - [0.0405, 653, 0.2669]
    - [0.0495, 420, 0.2315]
    - [0.0585, 284, 0.2059]
    - [0.0675, 193, 0.1462]
    - [0.0765, 138, 0.1477]
    - [0.0855, 101, 0.1195]
    - [0.0945, 78, 0.1478]
    - [0.1035, 60, 0.2162]
    - [0.1530, 23, 0.5235]
    - [0.2520, 11, 0.8371]
    - [0.3510, 10, 0.9243]
    - [0.4455, 7, 1.0]
  max_range: 0.30         # the paper, section III-B: "a maximum range of 30 cm"
# How the simulator's wandering controller reads the sensors (sim_pybullet/controller.py)
wanderer:
  side_weights: [0.0, 0.5, 1.0, 1.6, -1.6, -1.0, -0.5, 0.0, 0.0]   # left positive: ds1..ds6
  front: [2, 3, 4, 5]
  left: [1, 2, 3]          # near, diagonal, ahead on the left
  right: [6, 5, 4]         # the same on the right
  far_m: 0.12              # proximity 0 at and beyond this distance
  near_m: 0.02             # proximity 1 at this distance
  max_wheel_accel: 60.0    # rad/s^2: keeps a reversal from tipping the robot over its caster
