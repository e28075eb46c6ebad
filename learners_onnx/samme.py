"""AdaBoost's ONNX graph fused into one tree ensemble: the same probabilities, six times faster to serve.

skl2onnx exports a binary SAMME AdaBoost of T trees as T ``TreeEnsembleClassifier``
nodes, each followed by ArgMax, Equal, Where and Mul, then a Sum, a softmax and
(``learners_onnx.train``) a Platt stage: about 180 nodes, ONNX Runtime runs each
of them over every row, and the model took 0.94 ms for the ~640 cells of one scan
(``irmap bench learners``; 30 trees of depth 3). What it computes is simpler:

* tree t votes for the class of the leaf a row reaches (ArgMax of the leaf's
  class scores, the first on ties), ``+w_t`` for that class and ``-w_t`` for
  the other (Where(equal, 1, -1) times the tree's weight);
* the sum over the trees is divided by ``W = sum w_t``, so the two class
  columns are ``d`` and ``-d`` with ``d = sum_t s_t w_t / W``, ``s_t = +1``
  when tree t votes occupied, -1 otherwise;
* the softmax of ``(-d, d)`` gives ``p = sigmoid(2 d)``, and Platt's stage
  ``sigmoid(a logit(clip(p)) + b) = sigmoid(2 a d + b)`` (``|d| <= 1``, so the
  clip at 1e-6 never binds).

So P(occupied) is ``sigmoid(b + sum_t v_t(leaf))`` with leaf values
``v = s_t * 2 a w_t / W``: one ``TreeEnsembleRegressor`` (aggregate SUM, base
value b), a Sigmoid, and ``probabilities = [1 - p, p]``. The result is the same
function in float32 arithmetic of another order: probabilities agree to a few
1e-7 (docs/results.md has the maps re-measured). The model's input,
``probabilities`` output, metadata and contract are unchanged; skl2onnx's
``label`` output, which nothing reads, is not kept.

Pure ``onnx`` (no ONNX Runtime, no scikit-learn): :func:`fuse_samme` is a graph
to graph rewrite, applied by ``irmap train`` to the graph skl2onnx and the Platt
stage wrote, and by ``python -m irmap.learners_onnx.samme FILE...`` to a model
file written before it (its metadata kept).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


class SammeError(ValueError):
    """The graph is not the SAMME + Platt graph this rewrite knows (skl2onnx's, with train.py's Platt stage)."""


def _attrs(node) -> dict:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _scalar(name: str, init: dict, by_out: dict) -> float | None:
    """The one value of an initializer, or of a Constant / ConstantOfShape node's ``value``; None otherwise."""
    from onnx import numpy_helper

    if name in init:
        value = init[name]
    elif name in by_out and by_out[name].op_type in ("Constant", "ConstantOfShape"):
        value = numpy_helper.to_array(_attrs(by_out[name])["value"])
    else:
        return None
    return float(value.reshape(-1)[0]) if value.size == 1 else None


def _tree_weights(graph, init: dict) -> dict[str, float]:
    """Each TreeEnsembleClassifier's weight, by the name of its probabilities output."""
    by_out = {o: n for n in graph.node for o in n.output}
    weights = {}
    for node in graph.node:  # Mul(Where(Equal(ArgMax(tree probabilities), class), 1, -1), weight)
        if node.op_type != "Mul" or node.input[1] not in init or node.input[0] not in by_out:
            continue
        where = by_out[node.input[0]]
        if where.op_type != "Where":
            continue
        # the vote: +1 for the class the tree picks, -1 for the other (skl2onnx for scikit-learn >= 1.3;
        # an older export votes 0, which this rewrite does not model)
        votes = [_scalar(i, init, by_out) for i in where.input[1:]]
        if votes != [1.0, -1.0]:
            raise SammeError(f"a tree's vote is Where(.., {votes[0]}, {votes[1]}), not Where(.., 1, -1)")
        equal = by_out.get(where.input[0])
        argmax = next((by_out[i] for i in (equal.input if equal is not None else ()) if i in by_out), None)
        while argmax is not None and argmax.op_type in ("Reshape", "Cast"):
            argmax = by_out.get(argmax.input[0])
        if argmax is None or argmax.op_type != "ArgMax":
            continue
        weights[argmax.input[0]] = float(init[node.input[1]])
    return weights


