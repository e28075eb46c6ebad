"""Where a scan's time goes (framework/trace.py): the arithmetic on stamps made by hand, then a real session."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from irmap.framework.trace import TRACE_ENV, Tracer, bus_share, scan_path

REPO = Path(__file__).resolve().parents[2]


def _write(out: Path, node: str, published: dict, received: dict) -> None:
    (out / "trace").mkdir(parents=True, exist_ok=True)
    (out / "trace" / f"{node}.json").write_text(json.dumps({
        "published": {k: {str(s): t for s, t in v.items()} for k, v in published.items()},
        "received": {k: {str(s): t for s, t in v.items()} for k, v in received.items()}}))


def test_the_bus_share_is_what_is_not_the_handlers_of_the_learner_and_the_grid(tmp_path):
    # scan 0: published at 10.000, the learner receives it 1 ms later, works 2 ms (publishing its patch
    # at the end), the grid receives the patch 1 ms later and integrates it in 1 ms: 5 ms end to end, 3 of work
    _write(tmp_path, "sim", {"k3/scan": {0: 10.000, 8: 20.000}}, {})
    _write(tmp_path, "classic", {"k3/ism/classic": {0: 10.003, 8: 20.003}},
           {"k3/scan": {0: [10.001, 10.001, 10.003], 8: [20.001, 20.001, 20.003]}})
    _write(tmp_path, "grid", {}, {"k3/ism/classic": {0: [10.004, 10.004, 10.005], 8: [20.004, 20.004, 20.005]}})
    # a third node that only receives the patches (the logger) is not taken for a grid only if it stamps none
    p = scan_path(tmp_path)["k3/ism/classic -> grid"]
    assert p["scans"] == 2
    assert p["bus_share"] == pytest.approx(0.4, abs=1e-4)
    assert p["median_ms"]["e2e"] == pytest.approx(5.0, abs=1e-3)
    assert p["median_ms"]["compute"] == pytest.approx(3.0, abs=1e-3)
    assert p["median_ms"]["scan_hop"] == pytest.approx(1.0, abs=1e-3)
    assert p["median_ms"]["patch_hop"] == pytest.approx(1.0, abs=1e-3)
    assert bus_share(tmp_path) == pytest.approx(0.4, abs=1e-4)
    assert bus_share(tmp_path / "nothing") is None


def test_a_tracer_stamps_every_nth_seq_once():
    t = Tracer(4)
    assert [s for s in range(10) if t.wants(s)] == [0, 4, 8]
    t.on_receive("k3/scan", 4)
    t.on_handled("k3/scan", 4, 1.0, 2.0)
    t.on_handled("k3/scan", 4, 5.0, 6.0)  # a duplicate's handling does not overwrite the first
    assert t.received["k3/scan"][4][1:] == [1.0, 2.0]
    assert not Tracer(0).wants(0)


MANIFEST = """\
session: traced
nodes:
  sim:
    kind: sim
    ends_session: true
    config: {{world: {repo}/deploy/worlds/demo.yaml, duration_s: 2, seed: 1, consumers: [classic, grid]}}
  classic:
    kind: classic
  grid:
    kind: grid
    config: {{learners: [classic], world: {repo}/deploy/worlds/demo.yaml}}
"""


def test_a_traced_session_stamps_each_sampled_scan_along_its_whole_path(tmp_path):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(MANIFEST.format(repo=REPO))
    env = dict(os.environ, CI="1", IRMAP_STATE_DIR=str(tmp_path / "state"), **{TRACE_ENV: "4"})
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out",
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    p = scan_path(tmp_path / "out")["k3/ism/classic -> grid"]
    assert p["scans"] == len(range(0, 125, 4))  # 2 s at 16 ms: scans 0..124, every 4th
    m = p["median_ms"]
    assert all(v >= 0 for v in m.values()), m
    assert 0 < m["compute"] < m["e2e"] and 0 < p["bus_share"] < 1
