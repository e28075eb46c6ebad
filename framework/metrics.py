"""Session metrics: each node's ``metrics()`` merged into one ``metrics.json``.

The launcher merges what the nodes wrote; the keys are the nodes' own (see
docs/architecture.md, "Outputs"). ``scans_published`` and ``streams`` are the
two that the summary line knows, by convention between the simulator and grid
kinds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any


def deep_merge(into: dict, new: dict) -> dict:
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            deep_merge(into[k], v)
        else:
            into[k] = v
    return into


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
    for stream, m in sorted((metrics.get("streams") or {}).items()):
        s = f"{stream}: integrated {m.get('scans_integrated', '?')}, lost {m.get('scans_lost', '?')}"
        if m.get("fitness_all") is not None:
            occ = m.get("fitness_occupied")
            s += f", fitness all {m['fitness_all']:.4f} occupied " + (f"{occ:.4f}" if occ is not None else "n/a")
        if m.get("coverage") is not None:
            s += f", coverage {m['coverage']:.2f}"
        parts.append(s)
    return "; ".join(parts) or "no metrics"


def balance(merged: dict[str, Any]) -> None:
    """Make every stream's count add up: published = integrated + lost.

    The simulator counts what it published, the grid what it integrated; the
    difference is what was lost, whatever the grid could know of it (a grid
    stopped before the simulator's last scans reached it undercounts).
    """
    published = merged.get("scans_published")
    if not isinstance(published, int):
        return
    for m in (merged.get("streams") or {}).values():
        if isinstance(m.get("scans_integrated"), int):
            m["scans_lost"] = max(0, published - m["scans_integrated"])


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
