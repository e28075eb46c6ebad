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
    t_sum, g_sum, _ = choose(maps, "sum")
    t_lead, g_lead, lead = choose(maps, "lead", reference)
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
    t_lead, g_lead, _ = choose(maps, "lead", reference)
    t_goal, g_goal, score = choose(maps, "goal", reference)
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
