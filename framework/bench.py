"""``irmap bench NAME``: benchmarks found through the ``irmap.benchmarks`` entry points.

    irmap bench --help                 # the installed benchmarks
    irmap bench sim --duration 10      # one of them, with its own arguments
    irmap bench sim --json > sim.json  # its figures as JSON, for a script

A benchmark is a module attribute that the entry point names, an instance of
:class:`Benchmark`; the entry point's name is the ``NAME`` of ``irmap bench
NAME``. Its ``run`` measures and returns :class:`Results`: the figures as
JSON-ready data and the text made from them. This module prints one or the
other (``--json``), so every benchmark's JSON holds the figures its tables
show; ``--quiet`` turns its progress bars off. Errors go to stderr: a bad
argument is a :class:`BenchError` (exit 2, :class:`~framework.errors.ExitCode`),
a run whose own check fails (the grid lost a patch) prints its results and
exits 1. Like node kinds (``framework/plugins.py``), benchmarks reach the
framework only through their entry points, and one that does not fit the
contract is refused when it is loaded, naming the entry point and what it
lacks. A benchmark that fails to load is left out of ``irmap bench`` with a
message on stderr; the other benchmarks and commands still work.

What is asked of a benchmark: it measures ratios side by side in one run
(so that the load of a shared machine falls on all alike), and no test
asserts its times. :func:`pin_one_cpu` pins a benchmark's process to one CPU,
so its numbers are those of one core; :func:`progress_bar` shows how far a
long run is (on a terminal, without ``--quiet``).

A package adds one with, in its ``pyproject.toml``::

    [project.entry-points."irmap.benchmarks"]
    mine = "my_package.bench:BENCHMARK"
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from irmap.framework import progress
from irmap.framework.errors import ExitCode, IrmapError, PluginError

GROUP = "irmap.benchmarks"


class BenchError(IrmapError):
    """A benchmark cannot run as asked: a bad argument, a world or model that is not there (exit 2)."""


@dataclass(frozen=True)
class Results:
    """What one run of a benchmark measured."""

    #: every figure the text shows, unrounded, and the conditions of the run (world, seed, pinning), as JSON
    #: types (dicts, lists, str, int, float, bool, None; NaN is written as null): what ``--json`` prints
    figures: dict[str, Any]
    #: the text ``irmap bench NAME`` prints: a header, the tables, a legend; made from ``figures``
    lines: list[str]
    #: set when the run measured but a check of its own failed (the grid did not integrate every patch sent):
    #: the results are printed, then this on stderr, and the exit status is 1
    failure: str | None = None


@dataclass(frozen=True)
class Benchmark:
    """What one benchmark gives ``irmap bench``."""

    #: one line, shown in ``irmap bench --help``
    help: str
    #: the text ``irmap bench NAME --help`` starts with; paragraphs are
    #: separated by blank lines, and indented lines (examples) are kept as written
    description: str
    #: adds the benchmark's own arguments to its subparser (``--json`` and ``--quiet`` are added for it)
    add_arguments: Callable[[argparse.ArgumentParser], None]
    #: measures: ``run(args) -> Results``; a user's mistake raises an IrmapError (:class:`BenchError`)
    run: Callable[[argparse.Namespace], Results]


def _check(ep: EntryPoint, obj: object) -> Benchmark:
    where = f"benchmark {ep.name!r} ({ep.value})"
    if not isinstance(obj, Benchmark):
        raise PluginError(f"{where} is a {type(obj).__name__}, not a framework.bench.Benchmark",
                          ["point the entry point at a module attribute BENCHMARK = Benchmark(...)"])
    problems = [f"{f} is not callable" for f in ("add_arguments", "run") if not callable(getattr(obj, f))]
    problems += [f"{f} is not a non-empty string" for f in ("help", "description")
                 if not (isinstance(getattr(obj, f), str) and getattr(obj, f).strip())]
    if problems:
        raise PluginError(f"{where} does not fit framework.bench.Benchmark", problems)
    return obj


def load(ep: EntryPoint) -> Benchmark:
    """The benchmark an entry point names; :class:`PluginError` if it cannot be loaded or does not fit."""
    try:
        obj = ep.load()
    except Exception as exc:
        raise PluginError(f"benchmark {ep.name!r}: cannot load {ep.value}", [f"{type(exc).__name__}: {exc}"]) from None
    return _check(ep, obj)


def known_benchmarks() -> dict[str, EntryPoint]:
    """Entry-point name -> entry point, for every installed benchmark, by name."""
    return {ep.name: ep for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name)}


def pin_one_cpu() -> int | None:
    """Pin this process to one CPU of those it may use (the lowest); None where the OS cannot."""
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return cpu
    except (AttributeError, OSError):
        return None


def progress_bar(total: int, desc: str, unit: str, *, quiet: bool = False):
    """A tqdm bar on stderr, drawn on a terminal only and never with ``quiet`` (``irmap bench NAME --quiet``)."""
    return progress.bar(total=total, desc=desc, unit=unit, quiet=quiet)


def _runner(name: str, bench: Benchmark) -> Callable[[argparse.Namespace], int]:
    """``irmap bench NAME``: run the benchmark, print its text or its figures as JSON, and exit as it says."""
    from irmap.framework.metrics import json_text

    def run(args: argparse.Namespace) -> int:
        results = bench.run(args)
        if not isinstance(results, Results):
            raise PluginError(f"benchmark {name!r} does not fit framework.bench.Benchmark",
                              [f"its run returned a {type(results).__name__}, not a framework.bench.Results"],
                              exit_code=ExitCode.FAILURE)
        if args.json:
            print(json_text({"benchmark": name, **results.figures}))
        else:
            print("\n".join(results.lines))
        if results.failure:
            print(f"error: bench {name}: {results.failure}", file=sys.stderr)
            return ExitCode.FAILURE
        return ExitCode.OK

    return run


def _broken(name: str, exc: Exception) -> Callable[[argparse.Namespace], int]:
    def run(_args: argparse.Namespace) -> int:
        raise PluginError(f"benchmark {name!r} is broken: its arguments could not be declared", [str(exc)])

    return run


class _Formatter(argparse.HelpFormatter):
    """Fills each paragraph of a description, and keeps indented lines (examples) as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in textwrap.dedent(text).strip("\n").split("\n\n"):
            if para[:1].isspace():
                out.append(textwrap.indent(para, indent))
            else:
                out.append(textwrap.fill(" ".join(para.split()), width, initial_indent=indent,
                                         subsequent_indent=indent))
        return "\n\n".join(out)


