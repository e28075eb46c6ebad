"""Map stages (learners_onnx/stage.py, train_stage.py): the contract's features, training, serving by the grid."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from irmap.framework.cli import main
from irmap.framework.errors import ModelError
from irmap.framework.launcher import launch
from irmap.framework.manifest import load_manifest
from irmap.framework.mapping.occupancy import DenseMap, load_npz
from irmap.learners_onnx.contract import file_hash
from irmap.learners_onnx.evaluate import MODELS_DIR, build_manifest
from irmap.learners_onnx.protocol import EVAL_SIM_SEED, MAX_ARENAS, MAX_SEEDS, Arena, run_manifest, scans_of
from irmap.learners_onnx.stage import StageParams, common_lattice, load_stage, window_features
from irmap.learners_onnx.train_stage import STAGE_SIM_SEED

REPO = Path(__file__).resolve().parents[2]


def test_the_features_are_the_documented_layout():
    """Two maps of different extents on one lattice; a row's column is plane * W * W + (di + R) * W + (dj + R),
    the log-odds plane clipped and scaled, the observed plane 0/1, unobserved and off-map cells 0."""
    a = DenseMap(np.array([[1.0, -20.0], [3.0, 4.0]], np.float32), np.array([[True, True], [False, True]]), 0.5,
                 np.array([0.0, 0.0]))
    b = DenseMap(np.array([[5.0]], np.float32), np.array([[True]]), 0.5, np.array([1.0, 0.5]))  # cell (1, 2)
    params = StageParams(inputs=["a", "b"], radius=1, scale=10.0, threshold=0.5, gain=1.0, resolution=0.5)
    L, O, origin = common_lattice([a, b], 0.5)
    assert L.shape == (2, 2, 3) and origin == (0.0, 0.0)
    X, rc = window_features(L, O, params)
    assert rc.tolist() == [[0, 0], [0, 1], [1, 1], [1, 2]]  # observed by any input, row-major
    W = 3
    row = X[rc.tolist().index([1, 1])]

    def f(plane, di, dj):
        return row[plane * W * W + (di + 1) * W + (dj + 1)]

    assert f(0, 0, 0) == pytest.approx(0.4)  # a's log-odds 4 at (1, 1), / 10
    assert f(0, -1, 0) == pytest.approx(-1.0)  # -20 clipped to -10
    assert f(0, 0, -1) == 0.0 and f(1, 0, -1) == 0.0  # (1, 0) unobserved in a
    assert f(1, -1, -1) == 1.0 and f(0, -1, -1) == pytest.approx(0.1)
    assert f(2, 0, 1) == pytest.approx(0.5) and f(3, 0, 1) == 1.0  # b's cell (1, 2)
    assert f(1, 1, 0) == 0.0  # beyond the maps
    assert X.shape == (4, params.n_features) == (4, 36)
    # the column of an input's observed flag at the row's own cell (train-stage finds the anchors' cells by it)
    for k in range(2):
        assert np.array_equal(X[:, params.observed_column(k)], O[k][rc[:, 0], rc[:, 1]])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A small stage, trained end to end by the command: 3 arenas (2 held out), drives of 3 and 6 s."""
    d = tmp_path_factory.mktemp("stage")
    rc = main(["train-stage", "--random-worlds", "2", "--lengths", "3", "6", "--runs", str(d / "runs"),
               "--name", "tiny", "--out", str(d / "tiny.onnx"), "--quiet"])
    assert rc == 0
    return d


def test_training_is_deterministic_and_the_file_fits_the_contract(trained, tmp_path):
    stage = load_stage(trained / "tiny.onnx")
    assert stage.name == "tiny" and stage.inputs == ["nn_plus", "classic"]
    assert stage.meta["irmap.trained_on"] == "train_square,random_1,random_2"
    fit = json.loads(stage.meta["irmap.stage_fit"])
    assert fit["sim_seeds"] == [STAGE_SIM_SEED, STAGE_SIM_SEED + 1, STAGE_SIM_SEED + 2]
    assert fit["input_models"]["nn_plus"] == file_hash((MODELS_DIR / "nn_plus.onnx").read_bytes())
    # the drives are reused, and the same command writes the same bytes
    rc = main(["train-stage", "--random-worlds", "2", "--lengths", "3", "6", "--runs", str(trained / "runs"),
               "--name", "tiny", "--out", str(tmp_path / "again.onnx"), "--quiet"])
    assert rc == 0 and (tmp_path / "again.onnx").read_bytes() == (trained / "tiny.onnx").read_bytes()