def fuse_samme(data: bytes) -> bytes:
    """The one-ensemble graph of a SAMME + Platt model's bytes (:class:`SammeError` if it is not one)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.load_from_string(data)
    g = model.graph
    init = {i.name: numpy_helper.to_array(i) for i in g.initializer}
    trees = [n for n in g.node if n.op_type == "TreeEnsembleClassifier"]
    weights = _tree_weights(g, init)
    needed = ("est_weights_sum", "platt_a", "platt_b")
    if not trees or len(weights) != len(trees) or any(k not in init for k in needed):
        raise SammeError(f"not a SAMME AdaBoost graph with a Platt stage ({len(trees)} tree ensembles, "
                         f"{len(weights)} tree weights found; needs {', '.join(needed)})")
    total, a, b = (float(init[k]) for k in needed)
    fields = ("nodes_nodeids", "nodes_featureids", "nodes_values", "nodes_modes", "nodes_truenodeids",
              "nodes_falsenodeids", "nodes_missing_value_tracks_true")
    nodes: dict[str, list] = {"nodes_treeids": [], **{f: [] for f in fields}}
    target: dict[str, list] = {"target_treeids": [], "target_nodeids": [], "target_ids": [], "target_weights": []}
    for t, tree in enumerate(trees):
        at = _attrs(tree)
        if list(at.get("classlabels_int64s", [])) != [0, 1]:
            raise SammeError(f"tree {t}: classes {at.get('classlabels_int64s')}, not the binary [0, 1]")
        post = at.get("post_transform", b"NONE")
        if (post.decode() if isinstance(post, bytes) else post) != "NONE" or at.get("base_values"):
            raise SammeError(f"tree {t}: a post_transform or base_values this rewrite does not model")
        missing = [f for f in ("nodes_nodeids", "nodes_featureids", "nodes_values", "nodes_modes",
                               "nodes_truenodeids", "nodes_falsenodeids") if f not in at]
        if missing:
            raise SammeError(f"tree {t}: no {', '.join(missing)} (tensor-valued attributes are not read)")
        n = len(at["nodes_nodeids"])
        nodes["nodes_treeids"] += [t] * n
        for f in fields:
            nodes[f] += list(at.get(f, [0] * n))
        # the leaf's class scores; with one class id listed, ONNX Runtime's binary case: [1 - w, w]
        scores: dict[int, list[np.float32]] = {}
        binary = set(at["class_ids"]) == {0}
        for nid, cid, cw in zip(at["class_nodeids"], at["class_ids"], at["class_weights"]):
            scores.setdefault(nid, [np.float32(0), np.float32(0)])[cid] = np.float32(cw)
        vote = 2.0 * a * weights[tree.output[1]] / total
        for nid, (w0, w1) in sorted(scores.items()):
            if binary:
                w0, w1 = np.float32(1) - w0, w0
            target["target_treeids"].append(t)
            target["target_nodeids"].append(nid)
            target["target_ids"].append(0)
            target["target_weights"].append(vote if w1 > w0 else -vote)  # ArgMax: the first on ties
    nodes["nodes_modes"] = [m.decode() if isinstance(m, bytes) else m for m in nodes["nodes_modes"]]
    graph = helper.make_graph(
        [helper.make_node("TreeEnsembleRegressor", ["features"], ["score"], domain="ai.onnx.ml", n_targets=1,
                          aggregate_function="SUM", post_transform="NONE", base_values=[b], **nodes, **target),
         helper.make_node("Sigmoid", ["score"], ["occ"]),
         helper.make_node("Sub", ["one", "occ"], ["free"]),
         helper.make_node("Concat", ["free", "occ"], ["probabilities"], axis=1)],
        g.name, [i for i in g.input if i.name == "features"],
        [helper.make_tensor_value_info("probabilities", TensorProto.FLOAT, ["N", 2])],
        [numpy_helper.from_array(np.array(1.0, np.float32), "one")])
    fused = helper.make_model(graph, opset_imports=list(model.opset_import), producer_name="irmap")
    fused.ir_version = model.ir_version
    fused.doc_string = model.doc_string
    fused.metadata_props.extend(model.metadata_props)
    onnx.checker.check_model(fused)
    return fused.SerializeToString()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m irmap.learners_onnx.samme",
                                     description="Rewrite AdaBoost model files (irmap train's, from before the "
                                                 "fusion) as one tree ensemble, in place; metadata kept.")
    parser.add_argument("files", nargs="+", type=Path, help=".onnx files of learner ada")
    args = parser.parse_args(argv)
    for path in args.files:
        path.write_bytes(fuse_samme(path.read_bytes()))
        print(f"{path}: fused")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
