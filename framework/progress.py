"""What a command shows while it works: progress bars on a terminal only, nothing with ``--quiet``.

A command prints its results on stdout and its errors on stderr, always.
What only says how far it is or what it is doing goes to stderr, and

- a progress bar is drawn only when stderr is a terminal: a pipe or a file
  (``irmap dataset ... 2> log``, a CI job) never gets tqdm's ``\\r`` frames;
- ``--quiet``, which every subcommand accepts (:func:`add_quiet`, called by
  the CLI once every command is registered), turns bars and informational
  lines off.

A command passes ``args.quiet`` to :func:`bar`, :func:`enabled` or
:func:`info`; a function that takes ``progress: bool`` is given
``enabled(args.quiet)``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Iterable, Iterator

QUIET_HELP = "no progress bar and no informational lines (results and errors still print)"


def _on_terminal(stream) -> bool:
    try:
        return stream is not None and stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def enabled(quiet: bool = False) -> bool:
    """Whether to draw a progress bar: not ``quiet``, and stderr is a terminal."""
    return not quiet and _on_terminal(sys.stderr)


def bar(iterable: Iterable | None = None, *, quiet: bool = False, **kwargs):
    """A tqdm bar on stderr, drawn only when :func:`enabled` (else a disabled bar, whose updates draw nothing)."""
    from tqdm import tqdm

    kwargs.setdefault("leave", False)
    return tqdm(iterable, file=sys.stderr, disable=not enabled(quiet), **kwargs)


def info(line: str, *, quiet: bool = False) -> None:
    """An informational line on stderr, unless ``quiet``."""
    if not quiet:
        print(line, file=sys.stderr, flush=True)


@contextlib.contextmanager
def stdout_elsewhere(quiet: bool = False) -> Iterator[None]:
    """Send what is written to stdout meanwhile to stderr (to nowhere when ``quiet``).

    At the file-descriptor level, so that it holds for whatever keeps its own
    reference to ``sys.stdout`` (the launcher's log lines): a command whose
    result is on stdout (``irmap evaluate``'s table or JSON) keeps stdout for
    it while the session it runs logs.
    """
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (captured in a test): Python-level only
        with contextlib.ExitStack() as stack:
            sink = stack.enter_context(open(os.devnull, "w")) if quiet else sys.stderr
            stack.enter_context(contextlib.redirect_stdout(sink))
            yield
        return
    target = os.open(os.devnull, os.O_WRONLY) if quiet else os.dup(sys.stderr.fileno())
    saved = os.dup(fd)
    os.dup2(target, fd)
    os.close(target)
    try:
        yield
    finally:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        os.dup2(saved, fd)
        os.close(saved)


def subcommand_parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """The parser of every command that runs under ``parser`` (``map get``, not ``map``), each once."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    seen: set[int] = set()
    for action in subs:
        for child in action.choices.values():
            if id(child) in seen:  # an alias names the same parser twice
                continue
            seen.add(id(child))
            if any(isinstance(a, argparse._SubParsersAction) for a in child._actions):
                yield from subcommand_parsers(child)
            else:
                yield child


def add_quiet(parser: argparse.ArgumentParser) -> None:
    """Give every subcommand under ``parser`` a ``-q/--quiet`` flag (``args.quiet``), unless it has its own."""
    for leaf in subcommand_parsers(parser):
        if "--quiet" not in leaf._option_string_actions:
            flags = ["--quiet"] if "-q" in leaf._option_string_actions else ["-q", "--quiet"]
            leaf.add_argument(*flags, action="store_true", help=QUIET_HELP)