def test_the_lead_objective_chooses_the_threshold_ahead_of_the_reference_in_both_columns():
    """Held-out maps where a low threshold buys "occupied" with "all": the sum objective takes it, the lead one
    the threshold whose worse column is furthest ahead of the reference, and the choice is the grid's best."""
    from irmap.learners_onnx.train_stage import GAINS, THRESHOLDS, choose, held_scores, objective_score

    rng = np.random.default_rng(0)
    maps = []
    for t in (60.0, 300.0):
        y = rng.random(4000) < 0.15
        p = np.where(y, rng.beta(3, 2, y.size), rng.beta(1, 6, y.size))  # occupied cells sure, free ones less so
        maps.append((t, p, y))
    reference = {60.0: (0.95, 0.80), 300.0: (0.96, 0.82)}
    t_sum, g_sum, _, _ = choose(maps, "sum")
    t_lead, g_lead, lead, _ = choose(maps, "lead", reference)
    at = {(t, g): objective_score(held_scores(maps, t, g), "lead", reference) for t in THRESHOLDS for g in GAINS}
    assert lead == pytest.approx(max(at.values())) and at[(t_lead, g_lead)] == pytest.approx(lead)
    assert t_lead > t_sum and lead > at[(t_sum, g_sum)]
    scores = held_scores(maps, t_lead, g_lead)
    assert all(scores[t][0] - reference[t][0] >= lead - 1e-12 and scores[t][1] - reference[t][1] >= lead - 1e-12
               for t in scores)


def test_the_goal_objective_gives_some_of_the_lead_for_the_goals_occupied_at_300_s():
    """Held-out maps where the lead's threshold misses "occupied" >= 0.97 at 300 s and a lower one meets both of
    issue #13's in-world goals while still ahead of the reference: the goal objective takes the lower one."""
    from irmap.learners_onnx.protocol import GOALS
    from irmap.learners_onnx.train_stage import GAINS, THRESHOLDS, choose, held_scores, objective_score

    rng = np.random.default_rng(0)
    maps = []
    for t in (60.0, 300.0):
        y = rng.random(20000) < 0.12
        maps.append((t, np.where(y, rng.beta(3, 1.2, y.size), rng.beta(1, 15, y.size)), y))
    reference = {60.0: (0.97, 0.80), 300.0: (0.975, 0.82)}
    t_lead, g_lead, _, _ = choose(maps, "lead", reference)
    t_goal, g_goal, score, _ = choose(maps, "goal", reference)
    lead_300, goal_300 = held_scores(maps, t_lead, g_lead)[300.0], held_scores(maps, t_goal, g_goal)[300.0]
    assert lead_300[1] < GOALS["fitness_occupied"] and t_goal < t_lead
    assert goal_300[0] >= GOALS["fitness_all"] and goal_300[1] >= GOALS["fitness_occupied"] and score > 0
    at = {}
    for t in THRESHOLDS:
        for g in GAINS:
            s = held_scores(maps, t, g)
            at[(t, g)] = objective_score(s, "goal", reference)
            # the smallest of the leads and of the two margins above the goals at 300 s
            assert at[(t, g)] == pytest.approx(min(objective_score(s, "lead", reference),
                                                   s[300.0][0] - GOALS["fitness_all"],
                                                   s[300.0][1] - GOALS["fitness_occupied"]))
    assert score == pytest.approx(max(at.values())) and at[(t_goal, g_goal)] == pytest.approx(score)


def test_the_goal_objective_needs_a_map_at_300_s_and_says_so_before_any_drive(tmp_path, capsys):
    rc = main(["train-stage", "--inputs", "nn_plus", "classic", "--objective", "goal", "--lengths", "60", "120",
               "--random-worlds", "2", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "x.onnx"), "--quiet"])
    assert rc == 2 and not (tmp_path / "runs").exists()  # refused before any arena is written
    assert "add 300 to --lengths" in capsys.readouterr().err


