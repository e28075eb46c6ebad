# The e-puck (GCtronic / EPFL), version 1: an irmap robot description (format
# irmap.robot/1, docs/robots.md), a second robot beside the Khepera III.
#
# Source: Webots' projects/robots/gctronic/e-puck/protos/E-puck.proto and
# E-puckDistanceSensor.proto (R2019a, Y-up), turned into irmap's frame: x forward
# (Webots -z), y left (Webots -x), z up; a sensor's heading is its Webots rotation
# about y less 90 deg. Lengths in metres, angles in degrees.
#
# Two simplifications, both for PyBullet: the e-puck rests on its wheels and on the
# bottom of its battery box (a 4 x 5 cm box, 0.1 mm above the floor); here two small
# skid balls at the box's front and back edges, their bottoms 0.1 mm above the floor
# as its is, catch it when it pitches. The motors' torque is Webots' RotationalMotor
# default (the proto sets none).
format: irmap.robot/1
name: epuck
description: GCtronic e-puck (version 1), eight infra-red proximity sensors (Webots model)
body:
  radius: 0.037
  height: 0.045
  center: [0.0, 0.0, 0.025]
  mass: 0.16              # the robot's 0.15 kg and its two 5 g wheels
  center_of_mass: [0.0, 0.0, 0.015]
  friction: 0.1
casters:
  - radius: 0.002
    center: [0.022, 0.0, 0.0021]
  - radius: 0.002
    center: [-0.022, 0.0, 0.0021]
wheels:
  radius: 0.02
  width: 0.005
  mass: 0.005
  y: 0.026
  z: 0.02
  max_speed: 6.28         # rad/s (1000 steps/s), 0.126 m/s at the rim
  max_torque: 10.0        # N m, Webots' default
  friction: 0.45
encoders:
  ticks_per_revolution: 1000   # resolution 0.00628 rad
ir:
  sensors:
    - {name: ps0, x: 0.030, y: -0.010, z: 0.033, heading_deg: -17.23}
    - {name: ps1, x: 0.022, y: -0.025, z: 0.033, heading_deg: -45.88}
    - {name: ps2, x: 0.000, y: -0.031, z: 0.033, heading_deg: -90.0}
    - {name: ps3, x: -0.030, y: -0.015, z: 0.033, heading_deg: -151.49}
    - {name: ps4, x: -0.030, y: 0.015, z: 0.033, heading_deg: 151.21}
    - {name: ps5, x: 0.000, y: 0.031, z: 0.033, heading_deg: 90.0}
    - {name: ps6, x: 0.022, y: 0.025, z: 0.033, heading_deg: 45.79}
    - {name: ps7, x: 0.030, y: 0.010, z: 0.033, heading_deg: 17.14}
  # E-puckDistanceSensor.proto's lookupTable: distance (m), raw value, relative noise
  lookup:
    - [0.0, 4095, 0.002]
    - [0.005, 2133.33, 0.003]
    - [0.01, 1465.73, 0.007]
    - [0.015, 601.46, 0.0406]
    - [0.02, 383.84, 0.01472]
    - [0.03, 234.93, 0.0241]
    - [0.04, 158.03, 0.0287]
    - [0.05, 120, 0.04225]
    - [0.06, 104.09, 0.03065]
    - [0.07, 67.19, 0.04897]
  max_range: 0.07         # the table's end
wanderer:
  side_weights: [-1.6, -1.0, -0.5, 0.0, 0.0, 0.5, 1.0, 1.6]   # left positive: ps5..ps7, ps0..ps2
  front: [0, 1, 6, 7]
  left: [5, 6, 7]
  right: [2, 1, 0]
  far_m: 0.06
  near_m: 0.005
  max_wheel_accel: 60.0
