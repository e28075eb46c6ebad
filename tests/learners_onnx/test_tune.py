"""irmap.learners_onnx.tune: the search fuses as the grid does, keeps its best, and the file carries it to the node."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from irmap.framework.progress import add_quiet
from irmap.learners_onnx.contract import ISM_KEY, load_model
from irmap.learners_onnx.dataset import make_dataset
from irmap.learners_onnx.ism import IsmParams, scan_logodds
from irmap.learners_onnx.train import train_model
from irmap.learners_onnx.tune import TuneError, _Fusion, candidates, register, tune
from irmap.framework.mapping import occupancy
from irmap.framework.mapping.occupancy import DEFAULT_CLAMP, TiledGrid, fitness, probability

REPO = Path(__file__).resolve().parents[2]
SQUARE = REPO / "deploy" / "worlds" / "train_square.yaml"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("tune")
    ds = make_dataset([SQUARE], duration_s=3.0, seed=0, every=1)
    model, _ = train_model(make_dataset([SQUARE], duration_s=4.0, seed=1, every=4), "dt", "beams", seed=0)
    (d / "m.onnx").write_bytes(model)
    ds.save(d / "tune.npz")
    return d, ds


def _run(*argv: str) -> int:
    """``irmap tune ARGV`` as the CLI builds it (every command gets --quiet once all are registered); raises."""
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    add_quiet(parser)
    args = parser.parse_args(["tune", *argv])
    return args.func(args)


@pytest.mark.parametrize("clip_whole", [0, 1 << 30], ids=["clip-touched-cells", "clip-whole-array"])
def test_dense_fusion_is_the_grids_fusion(data, monkeypatch, clip_whole):
    """_Fusion's equation (8) per scan (the grid's add_logodds, on a dense array) gives the TiledGrid map cell for
    cell, hence the same fitness, whichever way add_logodds clamps (a large array: the touched cells)."""
    d, ds = data
    monkeypatch.setattr(occupancy, "_CLIP_WHOLE", clip_whole)
    rng = np.random.default_rng(0)
    l = rng.normal(0, 1.5, len(ds.cells)).astype(np.float32)  # large terms: the clamp is hit
    keep = rng.random(len(ds.cells)) > 0.3
    (fa, fo), = _Fusion(ds).score(l, keep)
    grid = TiledGrid(0.025, clamp=DEFAULT_CLAMP)
    for s in range(ds.n_scans):
        rows = np.flatnonzero((ds.scan_index == s) & keep)
        grid.integrate(ds.cells[rows], l[rows])
    cells = np.unique(ds.cells[keep], axis=0)
    truth = np.zeros(len(cells), bool)
    lookup = {tuple(c): bool(y) for c, y in zip(ds.cells, ds.labels)}
    truth[:] = [lookup[tuple(c)] for c in cells]
    p = probability(grid.values(cells))
    assert fa == pytest.approx(fitness(p, truth), abs=1e-6)
    assert fo == pytest.approx(fitness(p[truth], truth[truth]), abs=1e-6)


def test_add_logodds_gives_the_same_map_whichever_cells_it_clamps(monkeypatch):
    """Equation (8) on a dense array with repeated cells: each term counts, the clamp comes after them all, and
    clamping the touched cells or the whole array is the same map, bit for bit."""
    rng = np.random.default_rng(1)
    scans = [(rng.integers(0, 5000, 700), rng.normal(0, 2.0, 700).astype(np.float32)) for _ in range(200)]
    maps = []
    for clip_whole in (0, 1 << 30):
        monkeypatch.setattr(occupancy, "_CLIP_WHOLE", clip_whole)
        acc = np.zeros(5000, np.float32)
        for idx, l in scans:
            occupancy.add_logodds(acc, idx, l)
        maps.append(acc)
    assert maps[0].tobytes() == maps[1].tobytes()
    want = np.zeros(5000, np.float64)
    for idx, l in scans:  # by hand, cell by cell
        np.add.at(want, idx, l.astype(np.float64))
        want = np.clip(want, *DEFAULT_CLAMP)
    np.testing.assert_allclose(maps[0], want, atol=1e-4)
    assert maps[0].min() == DEFAULT_CLAMP[0] and maps[0].max() == DEFAULT_CLAMP[1]


def test_tune_keeps_the_best_candidate_and_writes_it_into_the_file(data, capsys):
    d, ds = data
    best, rows = tune(d / "m.onnx", ds)
    assert rows[0]["params"] == best and len(rows) == len(candidates(load_model(d / "m.onnx").class_prior))
    scores = [r["score"] for r in rows]
    assert scores == sorted(scores, reverse=True)
    assert any(r["params"] == IsmParams() for r in rows)  # the untuned default is one of the candidates
    assert _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--out", str(d / "t.onnx"),
                "--quiet", "--show", "3") == 0
    out = capsys.readouterr().out
    assert "dead zone" in out and "untuned" in out
    served = load_model(d / "t.onnx")
    assert served.ism == best
    props = {p.key: p.value for p in onnx.load(d / "t.onnx").metadata_props}
    ism = json.loads(props[ISM_KEY])
    assert ism["tuned_on"] == "train_square" and ism["fitness_all"] == pytest.approx(rows[0]["fitness_all"], abs=1e-6)
    # everything else in the file is as trained
    before = {p.key: p.value for p in onnx.load(d / "m.onnx").metadata_props}
    assert {k: v for k, v in props.items() if k != ISM_KEY} == before
    # the served log-odds follow the tuned parameters
    p = np.array([0.0, best.free_below or 0.0, 0.99])
    l, keep, _ = scan_logodds(p, served.class_prior, served.ism)
    assert keep[0] and keep[2] and l[2] > 0


def test_tune_refuses_data_recorded_at_another_scan_rate(data, tmp_path):
    d, _ = data
    sparse = make_dataset([SQUARE], duration_s=1.0, seed=0, every=2)
    sparse.save(tmp_path / "sparse.npz")
    with pytest.raises(TuneError, match="--every 1"):
        _run("--model", str(d / "m.onnx"), "--data", str(tmp_path / "sparse.npz"))
    with pytest.raises(TuneError, match="does not exist"):
        _run("--model", str(tmp_path / "none.onnx"), "--data", str(d / "tune.npz"))


def test_a_model_with_a_broken_ism_prop_is_refused_with_the_reason(data, tmp_path):
    from irmap.framework.errors import ModelError
    from irmap.learners_onnx.tune import with_ism

    d, _ = data
    bad = tmp_path / "bad.onnx"
    for ism in ({"gain": 0.1, "free_below": 0.6, "occupied_above": 0.2}, {"gain": True},
                {"gain": 0.1, "max_abs_logodds": float("inf")}, [0.1]):
        bad.write_bytes(with_ism((d / "m.onnx").read_bytes(), ism))
        with pytest.raises(ModelError, match="irmap.ism"):
            load_model(bad)


def test_lengths_score_the_first_part_of_each_drive_as_a_shorter_drive_would(data, tmp_path, capsys):
    """The map after S s of a drive, as ``--lengths`` scores it, is the map of a drive of S s: the 1.5 s dataset
    with the same seed gives every candidate the same fitness, and the full length gives the scores without
    lengths. The mean over the lengths is what is maximised."""
    d, _ = data
    # two worlds (the square driven with seeds 0 and 1): each world's part is counted from its own first scan
    ds = make_dataset([SQUARE, SQUARE], duration_s=3.0, seed=0, every=1)
    ds.save(d / "tune2.npz")
    short = make_dataset([SQUARE, SQUARE], duration_s=1.5, seed=0, every=1)
    _, alone = tune(d / "m.onnx", short)
    _, whole = tune(d / "m.onnx", ds)
    best, rows = tune(d / "m.onnx", ds, lengths_s=[3.0, 1.5, 1.5])  # sorted and counted once
    by_params = {r["params"]: r for r in rows}
    for r in alone:
        (_, fa, fo), _ = by_params[r["params"]]["by_length"]
        assert fa == pytest.approx(r["fitness_all"], abs=1e-12, nan_ok=True)
        assert fo == pytest.approx(r["fitness_occupied"], abs=1e-12, nan_ok=True)
    for r in whole:
        _, (_, fa, fo) = by_params[r["params"]]["by_length"]
        assert fa == pytest.approx(r["fitness_all"], abs=1e-12, nan_ok=True)
    top = rows[0]
    assert top["params"] == best
    assert top["fitness_all"] == pytest.approx(np.mean([b[1] for b in top["by_length"]]))
    # the candidates differ at 1.5 s, so the checks above can fail
    assert len(np.unique([r["fitness_all"] for r in alone if np.isfinite(r["fitness_all"])])) > 1
    assert _run("--model", str(d / "m.onnx"), "--data", str(d / "tune2.npz"), "--out", str(tmp_path / "t.onnx"),
                "--lengths", "3", "1.5", "--show", "2", "--quiet") == 0
    assert "all 1.5 s" in capsys.readouterr().out
    ism = json.loads({p.key: p.value for p in onnx.load(tmp_path / "t.onnx").metadata_props}[ISM_KEY])
    assert ism["objective"].startswith("mean over the maps after 1.5, 3 s") and load_model(tmp_path / "t.onnx").ism == best
    with pytest.raises(TuneError, match=r"--lengths 9: give lengths in \(0, 3\] s"):
        _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--lengths", "9", "--quiet")
    with pytest.raises(TuneError, match="at least one control step"):
        tune(d / "m.onnx", ds, lengths_s=[0.004])


def test_candidates_fused_together_score_as_one_at_a_time_through_scan_logodds(data, monkeypatch):
    """tune() fuses many candidates in one pass (score_world) from scan_logodds' steps computed once: every row is,
    bit for bit, what scan_logodds and a one-candidate pass (score_after) give, in chunks of any size."""
    import irmap.learners_onnx.tune as tune_mod

    d, ds = data
    m = load_model(d / "m.onnx")
    p = m.predict(m.feature_set.compute_many(ds.ir, ds.pose, ds.scan_index, ds.cells, 0.025, m.feature_params))
    fusion = _Fusion(ds)
    want = {}
    for c in candidates(m.class_prior):
        l, keep, _ = scan_logodds(p, m.class_prior, c)
        want[c] = fusion.score_after(l, keep, [1.0, 2.0, 3.0])
    for chunk_bytes in (1, 1 << 31):  # one candidate per pass; all in one
        monkeypatch.setattr(tune_mod, "_CHUNK_BYTES", chunk_bytes)
        _, rows = tune(d / "m.onnx", ds, lengths_s=[1.0, 2.0, 3.0])
        for r in rows:
            assert np.array_equal(np.array(r["per_world"]), np.array(want[r["params"]]), equal_nan=True)
    assert len({tuple(np.ravel(v)) for v in want.values()}) > 10  # the candidates differ, so the check can fail


def test_the_rising_objective_keeps_the_best_candidate_whose_all_does_not_fall(data, tmp_path, capsys):
    d, ds = data
    _, by_sum = tune(d / "m.onnx", ds, lengths_s=[1.0, 2.0, 3.0])
    best, rows = tune(d / "m.onnx", ds, lengths_s=[1.0, 2.0, 3.0], objective="rising")
    alls = [a for _, a, _ in rows[0]["by_length"]]
    assert rows[0]["params"] == best and rows[0]["rising"] and alls == sorted(alls)
    rising = [r for r in by_sum if r["rising"]]
    assert rising[0]["params"] == best  # the best score among those that rise
    assert 0 < len(rising) < len(by_sum)  # some fall on this data, so the objective chooses
    assert [r["params"] for r in rows[:len(rising)]] == [r["params"] for r in rising]
    assert _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--out", str(tmp_path / "r.onnx"),
                "--lengths", "1", "2", "3", "--objective", "rising", "--quiet") == 0
    assert f"does not fall with the length for {len(rising)} of {len(rows)}" in capsys.readouterr().out
    ism = json.loads({p.key: p.value for p in onnx.load(tmp_path / "r.onnx").metadata_props}[ISM_KEY])
    assert ism["objective"].endswith("does not fall from one length to the next")
    assert load_model(tmp_path / "r.onnx").ism == best
    with pytest.raises(TuneError, match="two or more"):
        _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--objective", "rising", "--quiet")
    with pytest.raises(TuneError, match="two or more"):
        tune(d / "m.onnx", ds, lengths_s=[2.0, 2.0], objective="rising")


@pytest.mark.parametrize("clip_whole", [0, 1 << 30], ids=["clip-touched-cells", "clip-whole-array"])
def test_one_pass_for_many_candidates_is_the_grids_fusion_per_candidate_bit_for_bit(data, monkeypatch, clip_whole):
    """score_world (many candidates, one pass) against score_after (one candidate, the grid's add_logodds), with
    terms large enough that the clamp is hit and rows left out, at several lengths."""
    d, ds = data
    monkeypatch.setattr(occupancy, "_CLIP_WHOLE", clip_whole)
    rng = np.random.default_rng(2)
    n = len(ds.cells)
    keep = rng.random((n, 3)) > 0.3
    l = np.where(keep, rng.normal(0, 2.0, (n, 3)), 0.0).astype(np.float32)
    fusion = _Fusion(ds)
    (r0, r1, *_), = fusion.worlds
    many = fusion.score_world(0, l[r0:r1], keep[r0:r1], [0.5, 1.5, 3.0])
    for c in range(3):
        (one,) = fusion.score_after(l[:, c], keep[:, c], [0.5, 1.5, 3.0])
        assert np.array_equal(np.array(many[c]), np.array(one), equal_nan=True)
    assert len({tuple(np.ravel(m)) for m in many}) == 3
    with pytest.raises(TypeError, match="float32"):
        fusion.score_world(0, l[r0:r1].astype(np.float64), keep[r0:r1], [3.0])


def test_data_out_of_scan_order_or_with_a_cell_twice_in_a_scan_is_refused(data):
    from dataclasses import replace

    _, ds = data
    back = np.arange(len(ds.cells))[::-1]
    with pytest.raises(TuneError, match="not in scan order"):
        _Fusion(replace(ds, scan_index=ds.scan_index[back], cells=ds.cells[back], labels=ds.labels[back]))
    cells = ds.cells.copy()
    cells[1] = cells[0]  # rows 0 and 1 are the first scan's
    assert ds.scan_index[0] == ds.scan_index[1]
    with pytest.raises(TuneError, match="lists a cell twice"):
        _Fusion(replace(ds, cells=cells))


def test_gains_choose_the_gains_searched_and_the_file_says_which(data, tmp_path, capsys):
    from irmap.learners_onnx.tune import GAINS

    d, ds = data
    prior = load_model(d / "m.onnx").class_prior
    low = (0.0125, 0.025)
    cands = candidates(prior, low)
    # the untuned default first, then every dead zone at each gain asked: as many as the default search per gain
    assert cands[0] == IsmParams() and {c.gain for c in cands[1:]} == set(low)
    assert len(cands) - 1 == (len(candidates(prior)) - 1) // len(GAINS) * len(low)
    best, rows = tune(d / "m.onnx", ds, gains=low)
    assert best.gain in low or best == IsmParams()
    assert {r["params"].gain for r in rows if r["params"] != IsmParams()} == set(low)  # only the gains asked
    assert _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--out", str(tmp_path / "g.onnx"),
                "--gains", "0.025", "0.0125", "0.025", "--quiet") == 0
    assert load_model(tmp_path / "g.onnx").ism == best  # the order and repeats of --gains do not matter
    ism = json.loads({p.key: p.value for p in onnx.load(tmp_path / "g.onnx").metadata_props}[ISM_KEY])
    assert ism["objective"].endswith("gains searched 0.0125, 0.025")
    # the default search says nothing of its gains (the shipped files' metadata stays as it was)
    assert _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--out", str(tmp_path / "d.onnx"),
                "--quiet") == 0
    ism = json.loads({p.key: p.value for p in onnx.load(tmp_path / "d.onnx").metadata_props}[ISM_KEY])
    assert "gains searched" not in ism["objective"]
    for bad in ("0", "1.5"):
        with pytest.raises(TuneError, match=r"--gains .*\(0, 1\]"):
            _run("--model", str(d / "m.onnx"), "--data", str(d / "tune.npz"), "--gains", "0.05", bad, "--quiet")


def test_tuning_data_driven_by_the_explorer_is_named_in_the_objective(data, tmp_path):
    """`irmap dataset --controller explore` records the controller; the tuned file's objective says whose drives
    chose its setting (the wanderer's, the default, unsaid: the shipped files' metadata stays as it was)."""
    from dataclasses import replace

    d, ds = data
    replace(ds, meta={**ds.meta, "controller": "explore"}).save(tmp_path / "explore.npz")
    for data_file, out in ((tmp_path / "explore.npz", "e.onnx"), (d / "tune.npz", "w.onnx")):
        assert _run("--model", str(d / "m.onnx"), "--data", str(data_file), "--out", str(tmp_path / out),
                    "--gains", "0.05", "--quiet") == 0
    said = [json.loads({p.key: p.value for p in onnx.load(tmp_path / f).metadata_props}[ISM_KEY])["objective"]
            for f in ("e.onnx", "w.onnx")]
    assert said[0].endswith("; drives of the explore controller") and "controller" not in said[1]
