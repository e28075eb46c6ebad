"""Key expressions as irmap uses them (docs/protocol.md, section 2): Zenoh 1.x's rules, for a bus that is not Zenoh.

A key expression is chunks joined by ``/``. ``*`` matches exactly one chunk,
``**`` any number of chunks (none included), ``$*`` inside a chunk any run of
characters within it; a chunk that starts with ``@`` is *verbatim*: it
matches only the same chunk, and no wildcard matches it. Zenoh implements
these rules for itself; the ZeroMQ transport (framework/bus_zmq.py) uses this
module, and a test checks it against ``zenoh.KeyExpr.intersects``.
"""

from __future__ import annotations

import re
from functools import lru_cache

WILD_CHARS = ("*", "$")


def chunks(key: str) -> tuple[str, ...]:
    return tuple(key.split("/"))


def literal_prefix(key: str) -> str:
    """The longest leading part of ``key`` that every key it matches starts with (a ZeroMQ SUB prefix)."""
    out = []
    for c in chunks(key):
        if any(w in c for w in WILD_CHARS):
            # ``a/**`` matches ``a`` itself: no separator after it; ``a/*`` needs one more chunk
            return "/".join(out) + ("" if c == "**" or not out else "/")
        out.append(c)
    return "/".join(out)


@lru_cache(maxsize=4096)
def _chunk_regex(chunk: str) -> re.Pattern:
    return re.compile("".join(".*" if p == "$*" else re.escape(p) for p in re.split(r"(\$\*)", chunk)) + r"\Z")


def _chunks_intersect(a: str, b: str) -> bool:
    if a == b:
        return True
    if a.startswith("@") or b.startswith("@"):
        return False
    if a == "*" or b == "*":
        return True
    wa, wb = "$*" in a, "$*" in b
    if wa and not wb:
        return _chunk_regex(a).match(b) is not None
    if wb and not wa:
        return _chunk_regex(b).match(a) is not None
    if wa and wb:  # both sub-chunk patterns: their literal heads and tails must be compatible
        ha, hb = a.split("$*")[0], b.split("$*")[0]
        ta, tb = a.split("$*")[-1], b.split("$*")[-1]
        return (ha.startswith(hb) or hb.startswith(ha)) and (ta.endswith(tb) or tb.endswith(ta))
    return False


@lru_cache(maxsize=65536)
def intersects(a: str, b: str) -> bool:
    """Whether some concrete key matches both ``a`` and ``b`` (a subscription and a publication, a queryable
    and a query, a liveliness pattern and a token)."""
    ca, cb = chunks(a), chunks(b)

    @lru_cache(maxsize=None)
    def go(i: int, j: int) -> bool:
        if i == len(ca) and j == len(cb):
            return True
        if i < len(ca) and ca[i] == "**":
            # ** matches nothing, or one more (non-verbatim) chunk of the other side
            return go(i + 1, j) or (j < len(cb) and not cb[j].startswith("@") and go(i, j + 1))
        if j < len(cb) and cb[j] == "**":
            return go(i, j + 1) or (i < len(ca) and not ca[i].startswith("@") and go(i + 1, j))
        if i == len(ca) or j == len(cb):
            return False
        return _chunks_intersect(ca[i], cb[j]) and go(i + 1, j + 1)

    return go(0, 0)
