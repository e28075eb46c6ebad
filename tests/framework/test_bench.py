"""``irmap bench``: benchmarks found through entry points, refused at load when they do not fit."""

from __future__ import annotations

import importlib
from importlib.metadata import EntryPoint

import pytest

from irmap.framework import bench
from irmap.framework.cli import build_parser
from irmap.framework.errors import PluginError


def ep(name: str, value: str) -> EntryPoint:
    return EntryPoint(name=name, value=value, group=bench.GROUP)


def test_a_benchmark_that_does_not_fit_is_refused_at_load_naming_it():
    assert bench.load(ep("sim", "irmap.sim_pybullet.bench:BENCHMARK")) is importlib.import_module("irmap.sim_pybullet.bench").BENCHMARK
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
