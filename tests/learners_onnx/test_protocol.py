"""``irmap evaluate --worlds``: the evaluation protocol (learners_onnx/protocol.py) on a couple of small runs."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pytest
import yaml

from irmap.framework.cli import main
from irmap.framework.launcher import launch
from irmap.framework.manifest import load_manifest
from irmap.framework.mapping.world import dump_world, random_world
from irmap.learners_onnx.contract import load_model
from irmap.learners_onnx.evaluate import MODELS_DIR, STAGES_DIR
from irmap.learners_onnx.stage import load_stage
from irmap.learners_onnx.train_stage import STAGE_SIM_SEED
from irmap.learners_onnx.protocol import (COLUMNS, DIAGNOSTICS, EVAL_SIM_SEED, EVAL_WORLD_SEED, MAX_ARENAS, MAX_SEEDS,
                                          Arena, ProtocolError, check_unseen, mean_ci, parse_worlds, scans_of, seen_arenas)

REPO = Path(__file__).resolve().parents[2]


def training_seeds() -> tuple[set[int], set[int]]:
    """The arena seeds (random_world) and simulator seeds of every `irmap dataset` in the Makefile's models
    target: world k of a dataset is driven with seed + k, its k-th generated arena is random_world(seed + k)."""
    arenas, sims = set(), set()
    recipe = (REPO / "Makefile").read_text().replace("\\\n", " ").splitlines()  # continued lines joined
    lines = [ln for ln in recipe if " dataset " in ln]
    assert len(lines) >= 4, "the Makefile's models target records its datasets with `irmap dataset`"
    for line in lines:
        args = shlex.split(line.replace("$(IRMAP)", "irmap").replace("$(SQUARE)", "square.yaml"))
        seed = int(args[args.index("--seed") + 1])
        files = sum(a == "--world" for a in args)
        generated = int(args[args.index("--random-worlds") + 1]) if "--random-worlds" in args else 0
        arenas |= {seed + files + k for k in range(generated)}
        sims |= set(range(seed, seed + files + generated))
    stage = [ln for ln in recipe if " train-stage " in ln]
    assert len(stage) >= 2, "the Makefile's models target trains the map stages with `irmap train-stage`"
    for line in stage:  # the square and random_world(seed + k), k = 1..N, driven with STAGE_SIM_SEED + k
        args = shlex.split(line.replace("$(IRMAP)", "irmap").replace("$(SQUARE)", "square.yaml"))
        seed, n = int(args[args.index("--seed") + 1]), int(args[args.index("--random-worlds") + 1])
        arenas |= {seed + k for k in range(1, n + 1)}
        sims |= {STAGE_SIM_SEED + k for k in range(n + 1)}
    return arenas, sims


def test_the_evaluation_arenas_and_seeds_are_disjoint_from_every_training_and_tuning_one():
    arenas, sims = training_seeds()
    assert arenas and sims
    assert not arenas & set(range(EVAL_WORLD_SEED, EVAL_WORLD_SEED + MAX_ARENAS))
    assert not sims & set(range(EVAL_SIM_SEED, EVAL_SIM_SEED + MAX_SEEDS * MAX_ARENAS))
    # and by what the shipped models say of themselves: every arena they name is a training square or one of those
    models = {p.stem: load_model(p) for p in sorted(MODELS_DIR.glob("*.onnx"))}
    models.update({p.stem: load_stage(p) for p in sorted(STAGES_DIR.glob("*.onnx"))})  # a stage names its arenas too
    assert {"refined_plus", "refined_halves"} <= set(models)
    named = set().union(*(seen_arenas(m) for m in models.values()))
    assert {f"random_{k}" for k in arenas} <= named
    assert all(n in {"train_square"} or (n.startswith("random_") and int(n[7:]) in arenas) for n in named), named


def test_an_arena_a_model_was_trained_on_is_refused_by_name_and_by_content(tmp_path):
    nn_plus = {"nn_plus": load_model(MODELS_DIR / "nn_plus.onnx")}
    check_unseen(parse_worlds(["random:3"], tmp_path), nn_plus)  # the protocol's own arenas: unseen
    renamed = tmp_path / "innocent.yaml"  # random_2, a training arena of nn_plus, under another name
    renamed.write_text(dump_world(random_world(2).model_copy(update={"name": "innocent"})))
    with pytest.raises(ProtocolError) as err:
        check_unseen(parse_worlds([str(renamed)], tmp_path), nn_plus)
    assert "nn_plus was trained or tuned on random_2, the same arena as innocent" in str(err.value)
    named = tmp_path / "random_1.yaml"  # another arena under a training arena's name
    named.write_text(dump_world(random_world(999_999).model_copy(update={"name": "random_1"})))
    with pytest.raises(ProtocolError) as err:
        check_unseen([Arena("random_1", named)], nn_plus)
    assert "nn_plus was trained or tuned on random_1" in str(err.value) and "the same arena" not in str(err.value)
    moved = tmp_path / "moved.yaml"  # a training arena with another start pose is still that arena
    moved.write_text(dump_world(random_world(3).model_copy(update={"name": "moved", "start": random_world(4).start})))
    with pytest.raises(ProtocolError, match="random_3, the same arena as moved"):
        check_unseen(parse_worlds([str(moved)], tmp_path), nn_plus)
    twice = parse_worlds(["random:1"], tmp_path)
    with pytest.raises(ProtocolError, match="is the same arena as"):
        check_unseen(twice + [Arena("again", twice[0].path)], nn_plus)
    for bad in ("random:0", "random:x", "random:5-3", f"random:0-{MAX_ARENAS}"):
        with pytest.raises(ProtocolError, match="random:N .* or random:A-B"):
            parse_worlds([bad], tmp_path)


def test_a_range_of_generated_arenas_keeps_each_arenas_number_and_so_its_seeds(tmp_path):
    first, later = parse_worlds(["random:12"], tmp_path), parse_worlds(["random:10-11"], tmp_path)
    assert [a.name for a in later] == [f"random_{EVAL_WORLD_SEED + 10}", f"random_{EVAL_WORLD_SEED + 11}"]
    assert [(a.name, a.index) for a in later] == [(a.name, a.index) for a in first[10:]]
    assert later[0].path.read_text() == first[10].path.read_text()


def test_mean_and_confidence_interval():
    m, ci = mean_ci([0.8, 0.9, 1.0])
    assert m == pytest.approx(0.9) and ci == pytest.approx(4.302653 * 0.1 / np.sqrt(3), rel=1e-6)  # t(0.975, 2)
    assert mean_ci([0.5, None, float("nan")]) == (0.5, pytest.approx(float("nan"), nan_ok=True))


def test_a_fall_of_all_is_measured_run_by_run_with_its_interval():
    """length_steps: each run's own change between two lengths (paired), its mean and interval, and how many fell;
    the goals' lines give it for each fall, and a stream that rises gets no line. classic_leads: the same of a
    stream's lead over the classic model at one length; the goals' line gives the smallest."""
    from irmap.learners_onnx.protocol import _paired_text, aggregate, classic_leads, length_steps, verdicts

    def run(classic, learned):
        return {"scores": {s: {f"{t:g}": {c: v for c in (*COLUMNS, *DIAGNOSTICS)} for t, v in zip((60, 300, 600), vals)}
                           for s, vals in (("classic", classic), ("x", learned))}}

    runs = [run((0.90, 0.91, 0.92), (0.95, 0.97, 0.96)), run((0.90, 0.91, 0.92), (0.95, 0.96, 0.97)),
            run((0.90, 0.91, 0.92), (0.95, 0.98, 0.95))]
    lengths = [600.0, 60.0, 300.0]
    steps = length_steps(runs, ["classic", "x"], lengths)
    assert list(steps["x"]) == ["60 -> 300", "300 -> 600"]
    fall = steps["x"]["300 -> 600"]
    m, ci = mean_ci([-0.01, 0.01, -0.03])
    assert (fall["mean"], fall["ci95"], fall["n"], fall["falls"]) == (pytest.approx(m), pytest.approx(ci), 3, 2)
    assert steps["classic"]["300 -> 600"] == {"mean": pytest.approx(0.01), "ci95": pytest.approx(0.0), "n": 3,
                                              "falls": 0}
    leads = classic_leads(runs, ["classic", "x"], lengths)
    assert set(leads) == {"x"} and leads["x"]["600"]["fitness_all"]["mean"] == pytest.approx(0.04)
    lines = verdicts(aggregate(runs, ["classic", "x"], lengths), ["classic", "x"], lengths, steps, leads)
    lead = leads["x"]["600"]["fitness_all"]
    assert f'at every length: yes (smallest lead, "all" at 600 s: +0.0400 ± {lead["ci95"]:.4f} paired, behind in 0 ' \
           "of 3 runs)" in "\n".join(lines)
    assert lines[-1] == f"- `x`: \"all\" falls as the drive gets longer (300 -> 600 s: {m:+.4f} ± {ci:.4f} paired, falls " \
                        "in 2 of 3 runs)"
    assert not any("`classic`" in line for line in lines)
    # a score not defined in a run ("occupied" with no occupied cell observed) leaves that run out of the pair
    runs[0]["scores"]["x"]["300"]["fitness_occupied"] = None
    lead = classic_leads(runs, ["classic", "x"], lengths)["x"]["300"]["fitness_occupied"]
    assert lead["n"] == 2 and lead["mean"] == pytest.approx(np.mean([0.96 - 0.91, 0.98 - 0.91]))
    tiny = {"mean": -4.7e-05, "ci95": 0.0088, "n": 10, "falls": 4}  # arenas 90 to 99's lead at 60 s: not "-0.0000"
    assert _paired_text(tiny, "behind") == ": -0.00005 ± 0.0088 paired, behind in 4 of 10 runs"


def world_cells(run: dict) -> int:
    from irmap.framework.mapping.world import ground_truth, load_world

    return ground_truth(load_world(run["world"]), 0.025).occupied.size


def test_the_protocol_scores_every_length_of_one_drive_and_reuses_finished_runs(tmp_path, capsys):
    out = tmp_path / "protocol"
    argv = ["evaluate", "--worlds", "random:2", "--lengths", "1", "2", "--models", "nn", "--out", str(out), "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["arenas"] == [f"random_{EVAL_WORLD_SEED}", f"random_{EVAL_WORLD_SEED + 1}"]
    assert [r["sim_seed"] for r in report["runs"]] == [EVAL_SIM_SEED, EVAL_SIM_SEED + 1]
    assert report["streams"] == ["classic", "nn"] and report["lengths_s"] == [1.0, 2.0]
    for run in report["runs"]:
        for stream in ("classic", "nn"):
            for length in ("1", "2"):
                s = run["scores"][stream][length]
                assert 0 < s["fitness_all"] <= 1 and 0 < s["arena_all"] <= 1 and s["cells_scored"] > 0
                # arena-wide counts the cells a map never observed as 0.5: a partial map scores lower there
                assert s["arena_all"] < s["fitness_all"]
                assert s["free_error"] + s["occupied_error"] == pytest.approx(1 - s["fitness_all"])
                assert 0 <= s["boundary_error"] <= 1 - s["fitness_all"] + 1e-12
                assert 0 < s["coverage"] < 1 and s["cells_scored"] == pytest.approx(s["coverage"] * world_cells(run))
                if s["fitness_occupied"] is not None:  # where "occupied" loses: the grazed cells' part of it
                    assert 0 <= s["grazed_share"] <= 1 and 0 <= s["grazed_error"] <= 1
                # like for like: "all" is the classic model's cells' and the rest's, weighted by their shares
                share = s["beyond_classic_share"]
                rest = s["beyond_classic_all"] if share else 0.0
                assert s["fitness_all"] == pytest.approx((1 - share) * s["classic_cells_all"] + share * rest, abs=1e-12)
                if stream == "classic":
                    assert share == 0 and s["classic_cells_all"] == pytest.approx(s["fitness_all"], abs=1e-12)
                    assert s["classic_cells_occupied"] == pytest.approx(s["fitness_occupied"], abs=1e-12)
            # the shortest length's cells: "all" over them is that length's "all"; later, it is over fewer cells
            first = run["scores"][stream]["1"]
            assert first["same_cells_all"] == pytest.approx(first["fitness_all"])
            assert 0 < run["scores"][stream]["2"]["same_cells_all"] <= 1
    for stream in ("classic", "nn"):
        c = report["summary"][stream]["2"]["arena_all"]
        vals = [r["scores"][stream]["2"]["arena_all"] for r in report["runs"]]
        assert c["n"] == 2 and c["mean"] == pytest.approx(np.mean(vals))
        step = report["all_steps"][stream]["1 -> 2"]  # paired: each run's own change, as in the goals' lines
        assert step["n"] == 2 and step["mean"] == pytest.approx(np.mean(
            [r["scores"][stream]["2"]["fitness_all"] - r["scores"][stream]["1"]["fitness_all"] for r in report["runs"]]))
    assert (out / "fitness_vs_length.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (out / "protocol.md").read_text()
    assert "## 2 simulated s" in table and "| nn |" in table

    # the map after 1 s of the 2 s drive is, bit for bit, the map of a 1 s drive: one run gives every length
    run = out / "runs" / f"random_{EVAL_WORLD_SEED}_s{EVAL_SIM_SEED}"
    # same_cells_all after 2 s, from the files by another road: the 1 s map's observed cells as a mask on the
    # 2 s map's lattice, scored by the grid's own map_fitness
    from irmap.framework.mapping.occupancy import load_npz, map_fitness, origin_cell
    from irmap.framework.mapping.world import ground_truth, load_world

    truth = ground_truth(load_world(report["runs"][0]["world"]), 0.025)
    a, b = (load_npz(run / "maps" / f"after_{scans_of(t)}" / "nn.npz") for t in (1, 2))
    (ia, ja), (ib, jb) = origin_cell(a.origin, 0.025), origin_cell(b.origin, 0.025)
    mask = np.zeros_like(b.observed)
    mask[ia - ib:ia - ib + a.observed.shape[0], ja - jb:ja - jb + a.observed.shape[1]] = a.observed
    want = map_fitness(b.logodds, mask, b.origin, 0.025, truth.lookup, truth.inside)["fitness_all"]
    assert report["runs"][0]["scores"]["nn"]["2"]["same_cells_all"] == pytest.approx(want, abs=1e-12)
    assert want != pytest.approx(report["runs"][0]["scores"]["nn"]["2"]["fitness_all"], abs=1e-6)  # other cells
    # like for like after 2 s, by another road: the cells both maps list, as sets of global cells
    from irmap.framework.mapping.occupancy import dense_cells, fitness, probability

    c = load_npz(run / "maps" / f"after_{scans_of(2)}" / "classic.npz")
    ours = {tuple(x): k for k, x in enumerate(dense_cells(b.observed, b.origin, 0.025))}
    both = sorted(set(ours) & {tuple(x) for x in dense_cells(c.observed, c.origin, 0.025)})
    both = [x for x in both if truth.inside(np.array([x]))[0]]
    p = probability(b.logodds[b.observed])[[ours[x] for x in both]]
    got = report["runs"][0]["scores"]["nn"]["2"]
    assert got["classic_cells_all"] == pytest.approx(fitness(p, truth.lookup(np.array(both))), abs=1e-12)
    assert 0 < got["beyond_classic_share"] < 1  # nn observes cells the classic model does not
    assert got["classic_there_all"] == pytest.approx(
        fitness(probability(c.logodds[c.observed])[[{tuple(x): k for k, x in enumerate(
            dense_cells(c.observed, c.origin, 0.025))}[x] for x in both]], truth.lookup(np.array(both))), abs=1e-12)
    assert "## Like for like with the classic model" in table and "on the cells both observed" in table
    short = yaml.safe_load((run / "manifest.yaml").read_text())
    short["nodes"]["sim"]["config"]["duration_s"] = 1.0
    short["nodes"]["grid"]["config"]["maps_after"] = []
    (tmp_path / "short").mkdir()
    (tmp_path / "short" / "manifest.yaml").write_text(yaml.safe_dump(short))
    assert launch(load_manifest(tmp_path / "short" / "manifest.yaml"), tmp_path / "short") == 0
    for stream in ("classic", "nn"):
        a, b = np.load(run / "maps" / f"after_{scans_of(1)}" / f"{stream}.npz"), np.load(tmp_path / "short" / "maps" / f"{stream}.npz")
        assert all(np.array_equal(a[k], b[k]) for k in a.files), stream
        assert np.load(run / "maps" / f"after_{scans_of(2)}" / f"{stream}.npz")["observed"].sum() > a["observed"].sum()

    # the same command again: every run is reused, none is launched
    logs = sorted(p.stat().st_mtime_ns for p in (out / "runs").rglob("logs/*"))
    assert main(argv[:-1]) == 0
    assert re.search(r"reused .*scores\.json", capsys.readouterr().err)
    assert sorted(p.stat().st_mtime_ns for p in (out / "runs").rglob("logs/*")) == logs


def test_like_for_like_scores_on_hand_made_maps():
    """``classic_cells`` on a 4 x 4 world, occupied at (1, 1) and (2, 2): the classic model observes rows 0 and 1,
    the stream rows 1 to 4 of a lattice of its own (row 4 lies beyond the world); the scores, worked out by hand,
    and the cases with no cell in common, no occupied cell in common and an empty map."""
    from irmap.framework.mapping.occupancy import DenseMap, probability
    from irmap.framework.mapping.world import GroundTruth
    from irmap.learners_onnx.protocol import classic_cells

    occ = np.zeros((4, 4), bool)
    occ[1, 1] = occ[2, 2] = True
    truth = GroundTruth(occupied=occ, origin=(0.0, 0.0), resolution=0.025, i0=0, j0=0)

    def dense(rows, logodds, first_row=0, height=4):
        seen = np.zeros((height, 4), bool)
        seen[[r - first_row for r in rows]] = True
        return DenseMap(np.full((height, 4), logodds), seen, 0.025, (0.0, first_row * 0.025))

    classic = dense([0, 1], -1.0)  # p = 0.269 everywhere it observed
    stream = dense([1, 2, 3, 4], 2.0, first_row=1)  # p = 0.881; row 4 is outside the world
    got = classic_cells(stream, classic, truth)
    ps, pc = float(probability(2.0)), float(probability(-1.0))
    # the cells both observed: row 1, one of its four cells occupied
    assert got["classic_cells_all"] == pytest.approx(1 - (3 * ps + (1 - ps)) / 4)
    assert got["classic_cells_occupied"] == pytest.approx(ps)
    assert got["classic_there_all"] == pytest.approx(1 - (3 * pc + (1 - pc)) / 4)
    assert got["classic_there_occupied"] == pytest.approx(pc)
    # beyond: rows 2 and 3 inside the world (row 4 is not scored), (2, 2) occupied
    assert got["beyond_classic_share"] == pytest.approx(8 / 12)
    assert got["beyond_classic_all"] == pytest.approx(1 - (7 * ps + (1 - ps)) / 8)
    # the other way round: the classic model's cells beyond the stream's are row 0
    back = classic_cells(classic, stream, truth)
    assert back["beyond_classic_share"] == pytest.approx(0.5) and back["classic_cells_all"] == got["classic_there_all"]

    apart = classic_cells(dense([3], 2.0), dense([0], -1.0), truth)  # no cell in common
    assert apart["beyond_classic_share"] == 1 and np.isnan(apart["classic_cells_all"])
    assert np.isnan(apart["classic_there_all"])
    free_only = classic_cells(dense([0, 1], 2.0), dense([0], -1.0), truth)  # in common: row 0, all free
    assert free_only["classic_cells_all"] == pytest.approx(1 - ps) and np.isnan(free_only["classic_cells_occupied"])
    empty = classic_cells(dense([], 2.0), classic, truth)
    assert all(np.isnan(v) for v in empty.values())


def test_protocol_options_without_worlds_are_refused_not_ignored(capsys):
    assert main(["evaluate", "--lengths", "60", "120"]) == 2
    assert "--lengths and --seeds belong to the protocol: give --worlds too" in capsys.readouterr().err


def _folder(d: Path, arenas: list[str], values: list[float], streams=("classic", "x"), models=None) -> Path:
    """A finished protocol folder as `irmap evaluate --worlds` leaves it: protocol.json and each run's scores.json."""
    runs = []
    for k, (arena, v) in enumerate(zip(arenas, values)):
        scores = {s: {f"{t:g}": {c: v + 0.01 * i + 0.001 * j for c in (*COLUMNS, *DIAGNOSTICS)}
                      for j, t in enumerate((60, 300))} for i, s in enumerate(streams)}
        run = {"arena": arena, "world": f"{d}/worlds/{arena}.yaml", "sim_seed": EVAL_SIM_SEED + k, "scores": scores}
        done = d / "runs" / f"{arena}_s{EVAL_SIM_SEED + k}_explore"
        done.mkdir(parents=True)
        (done / "scores.json").write_text(json.dumps({**run, "inputs": {"models": models or {"x": "abc"}}}))
        runs.append(run)
    (d / "protocol.json").write_text(json.dumps({"command": f"irmap evaluate --worlds ... --out {d}", "arenas": arenas,
                                                 "seeds": 1, "lengths_s": [60.0, 300.0], "controller": "explore",
                                                 "streams": list(streams), "runs": runs}))
    return d


