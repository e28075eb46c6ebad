# The session as a ROS 2 node: the demo arena, driven at the wall clock's pace, its maps on
# ROS 2 topics (refined_plus as /map, like map_server's), the odometry on /odom and /tf, on a
# ROS 2 system that runs rmw_zenoh (docs/interop.md). Start the ROS side's router first:
#
#   export RMW_IMPLEMENTATION=rmw_zenoh_cpp
#   ros2 run rmw_zenoh_cpp rmw_zenohd        # tcp/[::]:7447
#   irmap launch deploy/ros2.yaml --out out/ros2
#   ros2 topic echo /map --qos-durability transient_local    # or RViz: Map display on /map
#
# Paths below are relative to this file's folder (deploy/), wherever irmap runs.
session: ros2
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}
    ends_session: true
    config:
      world: worlds/demo.yaml
      duration_s: 120
      seed: 1
      realtime: true            # at the wall clock's pace, as a robot drives
      consumers: [classic, nn_plus, grid]
  classic:
    kind: classic
    restart: {policy: on-failure}
    config:
      range_model: range_model.json
  nn_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config:
      model: ../learners_onnx/models/nn_plus.onnx
  grid:
    kind: grid
    restart: {policy: on-failure}
    config:
      learners: [classic, nn_plus]
      world: worlds/demo.yaml
      stages:
        - model: ../learners_onnx/stages/refined_plus.onnx
  ros:                          # after the grid: it stops first, and asks the grid for the final maps
    kind: ros2_bridge
    restart: {policy: on-failure}
    config:
      ros: {connect: ["tcp/127.0.0.1:7447"], domain_id: 0}   # rmw_zenohd's default; ros.config_file for TLS
      maps: {refined_plus: /map, classic: /irmap/classic/map, nn_plus: /irmap/nn_plus/map}
      odom_topic: /odom
      tf: true