def test_the_lead_objective_without_classic_is_refused_before_any_drive(tmp_path, capsys):
    rc = main(["train-stage", "--inputs", "nn_plus", "--objective", "lead", "--random-worlds", "2",
               "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "x.onnx"), "--quiet"])
    assert rc == 2 and not (tmp_path / "runs").exists()  # refused before any arena is written
    assert "classic is not among --inputs" in capsys.readouterr().err


def test_the_explorer_drives_the_training_arenas_in_runs_of_their_own(tmp_path, monkeypatch, capsys):
    """--controller explore: each drive's manifest (checked as a session's would be) names the controller, and its
    run folder is not the wanderer's, so neither replaces the other's drives. The launch itself is stood in for
    (it is a real session in the tests above): the first drive fails, and the command says so and stops."""
    import irmap.framework.launcher as launcher

    launched = []

    def launch(manifest, run_dir):
        launched.append((manifest, Path(run_dir)))
        return 1

    monkeypatch.setattr(launcher, "launch", launch)
    rc = main(["train-stage", "--random-worlds", "2", "--lengths", "3", "6", "--runs", str(tmp_path / "runs"),
               "--controller", "explore", "--out", str(tmp_path / "x.onnx"), "--quiet"])
    assert rc == 1 and not (tmp_path / "x.onnx").exists()
    [(manifest, run_dir)] = launched
    assert run_dir == tmp_path / "runs" / "runs" / f"train_square_s{STAGE_SIM_SEED}_explore"
    assert manifest.nodes["sim"].config["controller"] == "explore"
    assert "the run of train_square" in capsys.readouterr().err


def test_the_drives_seeds_are_disjoint_from_the_protocols():
    assert STAGE_SIM_SEED >= EVAL_SIM_SEED + MAX_SEEDS * MAX_ARENAS


def test_a_file_that_is_not_a_stage_is_refused_with_what_to_do(tmp_path):
    with pytest.raises(ModelError, match="irmap.stage missing: a learner's model is not a map stage"):
        load_stage(MODELS_DIR / "nn_plus.onnx")
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(b"\x08\x07garbage")
    with pytest.raises(ModelError, match="not a valid ONNX model"):
        load_stage(cut)
    with pytest.raises(ModelError, match="cannot read it"):
        load_stage(tmp_path / "missing.onnx")


def test_a_stage_of_the_wrong_width_is_refused(trained, tmp_path):
    import onnx

    m = onnx.load(trained / "tiny.onnx")
    for p in m.metadata_props:
        if p.key == "irmap.stage":
            p.value = json.dumps({**json.loads(p.value), "radius": 1})
    bad = tmp_path / "narrow.onnx"
    onnx.save(m, bad)
    with pytest.raises(ModelError, match="test inference of 36 features failed"):
        load_stage(bad)
    m = onnx.load(trained / "tiny.onnx")
    for p in m.metadata_props:
        if p.key == "irmap.learner":
            p.value = "Bad/Name"  # it names the stage's map files and key
    onnx.save(m, bad)
    with pytest.raises(ModelError, match="'Bad/Name' is not a stream name"):
        load_stage(bad)


def test_a_large_map_is_decided_in_chunks_with_the_same_result(trained, monkeypatch):
    import irmap.learners_onnx.stage as stage_module

    stage = load_stage(trained / "tiny.onnx")
    run = next((trained / "runs" / "runs").glob("random_2_*"))
    maps = [load_npz(run / "maps" / f"after_{scans_of(6.0)}" / f"{i}.npz") for i in stage.inputs]
    whole = stage.apply(maps)
    monkeypatch.setattr(stage_module, "CHUNK_ROWS", 7)
    chunked = stage.apply(maps)
    assert whole.observed.sum() > 7 and np.array_equal(whole.logodds, chunked.logodds)


def test_the_grid_serves_a_stage_as_a_stream_of_its_own(trained, tmp_path):
    """A session whose grid has the stage: its map after each length is the stage applied to its inputs' maps
    of that length (files the grid wrote), its final map and metrics are written, its inputs are checked."""
    stage = load_stage(trained / "tiny.onnx")
    world = trained / "runs" / "worlds" / "random_2.yaml"
    manifest = run_manifest(Arena("random_2", world), 4.0, 7, ["nn_plus"], [2.0, 4.0])
    manifest["nodes"]["grid"]["config"]["stages"] = [{"model": str(trained / "tiny.onnx"), "every_s": 0.5}]
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    assert launch(load_manifest(path), tmp_path / "out") == 0
    maps = tmp_path / "out" / "maps"
    for t in (2.0, 4.0):
        after = maps / f"after_{scans_of(t)}"
        got = load_npz(after / "tiny.npz")
        want = stage.apply([load_npz(after / f"{i}.npz") for i in stage.inputs])
        assert np.array_equal(got.logodds, want.logodds) and np.array_equal(got.observed, want.observed)
        assert got.observed.any()
    final = load_npz(maps / "tiny.npz")
    want = stage.apply([load_npz(maps / f"{i}.npz") for i in stage.inputs])
    assert np.array_equal(final.logodds, want.logodds)
    assert (maps / "tiny.yaml").exists() and (maps / "tiny.png").exists()
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    s = metrics["stages"]["tiny"]
    assert s["inputs"] == ["nn_plus", "classic"] and s["model_hash"] == stage.hash and 0 < s["fitness_all"] <= 1
    assert "tiny" not in metrics["streams"]  # not a stream of scans: nothing to count as integrated or lost


def test_a_stage_whose_inputs_the_grid_does_not_map_is_refused_before_anything_starts(trained, tmp_path):
    from irmap.framework.errors import ManifestError

    manifest = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 1.0, 1, ["nn"])
    manifest["nodes"]["grid"]["config"]["stages"] = [{"model": str(trained / "tiny.onnx")}]
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    with pytest.raises(ManifestError) as err:
        load_manifest(path)
    text = str(err.value)
    assert "grid" in text and "stages" in text and "reads the maps of ['nn_plus']" in text and "add them" in text


def test_a_session_serving_a_stage_that_reads_the_classic_halves_gets_their_nodes(tmp_path):
    from irmap.learners_onnx.evaluate import CLASSIC_HALVES, session_stages, stage_halves

    stages = session_stages(None, ["nn_plus"])  # the shipped ones: both find their inputs
    assert list(stages) == ["refined_plus", "refined_halves"]
    assert stages["refined_halves"].inputs == ["nn_plus", "classic", "classic_hits", "classic_free"]
    halves = stage_halves(stages.values())
    assert halves == ["classic_hits", "classic_free"]
    assert stage_halves([stages["refined_plus"]]) == []  # a stage that reads no half adds no node
    manifest = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 1.0, 1, ["nn_plus"], list(stages), halves)
    nodes = manifest["nodes"]
    for h in halves:
        assert nodes[h]["kind"] == "classic" and nodes[h]["config"]["evidence"] == CLASSIC_HALVES[h]
    assert set(halves) <= set(nodes["sim"]["config"]["consumers"]) and set(halves) <= set(nodes["grid"]["config"]["learners"])
    path = tmp_path / "manifest.yaml"
    path.write_text(yaml.safe_dump(manifest))
    load_manifest(path)  # the grid's check of each stage's inputs passes: nothing is missing
    # without the halves' nodes the same manifest is refused, naming them
    from irmap.framework.errors import ManifestError

    bare = build_manifest(str(REPO / "deploy" / "worlds" / "demo.yaml"), 1.0, 1, ["nn_plus"], list(stages))
    path.write_text(yaml.safe_dump(bare))
    with pytest.raises(ManifestError) as err:
        load_manifest(path)
    assert "classic_hits" in str(err.value) and "classic_free" in str(err.value)


