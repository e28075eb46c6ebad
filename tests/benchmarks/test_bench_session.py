"""``irmap bench session``: real sessions in turns give each a speed ratio to the simulator alone, every
process's CPU and the bus share of a scan's path; the text is made from the JSON (times are never asserted)."""

from __future__ import annotations

import json

from irmap.benchmarks import session
from irmap.framework.cli import main


def test_the_demo_beside_the_simulator_alone_with_every_process_cpu_and_the_scan_path(capsys):
    assert main(["bench", "session", "--sessions", "demo", "--duration", "1", "--live", "1", "--json", "-q"]) == 0
    f = json.loads(capsys.readouterr().out)
    sim, demo = f["sessions"]
    assert (sim["session"], demo["session"]) == ("sim", "demo") and sim["ratio"] == [1.0]
    assert demo["ratio"][0] == demo["speed"][0] / sim["speed"][0] > 0
    run = demo["runs"][0]
    assert run["scans"] == round(1 / 0.016) and run["simulated_s"] == round(run["scans"] * 0.016, 6)
    assert set(run["cpu_s"]) == {"sim", "classic", "nn", "nn_plus", "grid", "rerun"}
    assert all(v > 0 for v in run["cpu_s"].values()) and run["tree_cpu_s"] >= sum(run["cpu_s"].values())
    assert set(run["paths"]) == {f"k3/ism/{n} -> grid" for n in ("classic", "nn", "nn_plus")}
    assert 0 < run["bus_share"] < 1
    assert sim["runs"][0]["paths"] == {} and sim["runs"][0]["bus_share"] is None
    live = f["live"]
    assert live["cores"] == sum(live["cpu_s"].values()) / live["run_wall_s"] > 0
    assert 0 < live["logger_share"] < 1 and live["burst"] == session.default_burst() == 4
    burst = live["burst_run"]  # the same live run a scan at a time: every scan still mapped
    assert burst["burst"] == 1 and burst["scans"] == live["scans"] and burst["cores"] > 0
    text = "\n".join(session.table(f))
    assert f"{demo['ratio'][0]:.3f}" in text and f"{live['cores']:.3f} cores in all" in text
    assert f"with sim.realtime_burst=1: {burst['cores']:.3f} cores" in text


def test_an_unknown_session_exits_2_naming_it(capsys):
    assert main(["bench", "session", "--sessions", "warp"]) == 2
    assert "unknown session(s) warp" in capsys.readouterr().err
