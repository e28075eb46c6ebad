"""``irmap map get|save`` against a live session: a late joiner gets the current map from the grid."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from irmap.framework.bus import TRANSPORTS
from irmap.framework.mapping.occupancy import load_npz

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_map_get_and_save_from_a_running_session(tmp_path, transport):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"""\
session: live-map
bus: {{transport: {transport}}}
nodes:
  sim:
    kind: sim
    ends_session: true
    config: {{world: {REPO / 'deploy/worlds/demo.yaml'}, duration_s: 6, realtime: true, consumers: [classic, grid]}}
  classic: {{kind: classic}}
  grid: {{kind: grid, config: {{learners: [classic]}}}}
""")
    proc = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out",
                             str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def cli(*args):
            return subprocess.run([sys.executable, "-m", "irmap.framework.cli", "map", *args], capture_output=True,
                                  text=True, timeout=60)

        deadline = time.monotonic() + 60
        got = cli("get")
        while "1 map(s)" not in got.stdout or " 0 observed" in got.stdout:
            assert time.monotonic() < deadline, got.stdout + got.stderr
            time.sleep(0.3)
            got = cli("get")
        assert got.returncode == 0 and got.stdout.splitlines()[1].startswith("classic")
        saved = cli("save", str(tmp_path / "now"))
        assert saved.returncode == 0, saved.stderr
        m = load_npz(tmp_path / "now_classic.npz")
        assert m.observed.any() and m.logodds.shape == m.observed.shape
        assert (tmp_path / "now_classic.yaml").exists() and (tmp_path / "now_classic.pgm").exists()
        missing = cli("get", "--learner", "nope", "--timeout", "2")
        assert missing.returncode == 2 and "no map for learner 'nope'" in missing.stderr
    finally:
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    final = load_npz(tmp_path / "out/maps/classic.npz")
    assert final.observed.sum() >= m.observed.sum()  # the map taken mid-run is part of the final one
