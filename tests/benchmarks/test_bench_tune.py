"""``irmap bench tune``: a tiny run of both paths; their scores agree bit for bit (times are never asserted)."""

from __future__ import annotations

import json
import re

import numpy as np

from irmap.benchmarks import tune as bench_tune
from irmap.framework.cli import main
from irmap.framework.mapping.robot import STEP_S

SMALL = ["--duration", "3", "--candidates", "12", "--no-pin"]


def test_json_both_paths_score_the_same_candidates_the_same_and_the_ratio_is_theirs(capsys):
    assert main(["bench", "tune", *SMALL, "--json"]) == 0
    f = json.loads(capsys.readouterr().out)
    assert (f["benchmark"], f["world"], f["model"], f["seed"]) == ("tune", "train_square", "dt_plus", 0)
    assert f["scans"] == round(3 / STEP_S) and f["rows"] > f["scans"] and f["pinned_cpu"] is None
    assert f["candidates"] == 12 and f["candidates_in_search"] > 12 and f["lengths_s"] == [1.0, 2.0, 3.0]
    c = f["check"]
    assert c["identical"] is True and c["mismatch"] is None
    assert c["scored"] == {"one at a time": [12] * 3, "fused": [12] * 3}
    assert c["scores"] == 12 * 1 * 3 * 2  # candidates x worlds x lengths x (all, occupied)
    assert f["fused_chunks"] == [{"world": 0, "rows": f["rows"], "chunk": 12, "passes": 1}]
    paths = f["paths"]
    assert set(paths) == {"one at a time", "fused"}  # JSON keys are sorted
    for name, p in paths.items():
        walls = [r["wall_s"] for r in p["runs"]]
        assert [r["round"] for r in p["runs"]] == [0, 1, 2], name
        assert all(w > 0 for w in walls) and p["median_s"] == float(np.median(walls)), name
        assert p["candidates_per_s"] == 12 / p["median_s"], name
    assert f["ratio"] == paths["one at a time"]["median_s"] / paths["fused"]["median_s"]


def test_the_table_shows_both_paths_and_the_check(capsys):
    assert main(["bench", "tune", *SMALL, "--rounds", "1", "--lengths", "3", "1.5", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "12 of the search's" in out and "maps scored after 1.5, 3 s; 1 rounds" in out, out
    for name in ("one at a time", "fused"):
        assert re.search(rf"^{name} +\d+\.\d{{3}} +\d+\.\d{{3}} +\d+\.\d\d +\d+\.\d{{3}}$", out, re.M), out
    assert re.search(r"^one at a time / fused: \d+\.\d\dx", out, re.M), out
    assert "check: every run gave the same 48 scores (12 candidates x 1 world x 2 lengths" in out, out


def test_scores_that_differ_fail_the_run_after_printing_it(capsys, monkeypatch):
    real = bench_tune.fused

    def off_by_one_ulp(*args):
        per = real(*args)
        all_, occ = per[3][0][1]
        per[3][0][1] = (float(np.nextafter(all_, np.inf)), occ)  # candidate 3, world 0, the second length
        return per

    monkeypatch.setattr(bench_tune, "fused", off_by_one_ulp)
    assert main(["bench", "tune", *SMALL, "--rounds", "1", "--json"]) == 1
    got = capsys.readouterr()
    f = json.loads(got.out)
    m = f["check"]["mismatch"]
    assert f["check"]["identical"] is False and m["differ"] == 1 and m["path"] == "fused"
    assert (m["first"]["candidate"], m["first"]["length_s"], m["first"]["score"]) == (3, 2.0, "all")
    assert "error: bench tune: the fused run of round 0 differs from one at a time in 1 scores" in got.err


def test_nan_equals_nan_and_nothing_else_is_let_through():
    a = np.array([np.nan, 0.5, 0.0, 1.0])
    assert not bench_tune.differences(a, a.copy()).any()
    b = np.array([np.nan, np.nextafter(0.5, 1.0), -0.0, 1.0])
    assert bench_tune.differences(a, b).tolist() == [False, True, True, False]


def test_bad_input_exits_2_and_measures_nothing(capsys):
    for bad in (["--duration", "0"], ["--model", "no_such_model"], ["--candidates", "0"],
                ["--candidates", "100000"], ["--duration", "3", "--lengths", "4"], ["--world", "no_such_world"]):
        assert main(["bench", "tune", "--no-pin", *bad]) == 2, bad
        got = capsys.readouterr()
        assert got.out == "" and "bench" in got.err, (bad, got.err)
