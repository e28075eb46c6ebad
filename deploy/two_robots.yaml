# Two robots, one map: two Khepera IIIs wander the demo arena for 60
# simulated seconds (deploy/worlds/two_robots.yaml: robots k3a and k3b). One
# `sim` node drives both. Each robot has its own learner nodes, which name
# their stream alike (config `learner:`), and one grid fuses both robots'
# patches into one map per learner (occupancy.fuse: log-odds add), published
# as robot "fleet"; it also writes each robot's own map
# (out/two_robots/maps/<learner>.<robot>.npz). docs/worlds.md, "Several robots".
#
#   irmap launch deploy/two_robots.yaml --out out/two_robots
session: two_robots
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}
    ends_session: true
    config:
      world: worlds/two_robots.yaml   # names the robots: no `robot:` here
      duration_s: 60
      seed: 1
      consumers: [classic_a, classic_b, nn_plus_a, nn_plus_b, grid]
      wait_for: [rerun]
  classic_a:
    kind: classic
    restart: {policy: on-failure}
    config: {robot: k3a, learner: classic, range_model: range_model.json}
  classic_b:
    kind: classic
    restart: {policy: on-failure}
    config: {robot: k3b, learner: classic, range_model: range_model.json}
  nn_plus_a:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {robot: k3a, learner: nn_plus, model: ../learners_onnx/models/nn_plus.onnx}
  nn_plus_b:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {robot: k3b, learner: nn_plus, model: ../learners_onnx/models/nn_plus.onnx}
  grid:
    kind: grid
    restart: {policy: on-failure}
    config:
      robot: fleet            # the fused maps: irmap/two_robots/fleet/map/<learner>
      robots: [k3a, k3b]
      learners: [classic, nn_plus]
      world: worlds/two_robots.yaml
  rerun:
    kind: rerun
    restart: {policy: on-failure}
    config:
      robot: fleet            # shows the fused maps
      robots: [k3a, k3b]      # k3a as world/robot, k3b as world/robots/k3b
      learners: [classic, nn_plus]
      world: worlds/two_robots.yaml
