# A recorded drive mapped again: the scan log of 20 s of the demo (logs/demo_20s.irlog, the
# scans.irlog the demo session writes, docs/protocol.md section 11) published in place of the
# simulation, to other learners beside the demo's. The same learners make the same maps as the
# session that recorded it, bit for bit. Any session's log replays the same way:
#
#   irmap launch deploy/replay.yaml --out out/replay
#   irmap launch deploy/replay.yaml --set sim.replay=$PWD/out/demo/scans.irlog --out out/remap
#
# Paths below are relative to this file's folder (deploy/), wherever irmap runs.
session: replay
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}
    ends_session: true
    config:
      world: worlds/demo.yaml     # the world the log was driven in: the grid scores against it
      replay: logs/demo_20s.irlog
      consumers: [classic, nn, nn_plus, dt_plus, grid]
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
  nn_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config:
      model: ../learners_onnx/models/nn_plus.onnx
  dt_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config:
      model: ../learners_onnx/models/dt_plus.onnx   # not in the demo: the same drive, another learner
  grid:
    kind: grid
    restart: {policy: on-failure}
    config:
      learners: [classic, nn, nn_plus, dt_plus]
      world: worlds/demo.yaml
