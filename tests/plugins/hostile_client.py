"""A hostile session member, written from docs/protocol.md alone: it imports zenoh, msgpack and numpy, not irmap.

    python hostile_client.py REGISTRY_ENTRY.json

It joins the session with the credentials of its registry entry (a buggy
or malicious node of the session: an outsider has none, tests/framework/
test_auth.py), waits for a scan, sends the corpus below on the ``classic``
stream and prints, as one JSON line, what it sent per expected refusal.
Before it leaves it waits for the grid's ``NodeStatus`` (protocol 5.6) to
count every payload it sent as rejected: a Zenoh session closed at once
may drop what its queues still hold, and the test would miss it.
"""

from __future__ import annotations

import json
import sys
import threading

import msgpack
import numpy as np
import zenoh

ENCODING = "application/msgpack;irmap.IsmPatch/1"


def array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def patch(session: str, seq: int, cells, resolution: float = 0.025) -> bytes:
    cells = np.asarray(cells, dtype="<i4").reshape(-1, 2)
    return msgpack.packb({"robot": "k3", "seq": seq, "learner": "classic", "model_hash": "hostile",
                          "resolution": resolution, "cells": array(cells),
                          "logodds": array(np.full(len(cells), 3.0, "<f4"))}, use_bin_type=True)


def main(entry_path: str) -> int:
    entry = json.loads(open(entry_path).read())
    session = entry["session"]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(entry["endpoints"]))
    # keep trying the router, as irmap's own clients do (framework/bus.py): on a loaded machine it may not
    # accept yet when the session's entry is written (a clean-clone run once failed to connect at once)
    conf.insert_json5("connect/timeout_ms", "10000")
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps(entry["auth"]["user"]))
    conf.insert_json5("transport/auth/usrpwd/password", json.dumps(entry["auth"]["password"]))
    seen, got = [], threading.Event()
    rejected, counted = [0], threading.Event()

    def on_scan(sample: zenoh.Sample) -> None:
        seen.append(msgpack.unpackb(sample.payload.to_bytes())["seq"])
        got.set()

    def on_status(sample: zenoh.Sample) -> None:
        rejected[0] = msgpack.unpackb(sample.payload.to_bytes())["rejected"]
        if rejected[0] >= expected[0]:
            counted.set()

    expected = [1 << 62]
    with zenoh.open(conf) as z:
        sub = z.declare_subscriber(f"irmap/{session}/k3/scan", on_scan)
        status = z.declare_subscriber(f"irmap/{session}/@status/grid", on_status)
        if not got.wait(60):
            print(json.dumps({"error": "no scan in 60 s"}))
            return 1
        cur = max(seen)
        pub = z.declare_publisher(f"irmap/{session}/k3/ism/classic", congestion_control=zenoh.CongestionControl.BLOCK)
        i32 = np.iinfo(np.int32)
        corpus = {
            "outside_extent": [patch(session, cur + 2, [[i32.min, i32.min], [i32.max, i32.max]]),
                               patch(session, cur + 2, [[1_000_000_000, 1_000_000_000]]),
                               patch(session, cur + 2, [[0, 0], [4999, 4999]])],  # a 5000 x 5000 extent
            "seq_ahead": [patch(session, cur + 300, [[10, 10]]), patch(session, 2**63 - 1, [[10, 10]])],
            "too_many_cells": [patch(session, cur + 2, np.zeros((20000, 2)))],
            "resolution": [patch(session, cur + 2, [[10, 10]], resolution=0.05)],
            "decode": [b"\xc1\xc1garbage",
                       msgpack.packb({"robot": "k3", "seq": cur + 2, "learner": "classic"})],  # fields missing
        }
        expected[0] = sum(len(p) for p in corpus.values())
        for payloads in corpus.values():
            for p in payloads:
                pub.put(p, encoding=ENCODING)
        if not counted.wait(30):
            print(json.dumps({"error": f"the grid counted {rejected[0]} of {expected[0]} rejected in 30 s"}))
            return 1
        pub.undeclare()
        sub.undeclare()
        status.undeclare()
    print(json.dumps({reason: len(p) for reason, p in corpus.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
