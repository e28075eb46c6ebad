"""The grid node's bounded input and its checkpoint: real sessions, and a hostile member that does not import irmap."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
HOSTILE = Path(__file__).parent / "hostile_client.py"

MANIFEST = """\
session: {session}
nodes:
  sim:
    kind: sim
    ends_session: true
    config:
      world: {repo}/deploy/worlds/demo.yaml
      duration_s: {duration}
      seed: 1
      realtime: true
      consumers: [classic, grid]
  classic:
    kind: classic
  grid:
    kind: grid
    config:
      learners: [classic]
      world: {repo}/deploy/worlds/demo.yaml
"""


def test_hostile_patches_are_refused_by_reason_and_lose_no_real_scan(tmp_path):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(MANIFEST.format(session="hostile", repo=REPO, duration=6))
    state = tmp_path / "registry"
    env = dict(os.environ, IRMAP_STATE_DIR=str(state))
    out = tmp_path / "out"
    launcher = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=env)
    try:
        entry = state / "hostile.json"
        deadline = time.monotonic() + 60
        while not entry.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        # a process that does not import irmap: the bytes come from docs/protocol.md
        client = subprocess.run([sys.executable, str(HOSTILE), str(entry)], capture_output=True, text=True,
                                timeout=120, env=dict(env, PYTHONPATH=""), cwd=tmp_path)
        assert client.returncode == 0, client.stdout + client.stderr
        sent = json.loads(client.stdout.strip().splitlines()[-1])
        output, _ = launcher.communicate(timeout=200)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert sent == {"outside_extent": 3, "seq_ahead": 2, "too_many_cells": 1, "resolution": 1, "decode": 2}
    assert launcher.returncode == 0, output
    m = json.loads((out / "metrics.json").read_text())
    s = m["streams"]["classic"]
    assert s["rejected"] == {"outside_extent": 3, "seq_ahead": 2, "too_many_cells": 1, "resolution": 1}
    assert s["patches_rejected"] == 7
    # every reason of the node, the undecodable two included
    assert m["nodes"]["grid"]["rejected"] == {"outside_extent": 3, "seq_ahead": 2, "too_many_cells": 1,
                                              "resolution": 1, "decode": 2}
    # nothing displaced a real patch: every scan published is integrated once
    assert (s["scans_integrated"], s["scans_lost"]) == (m["scans_published"], 0)
    assert list(s["models"]) == [next(iter(s["models"]))] and "hostile" not in s["models"]
    with np.load(out / "maps" / "classic.npz") as z:
        assert z["logodds"].size * 5 < 1_000_000  # the map stayed the arena's size
    assert "Traceback" not in output


def test_an_extent_whose_snapshots_cannot_fit_is_refused_at_check(tmp_path):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(MANIFEST.format(session="big", repo=REPO, duration=1))
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "check", str(manifest),
                           "--set", "grid.extent=[-100, -100, 100, 100]"], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2
    assert "m.yaml:16 nodes.grid.config: extent [-100.0, -100.0, 100.0, 100.0] m at 0.025 m makes snapshots of " \
           "up to 325140480 bytes > max_snapshot_bytes 33554432" in proc.stderr


def test_the_checkpoint_round_trips_every_tile_bit_for_bit(tmp_path):
    from irmap.framework.mapping.occupancy import TiledGrid

    rng = np.random.default_rng(3)
    g = TiledGrid(0.025)
    cells = rng.integers(-200, 200, size=(5000, 2))
    g.integrate(cells, rng.normal(size=5000).astype(np.float32))
    h = TiledGrid(0.025)
    h.load_arrays(**g.to_arrays())
    a, b = g.dense(), h.dense()
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    with pytest.raises(ValueError, match="tiles of shape"):
        h.load_arrays(np.zeros((2, 2), np.int64), np.zeros((1, 32, 32), np.float32), np.zeros((1, 32, 32), bool))


def test_a_stream_whose_every_patch_is_refused_is_lost_not_stalled_and_the_launch_says_so(tmp_path):
    """A grid whose extent misses the arena refuses every patch: each is asked again of its learner, refused
    again and counted lost; the run goes on, and the session ends with exit code 3 and a WARNING line."""
    manifest = tmp_path / "m.yaml"
    manifest.write_text(MANIFEST.format(session="refused", repo=REPO, duration=3).replace("realtime: true",
                                                                                          "realtime: false"))
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(tmp_path / "o"),
                           "--set", "grid.extent=[5, 5, 6, 6]"], capture_output=True, text=True, cwd=REPO,
                          timeout=200, env=dict(os.environ, IRMAP_STATE_DIR=str(tmp_path / "registry")))
    assert proc.returncode == 3, proc.stdout + proc.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    s = m["streams"]["classic"]
    assert m["scans_published"] == 188  # 3 s of 16 ms steps
    assert (s["scans_integrated"], s["scans_lost"]) == (0, 188)
    assert list(s["rejected"]) == ["outside_extent"] and s["rejected"]["outside_extent"] >= 2 * 188  # live + replayed
    assert "WARNING scans lost: classic 188 (exit code 3" in proc.stdout


JOIN_MANIFEST = """\
session: join
nodes:
  rerun:  # first: stopped last, after the grid's last status
    kind: rerun
  sim:
    kind: sim
    ends_session: true
    config: {{world: {repo}/deploy/worlds/demo.yaml, duration_s: 3, seed: 1, realtime: true,
              consumers: [classic, rogue, grid], wait_for: [rerun]}}
  grid:
    kind: grid
    config: {{learners: [classic]}}
  classic:
    kind: classic
  rogue:
    kind: classic
