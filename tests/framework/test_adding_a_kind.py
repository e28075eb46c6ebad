"""docs/architecture.md, "Adding a kind": its example is a real distribution, installed apart from irmap and run.

The example (``docs/examples/irmap_wallcount/``) is built and installed by pip into a folder of this test's own,
put on the session's ``PYTHONPATH``: irmap finds the kind through the entry point alone, and nothing is left in
``.venv``. The doc's blocks are the files, byte for byte, so they cannot drift apart.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from irmap.framework.node import PROGRESS_EVERY

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "docs" / "examples" / "irmap_wallcount"
THIRDPARTY = Path(__file__).parent / "thirdparty"
FILES = ["irmap_wallcount.py", "pyproject.toml", "wallcount.yaml"]


def test_the_docs_example_is_the_files_as_they_are():
    doc = (REPO / "docs" / "architecture.md").read_text()
    section = doc[doc.index("### Adding a kind\n"):]
    section = section[:section.index("\n### ", 1)]
    blocks = dict(re.findall(r"`docs/examples/irmap_wallcount/([^`]+)`:\n\n```[a-z]*\n(.*?)```\n", section, re.S))
    assert sorted(blocks) == FILES
    for name, text in blocks.items():
        assert text == (EXAMPLE / name).read_text(), f"docs/architecture.md shows another {name} than the file"
    assert sorted(p.name for p in EXAMPLE.iterdir()) == FILES  # no build output left beside them
    assert 30 <= len((EXAMPLE / "irmap_wallcount.py").read_text().splitlines()) <= 50


def _launch(manifest: Path, out: Path, pythonpath: Path, *sets: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(pythonpath), os.environ.get("PYTHONPATH")])))
    return subprocess.run(args, capture_output=True, text=True, timeout=200, cwd=out.parent, env=env)


def _near_wall(world: Path, seed: int, scans: int, threshold: float) -> int:
    """The example's count, from the simulator's own readings of the same drive (deterministic for a seed)."""
    from irmap.framework.mapping.world import load_world
    from irmap.sim_pybullet.simulation import Simulation

    with Simulation(load_world(world), seed=seed) as sim:
        return sum(bool(np.asarray(sim.step().ir, np.float32).max() >= threshold) for _ in range(scans))


def test_the_example_kind_installs_apart_runs_paced_and_writes_its_metrics_under_its_node(tmp_path):
    src, site = tmp_path / "src", tmp_path / "site"
    shutil.copytree(EXAMPLE, src)  # pip builds in the source folder: the repository's stays clean
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
                          "--no-index", "--target", str(site), str(src)], capture_output=True, text=True, timeout=180)
    assert pip.returncode == 0, pip.stdout + pip.stderr
    assert (site / "irmap_wallcount-0.1.0.dist-info" / "entry_points.txt").is_file()

    proc = _launch(EXAMPLE / "wallcount.yaml", tmp_path / "out", site, "sim.duration_s=3")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    published = m["scans_published"]
    assert published == 188  # 3 s of 16 ms steps: far past the window of 16, so the node's Progress paced the run
    walls = m["nodes"]["walls"]
    expected = _near_wall(REPO / "deploy" / "worlds" / "demo.yaml", 1, published, 200.0)
    assert 0 < expected < published  # the drive comes near a wall, and leaves it
    assert (walls["scans"], walls["near_wall"], walls["received"]) == (published, expected, published)
    # a Progress per scan handled, of which the framework holds back those of a busy node (PROGRESS_EVERY)
    assert published / PROGRESS_EVERY <= walls["published"] <= published and walls["rejected"] == {}
    assert not {"scans", "near_wall"} & set(m)  # another package's metrics: under its node only

    # .venv itself does not have it
    kinds = subprocess.run([sys.executable, "-c", "from irmap.framework.plugins import known_kinds; "
                            "print(sorted(known_kinds()))"], capture_output=True, text=True, timeout=60,
                           env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert kinds.returncode == 0 and "wallcount" not in kinds.stdout and "grid" in kinds.stdout, kinds


def test_a_consumer_that_publishes_no_progress_stalls_the_simulator_before_scan_16(tmp_path):
    """The rule the doc states: ``counter`` (tests/framework/thirdparty) subscribes to Progress and publishes
    none; as the simulator's consumer with a window of 16 it gets scans 0 to 15, then the simulator stalls and fails."""
    manifest = tmp_path / "stall.yaml"
    manifest.write_text(json.dumps({"session": "stall", "nodes": {
        "sim": {"kind": "sim", "ends_session": True, "config": {
            "world": str(REPO / "deploy" / "worlds" / "demo.yaml"), "consumers": ["mute"], "stall_timeout_s": 1,
            "window": 16}},
        "mute": {"kind": "counter", "config": {"robot": "k3"}}}}))
    proc = _launch(manifest, tmp_path / "out", THIRDPARTY)
    assert proc.returncode == 1, proc.stdout + proc.stderr  # the simulator failed (code 2): so did the session
    assert "no progress from the consumers for 1 s at scan 16: {'mute': -1}" in proc.stdout, proc.stdout
    assert "sim failed (code 2)" in proc.stdout
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["scans_published"] == 16


def test_only_irmaps_own_kinds_write_at_the_top_level_and_the_frameworks_keys_stay_its_own(monkeypatch):
    from irmap.framework.metrics import node_part, third_party_kind

    monkeypatch.syspath_prepend(str(THIRDPARTY))  # irmap_testkinds, a distribution of its own
    assert not third_party_kind("grid") and not third_party_kind("sim")
    assert third_party_kind("ticker") and third_party_kind("not-installed")
    counts = {"received": 5, "rejected": 2, "published": 1, "dropped": 0, "rejected_by": {"decode": 2}}
    warned: list[str] = []
    part = node_part("walls", counts, {"scans": 5, "rejected": 9, "restarts": 1}, namespaced=True, warn=warned.append)
    assert part == {"nodes": {"walls": {"scans": 5, "rejected": {"decode": 2}, "received": 5, "published": 1,
                                        "dropped": 0}}}
    assert len(warned) == 1 and "rejected, restarts of walls left out" in warned[0], warned
    own = node_part("grid", counts, {"streams": {"classic": {"scans_integrated": 5}}}, namespaced=False)
    assert own["streams"] == {"classic": {"scans_integrated": 5}} and own["nodes"]["grid"]["received"] == 5
