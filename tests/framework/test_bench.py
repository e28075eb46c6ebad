"""``irmap bench``: benchmarks found through entry points, refused at load when they do not fit."""

from __future__ import annotations

import importlib
import json
from importlib.metadata import EntryPoint

import pytest

from irmap.framework import bench
from irmap.framework.cli import build_parser, main
from irmap.framework.errors import PluginError


def ep(name: str, value: str) -> EntryPoint:
    return EntryPoint(name=name, value=value, group=bench.GROUP)


def test_a_benchmark_that_does_not_fit_is_refused_at_load_naming_it():
    assert bench.load(ep("sim", "irmap.benchmarks.sim:BENCHMARK")) is importlib.import_module("irmap.benchmarks.sim").BENCHMARK
    with pytest.raises(PluginError, match=r"benchmark 'odd' \(irmap.framework.bench:GROUP\) is a str, not a"):
        bench.load(ep("odd", "irmap.framework.bench:GROUP"))
    with pytest.raises(PluginError, match=r"benchmark 'gone': cannot load no_such_module:X") as exc:
        bench.load(ep("gone", "no_such_module:X"))
    assert "ModuleNotFoundError" in str(exc.value)


def test_irmap_bench_lists_the_installed_benchmarks_and_skips_a_broken_one(monkeypatch, capsys):
    good = bench.known_benchmarks()
    assert {"sim", "learners", "grid"} <= set(good)
    monkeypatch.setattr(bench, "known_benchmarks", lambda: {**good, "broken": ep("broken", "no_such_module:X")})
    parser = build_parser()
    assert "irmap: benchmark 'broken': cannot load no_such_module:X" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["bench", "--help"])
    out = capsys.readouterr().out
    for name in ("sim", "learners", "grid"):
        assert f"\n    {name} " in out
    assert "broken" not in out
    assert parser.parse_args(["bench", "learners", "--duration", "3"]).duration == 3.0


def _fake(run) -> bench.Benchmark:
    return bench.Benchmark(help="a fake", description="A fake benchmark.", add_arguments=lambda p: None, run=run)


def test_json_prints_the_figures_and_text_the_lines_and_a_failed_check_exits_1(monkeypatch, capsys):
    """What `irmap bench NAME` prints of a benchmark's Results, and its exit status, whatever the benchmark."""
    outcome = {}

    def run(args):
        assert args.quiet is outcome["quiet"]
        return bench.Results({"rate": 2.5, "rows": [{"x": 1}], "none": float("nan")}, ["a table", "row 1"],
                             outcome.get("failure"))

    fake = _fake(run)
    monkeypatch.setattr(bench, "known_benchmarks", lambda: {"fake": ep("fake", "x:Y")})
    monkeypatch.setattr(bench, "load", lambda _ep: fake)
    outcome["quiet"] = False
    assert main(["bench", "fake"]) == 0
    assert capsys.readouterr().out == "a table\nrow 1\n"
    outcome["quiet"] = True
    assert main(["bench", "fake", "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out) == {"benchmark": "fake", "rate": 2.5, "rows": [{"x": 1}], "none": None}
    outcome["failure"] = "a check failed"
    assert main(["bench", "fake", "-q"]) == 1
    got = capsys.readouterr()
    assert got.out == "a table\nrow 1\n" and got.err == "error: bench fake: a check failed\n"


def test_bad_input_exits_2_with_the_reason_on_stderr_and_nothing_on_stdout(monkeypatch, capsys):
    def run(args):
        raise bench.BenchError("bench fake: --n must be > 0")

    monkeypatch.setattr(bench, "known_benchmarks", lambda: {"fake": ep("fake", "x:Y")})
    monkeypatch.setattr(bench, "load", lambda _ep: _fake(run))
    assert main(["bench", "fake", "--json"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and got.err == "error: bench fake: --n must be > 0\n"
    with pytest.raises(SystemExit) as exc:
        main(["bench", "fake", "--no-such-option"])
    assert exc.value.code == 2 and "unrecognized arguments: --no-such-option" in capsys.readouterr().err
    # a benchmark whose run returns something else is refused, naming it
    monkeypatch.setattr(bench, "load", lambda _ep: _fake(lambda args: 0))
    assert main(["bench", "fake"]) == 1
    assert "benchmark 'fake' does not fit framework.bench.Benchmark" in capsys.readouterr().err