"""


def test_a_learner_stream_not_in_the_grids_learners_is_refused_once_counted_and_never_shown_serving(tmp_path):
    """``rogue`` publishes a patch for every scan on k3/ism/rogue, which the grid does not map: one log line says so
    and what to do, every patch is counted (the grid's metrics, the summary line), the mapped stream loses nothing,
    and the Rerun logger (mapping every stream heard) records the refusal and never shows rogue serving."""
    manifest = tmp_path / "m.yaml"
    manifest.write_text(JOIN_MANIFEST.format(repo=REPO))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out)],
                          capture_output=True, text=True, cwd=REPO, timeout=200,
                          env=dict(os.environ, IRMAP_STATE_DIR=str(tmp_path / "registry")))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    published = m["scans_published"]
    assert published == 188  # 3 s of 16 ms steps
    assert list(m["streams"]) == ["classic"]
    assert (m["streams"]["classic"]["scans_integrated"], m["streams"]["classic"]["scans_lost"]) == (published, 0)
    assert m["grids"]["grid"]["refused_streams"] == {"rogue": published}  # every patch, none decoded
    assert m["nodes"]["grid"]["rejected"] == {"unknown_learner": published}
    refusal = ("refused stream k3/ism/rogue: rogue is not in grid.learners [classic]; add it to the manifest "
               "(nodes.grid.config.learners) to map it")
    assert proc.stdout.count(refusal) == 1, proc.stdout  # once, not once per patch
    assert f"rogue: refused by grid, not in its learners ({published} patches dropped)" in proc.stdout

    assert m["rerun"]["refused_streams"] == {"rogue": ["grid"]}
    printed = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "print", "-vvv", "--entity",
                              "/events", str(out / "session.rrd")], capture_output=True, text=True, timeout=120)
    assert printed.returncode == 0, printed.stderr
    events = re.findall(r"\[([^\[\]]+?)\]\s*│", printed.stdout)
    assert "grid refused stream k3/ism/rogue: not in grid.learners, its patches are not mapped" in events, events
    assert any(re.fullmatch(r"classic: serving model classic-[0-9a-f]{16} from scan 0", e) for e in events), events
    assert not [e for e in events if e.startswith("rogue:")], events


def test_maps_after_n_scans_hold_exactly_the_scans_before_n_even_when_a_loss_crosses_n(tmp_path):
    """``maps_after`` (irmap evaluate --worlds): the map after N scans is written when the stream passes N, by a
    patch or by scans given up as lost; a stand-in bus (the grid's arithmetic, not the transport)."""
    import logging

    from fakebus import FakeBus, deliver

    from irmap.framework.mapping.occupancy import TiledGrid, load_npz
    from irmap.framework.messages import IsmPatch
    from irmap.framework.node import NodeContext
    from irmap.plugins.grid import Config, GridNode

    rng = np.random.default_rng(7)

    def patch(seq: int) -> IsmPatch:
        cells = rng.integers(-40, 40, size=(50, 2)).astype(np.int32)
        return IsmPatch(robot="k3", seq=seq, learner="nn", model_hash="0" * 16, resolution=0.025, cells=cells,
                        logodds=rng.normal(size=50).astype(np.float32))

    bus = FakeBus()
    ctx = NodeContext(session="s", name="grid", kind="grid", bus=bus, out_dir=tmp_path, log=logging.getLogger("t"))
    node = GridNode(ctx, Config(learners=["nn"], maps_after=[3, 6, 50]))
    node.setup()
    patches = [patch(seq) for seq in range(4)]
    for p in patches:
        deliver(bus, p)
    ctx.poll()
    stream = node.streams[("k3", "nn")]
    node._on_lost(stream, 4, 3)  # scans 4, 5, 6 given up (what the ordered stream does after its replay tries)
    node.checkpoint()  # then the grid dies without closing: its restart resumes after scan 6
    again = GridNode(NodeContext(session="s", name="grid", kind="grid", bus=FakeBus(), out_dir=tmp_path,
                                 log=logging.getLogger("t")), Config(learners=["nn"], maps_after=[3, 6, 50]))
    again.setup()
    assert again.restored_from == 6 and again.streams[("k3", "nn")].due == [50]
    again.close()

    def expected(n: int):
        g = TiledGrid(0.025)
        for p in patches[:n]:
            g.integrate(p.cells, p.logodds)
        return node._dense(g)

    for n, upto in ((3, 3), (6, 4)):  # after 6 scans: 0..3 integrated, 4 and 5 lost
        got = load_npz(tmp_path / "maps" / f"after_{n}" / "nn.npz")
        want_l, want_o, want_origin = expected(upto)
        assert np.array_equal(got.logodds, want_l) and np.array_equal(got.observed, want_o), n
        assert tuple(got.origin) == tuple(want_origin)
    assert not (tmp_path / "maps" / "after_50").exists()  # the run never got there
    assert again.metrics()["grids"]["grid"]["map_write_errors"] == 0


def _prior(tmp_path: Path, resolution: float = 0.025) -> Path:
    """A map_server map of the demo arena's lower-left metre: a band known free, a row known occupied."""
    from irmap.framework.mapping.occupancy import save_ros_map

    n = int(round(1.0 / resolution))
    l = np.zeros((n, n), np.float32)
    known = np.zeros((n, n), bool)
    l[:, : n // 2], known[:, : n // 2] = -3.0, True
    l[n // 3, :], known[n // 3, :] = 3.0, True
    save_ros_map(tmp_path / "prior", l, known, resolution, (0.0, 0.0))
    return tmp_path / "prior.yaml"


def test_a_prior_map_is_where_every_stream_starts_and_its_scans_build_on_it(tmp_path):
    from irmap.framework.mapping.occupancy import load_npz, on_lattice, origin_cell
    from irmap.framework.mapping.ros_map import load_ros_map

    prior_yaml = _prior(tmp_path)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(MANIFEST.format(session="prior", repo=REPO, duration=2))
    runs = {}
    for name, sets in (("plain", []), ("prior", ["--set", f"grid.prior.map={prior_yaml}",
                                                  "--set", "grid.prior.weight=0.5"])):
        out = tmp_path / name
        proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out),
                               "--set", "sim.realtime=false", *sets], capture_output=True, text=True, cwd=REPO,
                              timeout=180)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        runs[name] = (load_npz(out / "maps/classic.npz"), json.loads((out / "metrics.json").read_text()))
    (plain, _), (withp, metrics) = runs["plain"], runs["prior"]
    prior = load_ros_map(prior_yaml)[0]
    i0, j0 = origin_cell(withp.origin, withp.resolution)
    pl, po = on_lattice(prior.logodds, prior.observed, prior.origin, prior.resolution, i0, j0, withp.observed.shape)
    sl, so = on_lattice(plain.logodds, plain.observed, plain.origin, plain.resolution, i0, j0, withp.observed.shape)
    only_prior, only_scans, both = po & ~so, so & ~po, po & so
    assert only_prior.sum() > 100 and only_scans.sum() > 20 and both.sum() > 10
    # where no scan reached, the prior as it started (cut to +-weight); where the prior knew nothing, the scans'
    # map to the bit; where both, the two added up
    assert np.array_equal(withp.logodds[only_prior], np.clip(pl[only_prior], -0.5, 0.5).astype(np.float32))
    assert withp.observed[only_prior].all() and set(np.unique(withp.logodds[only_prior])) == {-0.5, 0.5}
    assert np.array_equal(withp.logodds[only_scans], sl[only_scans].astype(np.float32))
    assert not np.array_equal(withp.logodds[both], sl[both].astype(np.float32))
    assert metrics["grids"]["grid"]["prior"] == {"map": str(prior_yaml), "weight": 0.5, "cells": int(po.sum())}


def test_a_prior_that_does_not_fit_the_grid_is_refused_at_check_naming_the_field(tmp_path):
    manifest = tmp_path / "m.yaml"
    manifest.write_text(MANIFEST.format(session="prior", repo=REPO, duration=1))
    coarse = _prior(tmp_path, resolution=0.05)
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "check", str(manifest),
                           "--set", f"grid.prior.map={coarse}"], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2
    assert f"nodes.grid.config: prior: {coarse} has 0.05 m cells, the grid 0.025 m" in proc.stderr
    (tmp_path / "broken.yaml").write_text("image: nothere.pgm\nresolution: 0.025\n")
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "check", str(manifest),
                           "--set", f"grid.prior.map={tmp_path / 'broken.yaml'}"], capture_output=True, text=True,
                          cwd=REPO)
    assert proc.returncode == 2 and "nodes.grid.config.prior.map: prior map" in proc.stderr
    assert "missing origin, negate, occupied_thresh, free_thresh" in proc.stderr
