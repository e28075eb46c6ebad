# A second robot, described by one more file and no code: an e-puck (eight IR
# sensors, 7 cm of range; deploy/robots/epuck.yaml, from Webots' model) wanders
# the demo arena for 60 simulated seconds and maps it with the classic inverse
# sensor model, which reads the robot's sensor poses and lookup table from the
# description the simulator serves on the bus. The shipped learned models were
# trained for the Khepera III: a learner given this robot's scans refuses them
# (docs/robots.md).
#
#   irmap launch epuck --out out/epuck
# Paths below are relative to this file's folder (deploy/), wherever irmap runs.
session: epuck
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}
    ends_session: true
    config:
      world: worlds/demo.yaml
      description: robots/epuck.yaml
      robot: epuck
      duration_s: 60
      seed: 1
      consumers: [classic, grid]
      wait_for: [rerun]
  classic:
    kind: classic
    restart: {policy: on-failure}
    config:
      robot: epuck                  # no range_model: the one shipped was calibrated on the Khepera III
  grid:
    kind: grid
    restart: {policy: on-failure}
    config:
      robot: epuck
      learners: [classic]
      world: worlds/demo.yaml
  rerun:
    kind: rerun
    restart: {policy: on-failure}
    config:
      robot: epuck
      learners: [classic]
      world: worlds/demo.yaml
