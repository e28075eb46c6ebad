# The paper's Figure 9, live: one simulated drive through the test arena (a world
# no model was trained in), every learner and the classic inverse sensor model
# fed the same scans, each into its own map (out/compare/maps/<node>.npz), the
# recording a side-by-side view of all of them with the ground truth.
#
#   irmap launch deploy/compare.yaml --out out/compare
#   irmap launch deploy/compare.yaml --out out/compare --set rerun.serve=true --set sim.realtime=true  # watch live
#   irmap evaluate                      # the same comparison, scored: table2.md and figure9.png
#
# nb, dt, ada, nn: the paper's protocol (its features, its one training square);
# *_plus: ours (sensor-relative "beams" features, the square and six generated
# arenas). Each model is served with the inverse-sensor-model parameters
# `irmap tune` fitted for it on its training arenas (learners_onnx/models/README.md).
# Paths below are relative to this file's folder (deploy/), wherever irmap runs.
session: compare
nodes:
  sim:
    kind: sim
    restart: {policy: on-failure}   # a restarted sim continues the same drive
    ends_session: true
    config:
      world: worlds/test_unstructured.yaml
      duration_s: 120
      seed: 1
      realtime: false
      consumers: [classic, classic_hits, classic_free, nb, dt, ada, nn, nb_plus, dt_plus, ada_plus, nn_plus, grid]
      wait_for: [rerun]
  classic:
    kind: classic
    restart: {policy: on-failure}
    config:
      range_model: range_model.json
  classic_hits:                 # the classic model's evidence in two halves, kept apart for refined_halves
    kind: classic
    restart: {policy: on-failure}
    config: {range_model: range_model.json, evidence: hits}   # the cells where a beam ended
  classic_free:
    kind: classic
    restart: {policy: on-failure}
    config: {range_model: range_model.json, evidence: free}   # the cells a beam crossed
  nb:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/nb.onnx}
  dt:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/dt.onnx}
  ada:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/ada.onnx}
  nn:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/nn.onnx}
  nb_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/nb_plus.onnx}
  dt_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/dt_plus.onnx}
  ada_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/ada_plus.onnx}
  nn_plus:
    kind: onnx_learner
    restart: {policy: on-failure}
    config: {model: ../learners_onnx/models/nn_plus.onnx}
  grid:
    kind: grid
    restart: {policy: on-failure}   # checkpointed: a restarted grid resumes, nothing lost
    config:
      learners: [classic, classic_hits, classic_free, nb, dt, ada, nn, nb_plus, dt_plus, ada_plus, nn_plus]
      world: worlds/test_unstructured.yaml
      stages:                   # learned models over the maps, each a map of its own (learners_onnx/stages/README.md)
        - model: ../learners_onnx/stages/refined_plus.onnx     # over nn_plus's and classic's
        - model: ../learners_onnx/stages/refined_halves.onnx   # and the classic model's two halves
  rerun:
    kind: rerun
    restart: {policy: on-failure}
    config:
      learners: [classic, nb, dt, ada, nn, nb_plus, dt_plus, ada_plus, nn_plus, refined_plus, refined_halves]
      world: worlds/test_unstructured.yaml
