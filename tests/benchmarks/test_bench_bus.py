"""``irmap bench bus``: Zenoh, ZeroMQ with PLAIN and ZeroMQ with CURVE side by side; a tiny run's counts and its
figures' consistency are checked, never a time (the text is made from the JSON)."""

from __future__ import annotations

import copy
import json

from irmap.benchmarks import bus
from irmap.framework.cli import main

ARGS = ["bench", "bus", "--messages", "60", "--pings", "8", "--queries", "6", "--no-pin", "--json", "-q"]
COLUMNS = ["zenoh", "zeromq", "zeromq+curve"]
RATIOS = ["zeromq/zenoh", "zeromq+curve/zenoh", "zeromq+curve/zeromq"]


def run(capsys, *extra: str) -> dict:
    assert main([*ARGS, *extra]) == 0
    got = capsys.readouterr()
    return json.loads(got.out)


def check_counts(f: dict) -> None:
    """Every message, ping and query sent was delivered, on all three columns, and the counts are the run's."""
    w, r = bus.WARMUP, f["repeats"]
    want = {"messages": len(bus.SIZES) * (w["messages"] + r * f["messages"]),
            "pings": len(bus.SIZES) * (w["pings"] + r * f["pings"]), "queries": w["queries"] + r * f["queries"]}
    setup = {"zenoh": ("zenoh", False, "usrpwd"), "zeromq": ("zeromq", False, "PLAIN"),
             "zeromq+curve": ("zeromq", True, "CURVE")}
    assert set(f["results"]) == set(COLUMNS)
    for t in COLUMNS:
        res = f["results"][t]
        c = res["check"]
        assert c["sent"] == c["delivered"] == want and c["out_of_order"] == 0 and c["first_out_of_order"] is None, t
        assert (res["transport"], res["encrypt"], res["credentials"]) == setup[t]
        for s in bus.SIZES:
            runs = res["throughput"][s]["runs"]
            assert len(runs) == r and all(x["messages"] == x["delivered"] == f["messages"] for x in runs)
            assert all(x["out_of_order"] == 0 and x["msgs_per_s"] == x["messages"] / x["wall_s"] > 0 for x in runs)
            rates = sorted(x["msgs_per_s"] for x in runs)
            assert res["throughput"][s]["msgs_per_s"] == (rates[r // 2] if r % 2 else (rates[0] + rates[1]) / 2)
            assert res["throughput"][s]["mb_per_s"] == res["throughput"][s]["msgs_per_s"] * f["sizes"][s]["bytes"] / 1e6
            rt = res["round_trip"][s]
            assert rt["samples"] == r * f["pings"] and 0 < rt["median_us"] <= rt["p99_us"]
        q = res["query"]
        assert q["samples"] == r * f["queries"] and 0 < q["median_us"] <= q["p99_us"]


def check_rows_and_text(f: dict) -> None:
    """Each row holds the three columns' figures and their ratios; the text shows the columns and the first two
    ratios, and its sentences are made from the ratios."""
    res = f["results"]
    by = {row["row"]: row for row in f["rows"]}
    for t in COLUMNS:
        for s in bus.SIZES:
            assert by[f"throughput_{s}"][t] == res[t]["throughput"][s]["msgs_per_s"]
            for q in ("median", "p99"):
                assert by[f"round_trip_{s}_{q}"][t] == res[t]["round_trip"][s][f"{q}_us"]
        assert (by["query_median"][t], by["query_p99"][t]) == (res[t]["query"]["median_us"], res[t]["query"]["p99_us"])
    for row in f["rows"]:
        assert sorted(row["ratios"]) == sorted(RATIOS), row  # --json sorts keys
        for name, x in row["ratios"].items():
            num, den = name.split("/")
            assert x == (row[num] / row[den] if row[num] is not None else None), row
    text = "\n".join(bus.table(f))
    header = next(line for line in text.splitlines() if line.strip().startswith("zenoh"))
    assert header.split() == [*COLUMNS, "zeromq/zenoh", "zeromq+curve/zenoh"]
    lines = {line.split("  ")[0]: line for line in text.splitlines()}
    for row in f["rows"]:
        line = lines[row["label"]]
        ratios = [row["ratios"][q] for q in RATIOS[:2]]
        assert line.split()[-5:] == [*(bus._cell(row[t], row["unit"]) for t in COLUMNS),
                                     *("-" if x is None else f"{x:.2f}" for x in ratios)], line
    for t in COLUMNS:
        c = res[t]["check"]
        assert (f"\n{t}: delivered {c['delivered']['messages']} of {c['sent']['messages']} messages, "
                f"{c['delivered']['pings']} of {c['sent']['pings']} pings, {c['delivered']['queries']} of "
                f"{c['sent']['queries']} queries (warm-up included), 0 out of order") in text
    assert f["summary"] and all(sentence in text for sentence in f["summary"])
    plain, curve = f["summary"][0], f["summary"][1]  # made from the numbers

    def x(row: str, ratio: str) -> str:
        return f"{by[row]['ratios'][ratio]:.2f}x"

    assert (f"zeromq (PLAIN) delivers {x('throughput_scan', 'zeromq/zenoh')} zenoh's messages per second at a "
            f"scan's size and {x('throughput_patch', 'zeromq/zenoh')} at a patch's") in plain
    assert (f"{x('round_trip_scan_median', 'zeromq/zenoh')} zenoh's time for a scan, "
            f"{x('round_trip_patch_median', 'zeromq/zenoh')} for a patch and "
            f"{x('query_median', 'zeromq/zenoh')} for a query.") in plain
    assert plain.startswith("On the bus alone ") and ("zenoh is faster" in plain or "zeromq is faster" in plain
                                                       or "neither transport leads" in plain)
    c, z = "zeromq+curve/zeromq", "zeromq+curve/zenoh"
    assert curve.startswith("What CURVE costs over PLAIN: ") and ("PLAIN is faster" in curve or "CURVE is faster"
                                                                   in curve or "neither mechanism leads" in curve)
    assert (f"zeromq+curve delivers {x('throughput_scan', c)} PLAIN's messages per second at a scan's size and "
            f"{x('throughput_patch', c)} at a patch's, and its round trips take {x('round_trip_scan_median', c)} "
            f"PLAIN's time for a scan, {x('round_trip_patch_median', c)} for a patch and {x('query_median', c)} for "
            f"a query (against zenoh: {x('throughput_scan', z)} and {x('throughput_patch', z)} the messages per "
            f"second, {x('round_trip_scan_median', z)}, {x('round_trip_patch_median', z)} and "
            f"{x('query_median', z)} the round trips).") in curve


def test_three_columns_and_the_demo_deliver_everything_and_the_table_is_their_figures(capsys):
    # one run for the whole contract (the suite's time): the bus, and the demo on zenoh and zeromq
    f = run(capsys, "--repeats", "1", "--session-duration", "0.2")
    assert (f["benchmark"], f["columns"], f["reference"], f["ratios"], f["repeats"], f["messages"], f["pings"],
            f["queries"]) == ("bus", COLUMNS, "zenoh", RATIOS, 1, 60, 8, 6)
    assert f["pinned_cpu"] is None and f["peer_cpu"] is None
    assert f["session_columns"] == ["zenoh", "zeromq"]
    assert [row["row"] for row in f["rows"]][:len(bus.ROWS)] == [rid for rid, *_ in bus.ROWS]
    # the payloads are real encoded messages: a scan's and a learner's patch
    sizes = bus.payloads()
    assert {s: f["sizes"][s]["bytes"] for s in bus.SIZES} == {s: len(sizes[s]["body"]) for s in bus.SIZES}
    assert f["sizes"]["scan"]["encoding"].endswith("irmap.Scan/2")
    assert f["sizes"]["patch"]["encoding"].endswith("irmap.IsmPatch/1") and f["sizes"]["patch"]["cells"] > 100
    assert f["sizes"]["patch"]["bytes"] > 10 * f["sizes"]["scan"]["bytes"]
    check_counts(f)
    check_rows_and_text(f)
    assert len(f["summary"]) == 3 and bus.failure(f) is None
    # a check that fails on any column is named; a measure without a figure gives no comparison, not a crash
    bad = copy.deepcopy(f)
    bad["results"]["zeromq+curve"]["check"]["delivered"]["messages"] -= 3
    bad["results"]["zenoh"]["check"].update(out_of_order=1, first_out_of_order=[5, 7])
    assert bus.failure(bad) == ("zenoh delivered 1 message(s) out of order (first: expected 5, got 7); zeromq+curve "
                                f"lost 3 of {f['results']['zeromq+curve']['check']['sent']['messages']} messages")
    rows = copy.deepcopy(f["rows"])
    rows[0]["zeromq+curve"] = None
    rows[0]["ratios"].update({"zeromq+curve/zenoh": None, "zeromq+curve/zeromq": None})
    got = bus.sentences(rows)
    assert got[0] == f["summary"][0] and got[1].endswith("no comparison of CURVE with PLAIN.")
    # the demo: on zenoh and on zeromq (PLAIN: a session on loopback) only
    assert f["session"] == {"manifest": "demo", "world": "demo", "seed": 1, "duration_s": 0.2}
    for t in ("zenoh", "zeromq"):
        sess = f["results"][t]["session"]
        (one,) = sess["runs"]
        assert one["transport"] == t and one["encrypted"] is False  # on loopback a zeromq session is PLAIN
        assert one["scans"] == round(0.2 / 0.016) and one["speed"] > 0
        assert sess["speed"] == one["speed"] == one["simulated_s"] / one["run_wall_s"]
    assert f["results"]["zeromq+curve"]["session"] is None
    by = {row["row"]: row for row in f["rows"]}
    assert [r for r, *_ in bus.SESSION_ROWS] == [row["row"] for row in f["rows"][len(bus.ROWS):]]
    for rid, *_ in bus.SESSION_ROWS:
        assert by[rid]["zeromq+curve"] is None and by[rid]["ratios"]["zeromq+curve/zenoh"] is None
        assert by[rid]["zenoh"] is not None and by[rid]["zeromq"] is not None
    demo = f["summary"][2]
    assert len(f["summary"]) == 3 and f"{by['session_speed']['ratios']['zeromq/zenoh']:.2f}x its speed" in demo
    assert demo.startswith("In the demo (zenoh and zeromq only: on loopback a zeromq session is PLAIN)")
    # a demo on the wrong transport, or encrypted when it should not be, fails the run
    bad = copy.deepcopy(f)
    bad["results"]["zeromq"]["session"]["runs"][0].update(transport="zenoh", encrypted=True)
    assert bus.failure(bad) == "the demo meant for zeromq ran on zenoh; the demo meant for zeromq was encrypted"


def test_bad_arguments_exit_2_with_the_reason_on_stderr(capsys):
    assert main(["bench", "bus", "--messages", "0", "--no-pin"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "bench bus: --messages, --pings, --queries and --repeats must be >= 1" in got.err
    assert "got --messages 0" in got.err
    assert main(["bench", "bus", "--session-duration", "0", "--no-pin", "--json"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "--session-duration > 0" in got.err
