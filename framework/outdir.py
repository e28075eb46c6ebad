"""The output folder of ``irmap launch --out``: checked before anything starts.

A launch writes ``<out>/.run/`` (its nodes' run specs and heartbeats),
``<out>/metrics/`` and ``metrics.json``, ``<out>/logs/``, ``<out>/state/``,
and its nodes their own folders (``maps/``, ``models/``). Two live sessions
writing one folder would overwrite each other's run specs, and a restarted node
of one would read the other's; a folder that cannot be written fails the first
node that tries. So the folder is refused, with what to do, while nothing has
started: when it is a file or lies under one, when it cannot be created or
written, and when a live session on this machine (of any name, in the
registry of :mod:`framework.sessions`) writes there.

Checking touches nothing lasting: the probe of writability creates an empty
file (or folder) and removes it at once.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from irmap.framework.errors import LaunchError
from irmap.framework.statefile import STATE_DIR

#: What a launch and the shipped node kinds create directly under ``<out>``, and of which kind.
FOLDERS = (".run", "metrics", "logs", STATE_DIR, "maps", "models")
FILES = ("metrics.json",)

_HINT = "give another folder with --out DIR (the default is out/<session>)"


def _resolve(out: Path) -> Path:
    try:
        return Path(out).expanduser().resolve()
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop
        why = getattr(exc, "strerror", None) or exc
        raise LaunchError(f"--out {out}: cannot be resolved: {why}", [_HINT]) from None


def _live_user(out: Path, path: Path) -> None:
    from irmap.framework.sessions import running

    for entry in running():
        try:
            theirs = Path(entry.out_dir).resolve()
        except (OSError, RuntimeError):
            continue
        if theirs == path:
            raise LaunchError(
                f"--out {out}{'' if str(out) == str(path) else f' ({path})'}: session {entry.session!r} "
                f"(launcher pid {entry.pid}) is running and writes there",
                [_HINT + ", or stop that session first"],
            )


def _probe(folder: Path, make_dir: bool) -> None:
    """Create an empty file (or folder) in ``folder`` and remove it: raises OSError if that is not allowed."""
    if make_dir:
        os.rmdir(tempfile.mkdtemp(prefix=".irmap-probe-", dir=folder))
    else:
        fd, name = tempfile.mkstemp(prefix=".irmap-probe-", dir=folder)
        os.close(fd)
        os.unlink(name)


def check_out_dir(out: Path) -> Path:
    """``out`` resolved, if a launch can use it; else :class:`LaunchError` saying why and what to do."""
    path = _resolve(out)
    _live_user(out, path)
    if path.exists() and not path.is_dir():
        raise LaunchError(f"--out {out} is a file, not a folder", [_HINT])
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise LaunchError(f"--out {out}: {existing} is a file, so no folder can be made under it", [_HINT])
    if existing == path:
        for name in FOLDERS:
            if (path / name).exists() and not (path / name).is_dir():
                raise LaunchError(f"--out {out}: {path / name} is a file, but a launch writes a folder there",
                                  [f"remove or rename {path / name}, or " + _HINT])
        for name in FILES:
            if (path / name).is_dir():
                raise LaunchError(f"--out {out}: {path / name} is a folder, but a launch writes a file there",
                                  [f"remove or rename {path / name}, or " + _HINT])
    try:
        _probe(existing, make_dir=existing != path)
    except OSError as exc:
        what = "written" if existing == path else f"created (in {existing})"
        raise LaunchError(f"--out {out}: the folder cannot be {what}: {exc.strerror or exc}", [_HINT]) from None
    for name in FOLDERS if existing == path else ():
        if (path / name).is_dir():
            try:
                _probe(path / name, make_dir=False)
            except OSError as exc:
                raise LaunchError(f"--out {out}: {path / name} cannot be written: {exc.strerror or exc}",
                                  [f"remove {path / name}, or " + _HINT]) from None
    return path
