"""Session metrics: each node's ``metrics()`` merged into one ``metrics.json``.

The launcher merges what the nodes wrote (``<out>/metrics/<node>.json``, one
part per node, made by :func:`node_part`). The kinds of this distribution
write their documented keys at the top level (docs/architecture.md,
"Outputs"); ``scans_published``, ``streams`` and ``grids`` are those the
summary line knows, by convention between the simulator and grid kinds. A
kind of any other package writes under ``nodes.<node>``, where nothing of
another node can collide with it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: what the framework writes under ``nodes.<node>``: the runner the node's counters, the launcher its exit codes
#: and restarts. A third-party node's metric of one of these names is left out, with a warning.
FRAMEWORK_NODE_KEYS = frozenset({"received", "rejected", "published", "dropped", "exit_codes", "restarts",
                                 "restart_reasons", "cpu_s"})
#: the distribution whose kinds write their (documented) metrics at the top level
OWN_DISTRIBUTION = "irmap"


def third_party_kind(kind: str) -> bool:
    """Whether the installed ``kind`` belongs to another distribution than irmap's: its metrics go under
    ``nodes.<node>``. Judged by the entry point's distribution, not the module's name: ``irmap`` is a
    namespace package, which another package may add modules to."""
    from importlib.metadata import entry_points

    from irmap.framework.plugins import GROUP

    found = [ep for ep in entry_points(group=GROUP) if ep.name == kind]
    dist = found[-1].dist if found else None  # the one the registry loads (plugins.known_kinds keeps the last)
    return dist is None or dist.name.replace("_", "-").lower() != OWN_DISTRIBUTION


def deep_merge(into: dict, new: dict) -> dict:
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            deep_merge(into[k], v)
        else:
            into[k] = v
    return into


def node_part(name: str, counts: dict[str, Any], metrics: dict[str, Any], *, namespaced: bool,
              warn: Callable[[str], None] = lambda line: None) -> dict[str, Any]:
    """One node's part of ``metrics.json``: its counters (``counts``, :meth:`Counters.snapshot`) under
    ``nodes.<name>``, and its ``metrics()``: at the top level for this distribution's kinds (``namespaced``
    false), under ``nodes.<name>`` for any other's, less the keys the framework writes there."""
    part: dict[str, Any] = {"nodes": {name: {"rejected": counts["rejected_by"], "received": counts["received"],
                                             "published": counts["published"], "dropped": counts["dropped"]}}}
    if not namespaced:
        return deep_merge(part, metrics)
    taken = sorted(FRAMEWORK_NODE_KEYS & set(metrics))
    if taken:
        warn(f"metrics {', '.join(taken)} of {name} left out: under nodes.{name} these names are the framework's "
             f"(the node's counters, exit codes and restarts); rename them")
    deep_merge(part["nodes"][name], {k: v for k, v in metrics.items() if k not in FRAMEWORK_NODE_KEYS})
    return part


def _finite(value: Any) -> Any:
    """NaN and inf become null: metrics.json must be valid JSON (RFC 8259 has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value


def json_text(data: Any) -> str:
    return json.dumps(_finite(data), indent=2, sort_keys=True, allow_nan=False)


def summary_line(metrics: dict[str, Any]) -> str:
    parts = [f"scans published {metrics['scans_published']}"] if "scans_published" in metrics else []
    robots = (metrics.get("sim") or {}).get("robots")
    if parts and isinstance(robots, list) and len(robots) > 1:
        parts[0] += f" by each of {len(robots)} robots"
    for stream, m in sorted((metrics.get("streams") or {}).items()):
        s = f"{stream}: integrated {m.get('scans_integrated', '?')}, lost {m.get('scans_lost', '?')}"
        if m.get("fitness_all") is not None:
            occ = m.get("fitness_occupied")
            s += f", fitness all {m['fitness_all']:.4f} occupied " + (f"{occ:.4f}" if occ is not None else "n/a")
        if m.get("coverage") is not None:
            s += f", coverage {m['coverage']:.2f}"
        parts.append(s)
    for stage, m in sorted((metrics.get("stages") or {}).items()):  # a map stage: scores, no scans
        if m.get("fitness_all") is not None:
            occ = m.get("fitness_occupied")
            parts.append(f"{stage} (map stage): fitness all {m['fitness_all']:.4f} occupied "
                         + (f"{occ:.4f}" if occ is not None else "n/a"))
    for grid, g in sorted((metrics.get("grids") or {}).items()):
        for learner, n in sorted((g.get("refused_streams") or {}).items()):
            parts.append(f"{learner}: refused by {grid}, not in its learners ({n} patches dropped)")
    return "; ".join(parts) or "no metrics"


def balance(merged: dict[str, Any]) -> None:
    """Make every stream's count add up: published = integrated + lost.

    The simulator counts what it published, the grid what it integrated; the
    difference is what was lost, whatever the grid could know of it (a grid
    stopped before the simulator's last scans reached it undercounts).
    ``scans_published`` is each robot's count (robots step together); a
    stream that fuses several robots (``robots``) expects it of each.
    """
    published = merged.get("scans_published")
    if not isinstance(published, int):
        return
    for m in (merged.get("streams") or {}).values():
        if isinstance(m.get("scans_integrated"), int):
            robots = m.get("robots") if isinstance(m.get("robots"), dict) else {}
            for r in robots.values():
                if isinstance(r, dict) and isinstance(r.get("scans_integrated"), int):
                    r["scans_lost"] = max(0, published - r["scans_integrated"])
            m["scans_lost"] = max(0, published * max(1, len(robots)) - m["scans_integrated"])


def merge_metrics(out_dir: Path, session: str, nodes: dict[str, Any] | None = None,
                  warn: Callable[[str], None] = lambda line: None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Merge ``<out>/metrics/*.json`` (each node's part) into ``<out>/metrics.json`` and return it.

    Used by the launcher at the end of a session, and by whoever finds the
    registry entry of a launcher that was killed (framework.sessions): the
    nodes still write their parts as they stop.
    """
    out_dir = Path(out_dir)
    merged: dict[str, Any] = {"session": session}
    for f in sorted((out_dir / "metrics").glob("*.json")):
        try:
            deep_merge(merged, json.loads(f.read_text()))
        except (OSError, ValueError) as exc:
            warn(f"cannot read {f}: {exc}")
    deep_merge(merged.setdefault("nodes", {}), nodes or {})
    deep_merge(merged, extra or {})
    balance(merged)
    from irmap.framework.statefile import write_atomic

    write_atomic(out_dir / "metrics.json", json_text(merged))
    return merged
