"""The ``sim`` node in a real session: pacing to the wall clock when asked, and its scans on the bus."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_realtime_run_is_paced_to_the_wall_clock(tmp_path):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"""\
session: rt
nodes:
  sim:
    kind: sim
    ends_session: true
    config: {{world: {REPO / 'deploy/worlds/demo.yaml'}, duration_s: 2.0, realtime: true, seed: 3}}
""")
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=120)
    wall = time.monotonic() - started
    assert proc.returncode == 0, proc.stdout + proc.stderr
    metrics = json.loads((tmp_path / "out/metrics.json").read_text())
    assert metrics["scans_published"] == 125  # 2 s of 16 ms steps
    assert metrics["sim"]["simulated_s"] == 2.0
    # A lower bound only: a realtime run cannot finish before its simulated time has passed.
    assert wall >= 2.0
