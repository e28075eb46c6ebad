# A reproducible hot swap: the demo arena mapped by one learner node, `nn`,
# that serves the paper-protocol network for the first 30 simulated seconds
# and our nn_plus from then on; `classic` maps beside it. The swap happens at
# the first scan with t >= 30 s (simulated time), so it lands on the same scan
# on any machine: metrics.json lists it (learners.nn.swaps, and the grid's
# streams.nn.models: one hash up to that scan, the other after), and the
# recording shows it in its events.
#
#   irmap launch deploy/swap.yaml --out out/swap
#   irmap swap nn learners_onnx/models/dt.onnx      # or by hand, while a session runs
# Paths below are relative to this file's folder (deploy/), wherever irmap runs.
session: swap
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}   # a restarted sim continues the same drive
    ends_session: true
    config:
      world: worlds/demo.yaml
      duration_s: 60
      seed: 1
      realtime: false
      consumers: [classic, nn, grid]
      wait_for: [rerun]
  classic:
    kind: classic
    restart: {policy: on-failure}
    config:
      range_model: range_model.json
  nn:
    kind: onnx_learner
    restart: {policy: on-failure}
    config:
      model: ../learners_onnx/models/nn.onnx
      swap:
        - {at_s: 30, model: ../learners_onnx/models/nn_plus.onnx}
  grid:
    kind: grid
    restart: {policy: on-failure}   # checkpointed: a restarted grid resumes, nothing lost
    config:
      learners: [classic, nn]
      world: worlds/demo.yaml
  rerun:
    kind: rerun
    restart: {policy: on-failure}
    config:
      learners: [classic, nn]
      world: worlds/demo.yaml
