"""State that must survive its process: atomic files under ``<out>/state/<node>/``.

A node that may be SIGKILLed at any instant keeps what it cannot lose (the
grid's map, the model a learner serves, a stream cursor) in files written
here. :func:`write_atomic` writes a temporary file beside the target and
renames it over the target, so a reader sees the old content or the new one,
never half of either. No ``fsync``: the promise is about a process that dies,
not a machine that loses power (docs/reliability.md).

The launcher empties ``<out>/state/`` when a session starts, so a new run
never resumes an old one; a node restarted *within* a run finds what its
previous process wrote.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

#: the folder of every node's state inside a session's output folder
STATE_DIR = "state"


def node_state_dir(out_dir: Path, node: str) -> Path:
    """``<out>/state/<node>/``, created on demand."""
    d = Path(out_dir) / STATE_DIR / node
    d.mkdir(parents=True, exist_ok=True)
    return d


def write_atomic(path: Path, data: bytes | str) -> None:
    """Replace ``path`` with ``data`` in one rename (readers never see a partial file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    if isinstance(data, str):
        data = data.encode()
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_json(path: Path, value: Any) -> None:
    write_atomic(path, json.dumps(value, sort_keys=True, allow_nan=False))


def read_json(path: Path) -> Any | None:
    """The JSON in ``path``, or None when there is none (a file that does not parse counts as none)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