def test_pooled_folders_give_one_table_over_all_their_runs_and_refuse_what_cannot_be_pooled(tmp_path, capsys):
    a = _folder(tmp_path / "a", ["random_100080", "random_100081"], [0.90, 0.92])
    b = _folder(tmp_path / "b", ["random_100090", "random_100090"], [0.97, 0.98])  # one arena, two seeds
    assert main(["evaluate", "--pool", str(a), str(b), "--out", str(tmp_path / "pooled"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["arenas"] == ["random_100080", "random_100081", "random_100090"] and len(report["runs"]) == 4
    assert report["summary"]["x"]["300"]["fitness_all"]["mean"] == pytest.approx(np.mean([0.911, 0.931, 0.981, 0.991]))
    assert report["summary"]["x"]["300"]["fitness_all"]["n"] == 4
    assert report["all_steps"]["x"]["60 -> 300"]["mean"] == pytest.approx(0.001)
    assert report["pooled"] == [json.loads((d / "protocol.json").read_text())["command"] for d in (a, b)]
    assert "3 arenas, 4 runs pooled from 2 protocol folders" in (tmp_path / "pooled" / "protocol.md").read_text()
    assert (tmp_path / "pooled" / "fitness_vs_length.png").read_bytes()[:4] == b"\x89PNG"
    refused = {
        "twice": _folder(tmp_path / "c", ["random_100090"], [0.95]),
        "streams": _folder(tmp_path / "d", ["random_100095"], [0.95], streams=("classic", "y")),
        "files": _folder(tmp_path / "e", ["random_100096"], [0.95], models={"x": "def"}),
    }
    said = {"twice": "random_100090 in more than one folder", "streams": "its streams",
            "files": "served different model or stage files"}
    for why, other in refused.items():
        assert main(["evaluate", "--pool", str(a), str(b), str(other), "--out", str(tmp_path / why)]) == 2
        assert said[why] in capsys.readouterr().err and not (tmp_path / why).exists()
    assert main(["evaluate", "--pool", str(a), str(b), "--out", str(a)]) == 2  # its own report would be overwritten
    assert "is one of the folders pooled" in capsys.readouterr().err
    assert main(["evaluate", "--pool", str(a), "--worlds", "random:2", "--out", str(tmp_path / "w")]) == 2
    assert "--pool reads finished protocol folders" in capsys.readouterr().err


def test_another_controllers_run_has_a_folder_of_its_own():
    from irmap.learners_onnx.protocol import run_name

    assert run_name("random_100003", 200003) == "random_100003_s200003"  # as before the explorer: runs reused
    assert run_name("random_100003", 200003, "wander") == "random_100003_s200003"
    assert run_name("random_100003", 200003, "explore") == "random_100003_s200003_explore"


def test_only_a_changed_stage_file_is_made_again_from_the_maps_anything_else_drives_again():
    from irmap.learners_onnx.protocol import changed_stages

    manifest = {"session": "p", "nodes": {}}
    inputs = {"models": {"nn_plus": "a", "refined_halves": "s1"}, "world_sha256": "w"}
    done = {"manifest": manifest, "inputs": inputs}
    stages = {"refined_halves": object()}
    again = {**inputs, "models": {"nn_plus": "a", "refined_halves": "s2"}}
    assert changed_stages(done, manifest, again, stages) == ["refined_halves"]
    assert changed_stages(done, manifest, inputs, stages) == []  # nothing changed: reused as it is
    for other in ({**again, "models": {"nn_plus": "b", "refined_halves": "s2"}},  # a learner changed too
                  {**again, "world_sha256": "x"},  # the world was edited
                  {**again, "models": {"nn_plus": "a", "refined_halves": "s2", "refined_plus": "t"}}):  # one more
        assert changed_stages(done, manifest, other, stages) == []
    assert changed_stages(done, {**manifest, "session": "q"}, again, stages) == []
    assert changed_stages(None, manifest, again, stages) == []
    assert changed_stages(done, manifest, again, {}) == []  # not served as a stage


def test_a_retrained_stage_is_scored_on_a_finished_protocol_without_driving_again(tmp_path, monkeypatch, capfd):
    """A protocol serving a stage, then its file changed (here its sure level, so its maps change) and the same
    command again: nothing is launched, the stage's maps after each length are its file applied to the run's
    input maps, as the grid applies it; the other streams' scores are those of the drive, and scores.json says
    which stage was made again, from which file to which."""
    import irmap.framework.launcher as launcher
    import irmap.learners_onnx.evaluate as evaluate
    from irmap.framework.mapping.occupancy import load_npz
    from irmap.learners_onnx.stage import load_stage

    stages = tmp_path / "stages"
    stages.mkdir()
    shipped = evaluate.STAGES_DIR / "refined_halves.onnx"
    (stages / "refined_halves.onnx").write_bytes(shipped.read_bytes())
    monkeypatch.setattr(evaluate, "STAGES_DIR", stages)
    out = tmp_path / "protocol"
    argv = ["evaluate", "--worlds", "random:1", "--lengths", "2", "3", "--models", "nn_plus", "--stages",
            "refined_halves", "--out", str(out), "--json"]
    assert main(argv) == 0
    first = json.loads(capfd.readouterr().out)["runs"][0]
    before = load_stage(stages / "refined_halves.onnx")
    import onnx

    m = onnx.load(stages / "refined_halves.onnx")
    for p in m.metadata_props:
        if p.key == "irmap.stage":
            p.value = json.dumps({**json.loads(p.value), "version": 2, "anchors": ["classic"], "sure": 9.5})
    onnx.save(m, stages / "refined_halves.onnx")
    after = load_stage(stages / "refined_halves.onnx")

    def no_launch(*_a, **_k):
        raise AssertionError("a run was launched: only the stage changed")

    monkeypatch.setattr(launcher, "launch", no_launch)
    assert main(argv) == 0
    captured = capfd.readouterr()
    assert "refined_halves made again from its maps" in captured.err
    second = json.loads(captured.out)["runs"][0]
    run = out / "runs" / f"random_{EVAL_WORLD_SEED}_s{EVAL_SIM_SEED}"
    for t in (2.0, 3.0):
        folder = run / "maps" / f"after_{scans_of(t)}"
        got = load_npz(folder / "refined_halves.npz")
        want = after.apply([load_npz(folder / f"{i}.npz") for i in after.inputs])
        assert np.array_equal(got.observed, want.observed) and np.array_equal(got.logodds, want.logodds)
        assert got.observed.sum() < before.apply([load_npz(folder / f"{i}.npz") for i in before.inputs]).observed.sum()
    for stream in ("classic", "nn_plus"):
        assert second["scores"][stream] == first["scores"][stream]
    assert second["scores"]["refined_halves"] != first["scores"]["refined_halves"]
    done = json.loads((run / "scores.json").read_text())
    assert done["restaged"] == {"refined_halves": {"driven_with": before.hash, "now": after.hash}}
    assert done["inputs"]["models"]["refined_halves"] == after.hash
    # and once more: reused as it is now
    assert main(argv) == 0 and "reused" in capfd.readouterr().err