def test_anchors_are_version_2_of_the_contract_and_a_stage_without_them_is_written_as_before():
    from pydantic import ValidationError

    base = dict(inputs=["nn_plus", "classic"], radius=2, scale=10.0, threshold=0.3, gain=8.0, resolution=0.025)
    for bad, why in (({"anchors": ["nn"]}, "not among the inputs"), ({"anchors": ["classic", "classic"]}, "twice"),
                     ({"sure": 4.0}, "needs anchors"), ({"anchors": ["classic"], "version": 1}, "version 2")):
        with pytest.raises(ValidationError, match=why):
            StageParams(**base, **bad)
    two = StageParams(**base, anchors=["classic"], sure=4.0)
    assert json.loads(two.contract_json()) == {**base, "version": 2, "anchors": ["classic"], "sure": 4.0}
    assert json.loads(StageParams(**base).contract_json()) == {**base, "version": 1}
    # the shipped stages: their metadata is what contract_json writes of it, byte for byte
    import onnx

    for name in ("refined_plus", "refined_halves"):
        text = next(p.value for p in onnx.load(REPO / "learners_onnx" / "stages" / f"{name}.onnx").metadata_props
                    if p.key == "irmap.stage")
        assert StageParams.model_validate_json(text).contract_json() == text


def _with_stage_params(src: Path, dst: Path, **update) -> None:
    import onnx

    m = onnx.load(src)
    for p in m.metadata_props:
        if p.key == "irmap.stage":
            p.value = json.dumps({**json.loads(p.value), **update})
    onnx.save(m, dst)


