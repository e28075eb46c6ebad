"""Where a scan's time goes: wall-clock stamps of sampled seqs along its path, and the bus's share of it.

With ``IRMAP_TRACE_EVERY=N`` in a session's environment (``irmap bench
session`` sets it), every node stamps each ``N``-th seq of the numbered
streams it publishes (``Scan``, ``IsmPatch``: when it handed the message to
the bus) and handles (when the bus thread received it, when the node thread
began and ended its handler), and writes them to ``<out>/trace/<node>.json``
as it stops. The stamps are ``time.time()``: every process of one machine,
and every network namespace of it, reads the same clock.

:func:`scan_path` joins them per learner stream: a scan's path is from the
simulator's publish to the end of the grid's handler for its patch;
*compute* is the learner's handler (decode of nothing more: features,
inference, encode) plus the grid's; the rest (transport, decode, the hand-off
between threads, waiting in a queue) is the *bus share*,
``(end-to-end - compute) / end-to-end``. Off by default: it costs a dict
entry per sampled message.
"""

from __future__ import annotations

import json
import os
import statistics
import threading
import time
from pathlib import Path
from typing import Any

#: the environment variable that turns tracing on: stamp every N-th seq
TRACE_ENV = "IRMAP_TRACE_EVERY"


def trace_every() -> int:
    """N of ``IRMAP_TRACE_EVERY`` (0: off)."""
    try:
        return max(0, int(os.environ.get(TRACE_ENV, "0") or 0))
    except ValueError:
        return 0


class Tracer:
    """One node's stamps (thread-safe: bus threads stamp receipts, the node thread the rest)."""

    def __init__(self, every: int):
        self.every = every
        self._lock = threading.Lock()
        self.published: dict[str, dict[int, float]] = {}
        self.received: dict[str, dict[int, list[float]]] = {}

    def wants(self, seq: int) -> bool:
        return self.every > 0 and seq % self.every == 0

    def on_publish(self, stream: str, seq: int) -> None:
        with self._lock:
            self.published.setdefault(stream, {}).setdefault(seq, time.time())

    def on_receive(self, stream: str, seq: int) -> None:
        with self._lock:
            self.received.setdefault(stream, {}).setdefault(seq, [time.time(), 0.0, 0.0])

    def on_handled(self, stream: str, seq: int, start: float, end: float) -> None:
        with self._lock:
            stamp = self.received.get(stream, {}).get(seq)
            if stamp is not None and not stamp[1]:
                stamp[1], stamp[2] = start, end

    def dump(self, path: Path) -> None:
        with self._lock:
            data = {"published": {k: {str(s): t for s, t in v.items()} for k, v in self.published.items()},
                    "received": {k: {str(s): t for s, t in v.items() if t[1]} for k, v in self.received.items()}}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(data))


def load(*out_dirs: Path) -> dict[str, dict[str, Any]]:
    """node -> its stamps, from ``<out>/trace/*.json`` of each output folder (one per host of a session)."""
    found = {}
    for f in sorted(f for d in out_dirs for f in (Path(d) / "trace").glob("*.json")):
        raw = json.loads(f.read_text())
        found[f.stem] = {"published": {k: {int(s): t for s, t in v.items()} for k, v in raw["published"].items()},
                         "received": {k: {int(s): t for s, t in v.items()} for k, v in raw["received"].items()}}
    return found


def _median(values: list[float]) -> float | None:
    return round(statistics.median(values) * 1e3, 4) if values else None


def scan_path(*out_dirs: Path) -> dict[str, Any]:
    """Per learner stream, over the sampled scans every node of the path stamped: the medians (ms) of
    end-to-end, compute and each hop, and the bus share (sums over those scans, not a ratio of medians)."""
    nodes = load(*out_dirs)
    scan_pub = {}  # scan stream -> seq -> when the simulator published it
    patch_pub = {}  # patch stream -> (learner node, seq -> published)
    for node, t in nodes.items():
        for stream, stamps in t["published"].items():
            if "/ism/" in stream:
                patch_pub[stream] = (node, stamps)
            elif stream.endswith("/scan"):
                scan_pub[stream] = stamps
    out: dict[str, Any] = {}
    for patch_stream, (learner, published) in sorted(patch_pub.items()):
        robot = patch_stream.split("/ism/")[0]
        scans = scan_pub.get(f"{robot}/scan", {})
        handled = nodes[learner]["received"].get(f"{robot}/scan", {})
        grids = [(n, t["received"][patch_stream]) for n, t in nodes.items() if patch_stream in t["received"]
                 and n != learner and not any(k.endswith("/scan") for k in t["published"])]
        for grid, integrated in grids:
            rows = []
            for seq, sent in scans.items():
                if seq in handled and seq in integrated and seq in published:
                    lr, l0, l1 = handled[seq]
                    gr, g0, g1 = integrated[seq]
                    rows.append({"e2e": g1 - sent, "compute": (l1 - l0) + (g1 - g0),
                                 "scan_hop": lr - sent, "learner_queue": l0 - lr, "learner": l1 - l0,
                                 "patch_hop": gr - published[seq], "grid_queue": g0 - gr, "grid": g1 - g0})
            if not rows:
                continue
            e2e, compute = sum(r["e2e"] for r in rows), sum(r["compute"] for r in rows)
            out[f"{patch_stream} -> {grid}"] = {
                "scans": len(rows),
                "bus_share": round((e2e - compute) / e2e, 4) if e2e > 0 else None,
                "median_ms": {k: _median([r[k] for r in rows]) for k in rows[0]},
            }
    return out


def weighted_share(paths: dict[str, Any]) -> float | None:
    """The bus share over every stream of a :func:`scan_path` result, weighted by their scans; None without."""
    shares = [(p["bus_share"], p["scans"]) for p in paths.values() if p["bus_share"] is not None]
    n = sum(k for _, k in shares)
    return sum(s * k for s, k in shares) / n if n else None


def bus_share(*out_dirs: Path) -> float | None:
    """:func:`weighted_share` of the stamps in ``out_dirs``, to four decimals."""
    share = weighted_share(scan_path(*out_dirs))
    return round(share, 4) if share is not None else None
