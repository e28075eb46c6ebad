"""``irmap bench bus``: Zenoh and ZeroMQ side by side; a tiny run's counts and its figures' consistency are checked,
never a time (the text is made from the JSON)."""

from __future__ import annotations

import json

from irmap.benchmarks import bus
from irmap.framework.cli import main

ARGS = ["bench", "bus", "--messages", "60", "--pings", "8", "--queries", "6", "--no-pin", "--json", "-q"]


def run(capsys, *extra: str) -> dict:
    assert main([*ARGS, *extra]) == 0
    got = capsys.readouterr()
    return json.loads(got.out)


def check_counts(f: dict) -> None:
    """Every message, ping and query sent was delivered, on both transports, and the counts are the run's."""
    w, r = bus.WARMUP, f["repeats"]
    want = {"messages": len(bus.SIZES) * (w["messages"] + r * f["messages"]),
            "pings": len(bus.SIZES) * (w["pings"] + r * f["pings"]), "queries": w["queries"] + r * f["queries"]}
    for t in ("zenoh", "zeromq"):
        res = f["results"][t]
        c = res["check"]
        assert c["sent"] == c["delivered"] == want and c["out_of_order"] == 0 and c["first_out_of_order"] is None, t
        assert res["credentials"] == {"zenoh": "usrpwd", "zeromq": "CURVE"}[t]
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
    """Each row holds both transports' figures and their ratio zeromq / zenoh; the text shows them all."""
    z, m = f["results"]["zenoh"], f["results"]["zeromq"]
    by = {row["row"]: row for row in f["rows"]}
    for s in bus.SIZES:
        assert (by[f"throughput_{s}"]["zenoh"], by[f"throughput_{s}"]["zeromq"]) == (
            z["throughput"][s]["msgs_per_s"], m["throughput"][s]["msgs_per_s"])
        for q in ("median", "p99"):
            assert (by[f"round_trip_{s}_{q}"]["zenoh"], by[f"round_trip_{s}_{q}"]["zeromq"]) == (
                z["round_trip"][s][f"{q}_us"], m["round_trip"][s][f"{q}_us"])
    assert (by["query_median"]["zenoh"], by["query_median"]["zeromq"]) == (z["query"]["median_us"],
                                                                          m["query"]["median_us"])
    for row in f["rows"]:
        assert row["ratio"] == row["zeromq"] / row["zenoh"], row
    text = "\n".join(bus.table(f))
    lines = {line.split("  ")[0]: line for line in text.splitlines()}
    for row in f["rows"]:
        line = lines[row["label"]]
        assert line.split()[-3:] == [bus._cell(row["zenoh"], row["unit"]), bus._cell(row["zeromq"], row["unit"]),
                                     f"{row['ratio']:.2f}"], line
    for t in ("zenoh", "zeromq"):
        c = f["results"][t]["check"]
        assert (f"{t}: delivered {c['delivered']['messages']} of {c['sent']['messages']} messages, "
                f"{c['delivered']['pings']} of {c['sent']['pings']} pings") in text
    assert f["summary"] and all(sentence in text for sentence in f["summary"])
    first = f["summary"][0]  # made from the numbers
    assert (f"zeromq delivers {by['throughput_scan']['ratio']:.2f}x zenoh's messages per second at a scan's size "
            f"and {by['throughput_patch']['ratio']:.2f}x at a patch's") in first
    assert f"{by['query_median']['ratio']:.2f}x for a query" in first
    assert first.startswith("On the bus alone ") and ("zenoh is faster" in first or "zeromq is faster" in first
                                                       or "neither transport leads" in first)


def test_both_transports_deliver_everything_in_turns_and_the_table_is_their_figures(capsys):
    f = run(capsys, "--repeats", "2", "--no-session")
    assert (f["benchmark"], f["transports"], f["reference"], f["repeats"], f["messages"], f["pings"],
            f["queries"]) == ("bus", ["zenoh", "zeromq"], "zenoh", 2, 60, 8, 6)
    assert f["session"] is None and f["pinned_cpu"] is None and f["peer_cpu"] is None
    assert all(f["results"][t]["session"] is None for t in f["transports"])
    assert [row["row"] for row in f["rows"]] == [rid for rid, *_ in bus.ROWS]
    # the payloads are real encoded messages: a scan's and a learner's patch
    sizes = bus.payloads()
    assert {s: f["sizes"][s]["bytes"] for s in bus.SIZES} == {s: len(sizes[s]["body"]) for s in bus.SIZES}
    assert f["sizes"]["scan"]["encoding"].endswith("irmap.Scan/2")
    assert f["sizes"]["patch"]["encoding"].endswith("irmap.IsmPatch/1") and f["sizes"]["patch"]["cells"] > 100
    assert f["sizes"]["patch"]["bytes"] > 10 * f["sizes"]["scan"]["bytes"]
    check_counts(f)
    check_rows_and_text(f)


def test_the_demo_runs_on_each_transport(capsys):
    f = run(capsys, "--repeats", "1", "--session-duration", "0.2")
    assert f["session"] == {"manifest": "demo", "world": "demo", "seed": 1, "duration_s": 0.2}
    check_counts(f)
    check_rows_and_text(f)
    for t in f["transports"]:
        sess = f["results"][t]["session"]
        (one,) = sess["runs"]
        assert one["transport"] == t and one["scans"] == round(0.2 / 0.016) and one["speed"] > 0
        assert sess["speed"] == one["speed"] == one["simulated_s"] / one["run_wall_s"]
    by = {row["row"]: row for row in f["rows"]}
    assert [r for r, *_ in bus.SESSION_ROWS] == [row["row"] for row in f["rows"][len(bus.ROWS):]]
    assert f"{by['session_speed']['ratio']:.2f}x its speed" in f["summary"][1]


def test_bad_arguments_exit_2_with_the_reason_on_stderr(capsys):
    assert main(["bench", "bus", "--messages", "0", "--no-pin"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "bench bus: --messages, --pings, --queries and --repeats must be >= 1" in got.err
    assert "got --messages 0" in got.err
    assert main(["bench", "bus", "--session-duration", "0", "--no-pin", "--json"]) == 2
    got = capsys.readouterr()
    assert got.out == "" and "--session-duration > 0" in got.err