def test_a_stage_with_anchors_leaves_unobserved_only_the_unsure_cells_no_anchor_observed(trained, tmp_path):
    """The tiny stage served as is and with anchors [classic], sure 2 (a real onnxruntime session each): every
    cell classic observed is kept with the same log-odds; a cell only nn_plus observed is kept, unchanged, where
    |log-odds| >= 2, and is unobserved (log-odds 0) where it is below."""
    _with_stage_params(trained / "tiny.onnx", tmp_path / "anchored.onnx", version=2, anchors=["classic"], sure=2.0)
    plain, anchored = load_stage(trained / "tiny.onnx"), load_stage(tmp_path / "anchored.onnx")
    assert anchored.params.anchors == ["classic"] and anchored.params.sure == 2.0
    run = next((trained / "runs" / "runs").glob("random_2_*"))
    maps = [load_npz(run / "maps" / f"after_{scans_of(6.0)}" / f"{i}.npz") for i in plain.inputs]
    a, b = plain.apply(maps), anchored.apply(maps)
    _, O, _ = common_lattice(maps, plain.params.resolution)
    by_classic, only_nn = O[1], O[0] & ~O[1]
    unsure = only_nn & (np.abs(a.logodds) < 2.0)
    assert by_classic.any() and unsure.any() and (only_nn & ~unsure).any()  # each case occurs in this map
    assert np.array_equal(b.observed, a.observed & ~unsure)
    assert np.array_equal(b.logodds[b.observed], a.logodds[b.observed]) and not b.logodds[unsure].any()


def _held(rng, n, occupied_share, p_anchored, p_beyond, t, beyond_share=0.3):
    """A held-out map: a share of its cells beyond the anchors, each part's P(occupied) drawn by its rule."""
    from irmap.learners_onnx.train_stage import Held

    y = rng.random(n) < occupied_share
    beyond = rng.random(n) < beyond_share
    p = np.where(beyond, p_beyond(y), p_anchored(y))
    return Held(t, p, y, ~beyond, int(n * 1.5))


def test_a_sure_level_is_chosen_only_where_the_cells_it_leaves_out_are_no_better_than_a_guess():
    """Held-out maps with a band of cells beyond the anchors. Where those cells are called the wrong way round
    near the threshold (worse than a guess), a level above 0 is chosen: it raises the objective and the
    arena-wide score. Where they are right, but less often than the anchors' cells, leaving them out would
    still raise the in-world objective: it is refused, as it would lower the arena-wide score."""
    from irmap.learners_onnx.train_stage import (GAINS, SURE_LEVELS, THRESHOLDS, arena_cost, choose, costs_nothing,
                                                 held_scores, objective_score, per_map_scores)

    rng = np.random.default_rng(1)

    def anchored(y):
        return np.where(y, rng.beta(6, 1.5, y.size), rng.beta(1, 12, y.size))

    def wrong(y):  # just above the threshold where free, just below where occupied
        return np.where(y, rng.uniform(0.2, 0.29, y.size), rng.uniform(0.31, 0.4, y.size))

    def weaker(y):  # free, and called so at most thresholds, less surely than the anchors' cells
        return np.where(y, rng.beta(6, 1.5, y.size), rng.uniform(0.1, 0.3, y.size))

    reference = {60.0: (0.9, 0.7), 300.0: (0.9, 0.7)}
    maps = [_held(rng, 8000, 0.15, anchored, wrong, t) for t in (60.0, 300.0)]
    got = choose(maps, "lead", reference, SURE_LEVELS)
    kept = held_scores(maps, got.threshold, got.gain)
    left = held_scores(maps, got.threshold, got.gain, got.sure)
    assert got.sure > 0 and got.score > choose(maps, "lead", reference).score
    assert all(left[t][2] >= kept[t][2] for t in kept) and got.score == pytest.approx(
        objective_score(left, "lead", reference))

    maps = [_held(rng, 8000, 0.15, anchored, weaker, t, 0.3) for t in (60.0, 300.0)]
    got = choose(maps, "lead", reference, SURE_LEVELS)
    assert got.sure == 0 and got == choose(maps, "lead", reference)
    # the guard is what refuses it: some level would have scored higher in-world, at a cost arena-wide
    tempted = [(t, g, level) for t in THRESHOLDS for g in GAINS for level in SURE_LEVELS[1:]
               if objective_score(held_scores(maps, t, g, level), "lead", reference) > got.score]
    assert tempted and all(
        not costs_nothing(arena_cost(per_map_scores(maps, t, g), per_map_scores(maps, t, g, level)))
        for t, g, level in tempted)