def register(sub: argparse._SubParsersAction) -> None:
    """The ``bench`` command (an ``irmap.commands`` entry point): one subcommand per benchmark."""
    loaded: dict[str, Benchmark] = {}
    for name, ep in known_benchmarks().items():
        try:
            loaded[name] = load(ep)
        except PluginError as exc:  # one broken benchmark must not take the others down
            print(f"irmap: {exc}", file=sys.stderr)
    p = sub.add_parser(
        "bench", help="benchmarks: " + (", ".join(loaded) or "none installed"),
        description="Benchmarks: each prints its numbers and their ratios, measured side by side in one run. "
                    "`irmap bench NAME --help` says what NAME measures and how; benchmarks/README.md has the "
                    "results.",
        epilog=f"a package adds a benchmark with an entry point in the group {GROUP!r} naming a "
               "irmap.framework.bench.Benchmark", formatter_class=_Formatter)
    targets = p.add_subparsers(dest="target", metavar="NAME", required=True)
    for name, bench in loaded.items():
        s = targets.add_parser(name, help=bench.help, description=bench.description, formatter_class=_Formatter,
                               epilog="--json prints the figures as one JSON object (benchmarks/README.md says what "
                                      "each holds); exit status 0, 1 when a check of the run failed, 2 on bad input")
        s.add_argument("--json", action="store_true",
                       help="print the figures as one JSON object (the same figures as the tables, unrounded) "
                            "instead of the tables")
        s.add_argument("-q", "--quiet", action="store_true", help="no progress bar (results and errors still print)")
        try:
            bench.add_arguments(s)
        except Exception as exc:  # one broken benchmark must not take the others down
            print(f"irmap: benchmark {name!r} left out: its arguments could not be declared ({exc})",
                  file=sys.stderr)
            s.set_defaults(func=_broken(name, exc))
            continue
        s.set_defaults(func=_runner(name, bench))
