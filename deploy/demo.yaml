# The default session: a Khepera III wanders the demo arena for 60 simulated
# seconds; the shipped neural network of the paper's protocol (nn,
# learners_onnx/models/nn.onnx), ours (nn_plus) and the classic inverse sensor
# model each feed their own log-odds grid; all of it is recorded to
# out/demo/session.rrd.
#
#   irmap check deploy/demo.yaml
#   irmap launch deploy/demo.yaml --out out/demo [--set sim.duration_s=30]
# Paths below are relative to this file's folder (deploy/), wherever irmap runs.
session: demo
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}   # a restarted sim continues the same drive
    ends_session: true          # the session ends when the run is over
    config:
      world: worlds/demo.yaml
      duration_s: 60
      seed: 1
      # controller: explore       # turns towards where it has not been (default wander, a random walk)
      realtime: false           # as fast as the consumers allow (flow control)
      consumers: [classic, nn, nn_plus, grid]  # paced by these: no scan is lost
      wait_for: [rerun]           # alive before the first scan, but never slows the run
  classic:
    kind: classic
    restart: {policy: on-failure}
    config:
      range_model: range_model.json   # made by `irmap calibrate` (docs/calibration.md)
  nn:
    kind: onnx_learner
    restart: {policy: on-failure}
    config:
      model: ../learners_onnx/models/nn.onnx   # the paper's protocol: `make models`, learners_onnx/models/README.md
  nn_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config:
      model: ../learners_onnx/models/nn_plus.onnx   # ours: beams features, generated arenas
  grid:
    kind: grid
    restart: {policy: on-failure}   # checkpointed: a restarted grid resumes, nothing lost
    config:
      learners: [classic, nn, nn_plus]
      world: worlds/demo.yaml
      stages:                   # a learned model over nn_plus's and classic's maps: its own map, refined_plus
        - model: ../learners_onnx/stages/refined_plus.onnx   # learners_onnx/stages/README.md
  rerun:
    kind: rerun
    restart: {policy: on-failure}
    config:
      learners: [classic, nn, nn_plus, refined_plus]
      world: worlds/demo.yaml