def test_a_cost_arena_wide_is_one_the_held_out_maps_can_tell_from_none():
    """Map by map: a small loss on every map is a cost; the same mean loss, with maps that gain and maps that
    lose (an interval holding 0), is not; a gain never is; one map alone is judged by its sign."""
    from irmap.learners_onnx.train_stage import arena_cost, costs_nothing

    def scores(values):
        return {60.0: [(0.0, 0.0, v) for v in values]}

    kept = scores([0.9] * 6)
    assert not costs_nothing(arena_cost(kept, scores([0.899, 0.8992, 0.8988, 0.899, 0.8991, 0.8989])))
    noisy = arena_cost(kept, scores([0.9 + d for d in (0.004, -0.006, 0.003, -0.005, 0.002, -0.004)]))
    assert noisy[60.0][0] < 0 and costs_nothing(noisy)
    assert costs_nothing(arena_cost(kept, scores([0.91] * 6)))
    assert not costs_nothing(arena_cost(scores([0.9]), scores([0.8999]))) and costs_nothing(
        arena_cost(scores([0.9]), scores([0.9])))


def test_sure_levels_without_anchors_or_anchors_beyond_the_inputs_are_refused_before_any_drive(tmp_path, capsys):
    common = ["--random-worlds", "2", "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "x.onnx"), "--quiet"]
    assert main(["train-stage", "--sure", "2", "4", *common]) == 2
    assert "add --anchors classic" in capsys.readouterr().err
    assert main(["train-stage", "--anchors", "classic_hits", *common]) == 2
    assert "anchors ['classic_hits'] are not among the inputs" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_train_stage_with_anchors_records_its_levels_and_keeps_the_arena_wide_score(trained, tmp_path):
    """The tiny stage's drives again (reused), with --anchors classic: the file says which level it took and the
    held-out arena-wide scores with and without it; a level taken cost nothing there that the maps can tell from
    none, and a file that took none is a version-1 stage."""
    rc = main(["train-stage", "--random-worlds", "2", "--lengths", "3", "6", "--runs", str(trained / "runs"),
               "--name", "tiny", "--anchors", "classic", "--sure", "0.5", "2", "--out", str(tmp_path / "a.onnx"),
               "--quiet"])
    assert rc == 0
    stage = load_stage(tmp_path / "a.onnx")
    fit = json.loads(stage.meta["irmap.stage_fit"])
    from irmap.learners_onnx.train_stage import costs_nothing

    assert fit["sure_levels"] == [0.0, 0.5, 2.0] and set(fit["held_out_arena"]) == {"3", "6"}
    change = fit["held_out_arena_change"]
    assert costs_nothing({t: (c["mean"], c["ci95"]) for t, c in change.items()})
    for t in ("3", "6"):
        assert fit["held_out_arena"][t] - fit["held_out_arena_every_cell"][t] == pytest.approx(change[t]["mean"],
                                                                                               abs=2e-6)
    text = next(v for k, v in stage.meta.items() if k == "irmap.stage")
    if stage.params.sure:
        assert stage.params.anchors == ["classic"] and json.loads(text)["version"] == 2
    else:
        assert json.loads(text)["version"] == 1 and "anchors" not in json.loads(text)
        assert fit["held_out_arena"] == fit["held_out_arena_every_cell"] and all(
            c == {"mean": 0.0, "ci95": 0.0} for c in change.values())
