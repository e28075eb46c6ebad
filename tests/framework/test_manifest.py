"""Manifests: valid ones load; broken ones name file, line and field, and start nothing."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from irmap.framework.cli import main
from irmap.framework.errors import ManifestError
from irmap.framework.manifest import load_manifest

REPO = Path(__file__).resolve().parents[2]
WORLD = REPO / "deploy/worlds/demo.yaml"

GOOD = f"""\
session: t1
nodes:
  sim:
    kind: sim
    ends_session: true
    config:
      world: {WORLD}
      duration_s: 5
  grid:
    kind: grid
    config:
      learners: [classic]
"""


def write(tmp_path: Path, text: str) -> Path:
    bad_world = tmp_path / "bad_world.yaml"
    bad_world.write_text("name: w\narena: {size: [1, 1]}\nobstacles:\n  - {type: cylinder, center: [0.5, 0.5], radius: -1}\n"
                         "start: {pose: [0.2, 0.2, 0]}\n")
    p = tmp_path / "m.yaml"
    p.write_text(textwrap.dedent(text).replace("BADWORLD", str(bad_world)))
    return p


def test_good_manifest_loads_with_typed_configs(tmp_path):
    m = load_manifest(write(tmp_path, GOOD))
    assert list(m.nodes) == ["sim", "grid"]
    assert m.configs["sim"].duration_s == 5
    assert m.configs["grid"].learners == ["classic"]
    assert m.bus.listen == ["tcp/127.0.0.1:0"]


def test_overrides_apply_and_are_typed(tmp_path):
    m = load_manifest(write(tmp_path, GOOD), ["sim.duration_s=30", "sim.realtime=true", "grid.restart.policy=always"])
    assert m.configs["sim"].duration_s == 30.0 and m.configs["sim"].realtime is True
    assert m.nodes["grid"].restart.policy == "always"


def test_shipped_demo_manifest_is_valid():
    m = load_manifest(REPO / "deploy/demo.yaml")
    assert {"sim", "classic", "grid", "rerun"} <= set(m.nodes)


BROKEN = [
    # (text, overrides, line, field path, message fragment)
    (GOOD.replace("duration_s: 5", "duration_s: -1"), [], 8, "nodes.sim.config.duration_s", "must be > 0"),
    (GOOD + "colour: red\n", [], 13, "colour", "unknown key (allowed: bus, hosts, nodes, session)"),
    (GOOD.replace("kind: grid", "kind: gird"), [], 10, "nodes.grid.kind", "unknown node kind 'gird'"),
    (GOOD.replace("duration_s: 5", "duration_s: 5\n      speed: 3"), [], 9, "nodes.sim.config.speed", "unknown key (allowed:"),
    (GOOD.replace("session: t1\n", ""), [], 1, "session", "required key is missing"),
    (GOOD.replace("session: t1", "session: My Session"), [], 1, "session", "should match pattern"),
    (GOOD.replace("    ends_session: true", "    restart: {policy: sometimes}"), [], 5, "nodes.sim.restart.policy", "'never', 'on-failure' or 'always'"),
    (GOOD.replace(f"world: {WORLD}", "world: no/such/world.yaml"), [], 7, "nodes.sim.config.world", "does not point to a file"),
    (GOOD.replace("learners: [classic]", "learners: []"), [], 12, "nodes.grid.config.learners", "at least 1 item"),
    (GOOD + "  grid:\n    kind: grid\n", [], 13, "nodes.grid", "duplicate key"),
    (GOOD.replace("session: t1", "session: t1\nbus: {listen: [127.0.0.1:7447]}"), [], 2, "bus.listen", "not a Zenoh endpoint"),
    (GOOD.replace("session: t1", "session: t1\nbus: {transport: mqtt}"), [], 2, "bus.transport", "'zenoh' or 'zeromq'"),
    (GOOD.replace("session: t1", "session: t1\nbus: {transport: zeromq, connect: [tcp/10.0.0.2:7447]}"), [], 2, "bus",
     "bus.connect: Zenoh's, not the zeromq transport's"),
    (GOOD.replace("session: t1", "session: t1\nbus: {transport: zeromq, listen: [udp/127.0.0.1:0]}"), [], 2, "bus",
     "bus.listen: the zeromq transport takes tcp/HOST:PORT endpoints"),
    (GOOD, ["bus.transport=zmq"], "--set bus.transport=zmq", "bus.transport", "'zenoh' or 'zeromq'"),
    (GOOD.replace("learners: [classic]", "learners: [classic]\n      clamp: [2, -2]"), [], 11, "nodes.grid.config", "clamp must be"),
    (GOOD.replace("[classic]", "[classic"), [], None, None, "not valid YAML"),
    (GOOD, ["sim.duration_s=-3"], "--set sim.duration_s=-3", "nodes.sim.config.duration_s", "must be > 0"),
    (GOOD, ["sim.config.seed=x"], "--set sim.config.seed=x", "nodes.sim.config.seed", "valid integer"),
    (GOOD.replace(f"world: {WORLD}", "world: BADWORLD"), [], 7, "nodes.sim.config.world", "obstacles.0.radius: must be > 0"),
    (GOOD.replace("ends_session: true", "ends_session: maybe"), [], 5, "nodes.sim.ends_session", "valid boolean"),
    # every number finite, in the file and in overrides (pydantic reads the string "inf" as a float)
    (GOOD.replace("duration_s: 5", "duration_s: .inf"), [], 8, "nodes.sim.config.duration_s", "must be a finite number"),
    (GOOD.replace("duration_s: 5", "duration_s: inf"), [], 8, "nodes.sim.config.duration_s",
     "must be a finite number ('inf' reads as inf)"),
    (GOOD.replace("learners: [classic]", "learners: [classic]\n      clamp: [-2, .nan]"), [], 13,
     "nodes.grid.config.clamp.1", "must be a finite number"),
    (GOOD, ["sim.duration_s=.inf"], "--set sim.duration_s=.inf", "nodes.sim.config.duration_s", "must be a finite number"),
    (GOOD, ["sim.duration_s=nan"], "--set sim.duration_s=nan", "nodes.sim.config.duration_s",
     "must be a finite number ('nan' reads as nan)"),
    (GOOD.replace("grid:\n    kind: grid", "grid: &g\n    kind: grid") + "  grid2: *g\n", [], None, None,
     "13: YAML aliases (*g) are not supported"),
]


@pytest.mark.parametrize("text, overrides, line, field, fragment", BROKEN)
def test_broken_manifest_names_file_line_and_field(tmp_path, text, overrides, line, field, fragment):
    path = write(tmp_path, text)
    with pytest.raises(ManifestError) as err:
        load_manifest(path, overrides)
    shown = str(err.value)
    assert fragment in shown, shown
    if field is not None:
        where = line if isinstance(line, str) else f"{path}:{line}"
        assert f"{where} {field}:" in shown, shown
    elif line is None:
        assert f"{path}:" in shown


def test_set_on_unknown_node_is_refused(tmp_path):
    with pytest.raises(ManifestError, match="no node named 'simm'"):
        load_manifest(write(tmp_path, GOOD), ["simm.duration_s=3"])


def test_set_without_value_is_refused(tmp_path):
    with pytest.raises(ManifestError, match="expected NODE.KEY=VALUE"):
        load_manifest(write(tmp_path, GOOD), ["sim.duration_s"])


def test_check_cli_prints_problems_without_traceback(tmp_path, capsys):
    path = write(tmp_path, GOOD.replace("duration_s: 5", "duration_s: 0"))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}:8 nodes.sim.config.duration_s: must be > 0" in err
    assert "Traceback" not in err


def test_launch_of_broken_manifest_starts_nothing(tmp_path):
    path = write(tmp_path, GOOD.replace("kind: grid", "kind: nope"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(path), "--out", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"{path}:10 nodes.grid.kind: unknown node kind 'nope'" in proc.stderr
    assert "known kinds:" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()  # no output folder, hence no node was started


def test_world_files_named_in_a_manifest_get_the_same_limits(tmp_path):
    world = tmp_path / "w.yaml"
    world.write_text("name: w\narena: {size: [1.0, 0.8]}\nobstacles:\n"
                     "  - {type: box, center: [0.5, 0.5], size: [0.1, 0.1], yaw_deg: .nan}\nstart: {pose: [0.2, 0.2, 0]}\n")
    path = write(tmp_path, GOOD.replace(f"world: {WORLD}", f"world: {world}"))
    with pytest.raises(ManifestError) as err:
        load_manifest(path)
    assert err.value.problems == [f"{path}:7 nodes.sim.config.world: world file {world} is invalid:\n"
                                  f"      {world}:4 obstacles.0.yaw_deg: must be a finite number"]


@pytest.mark.parametrize("bus, encrypted", [
    ("{transport: zeromq}", False),  # loopback: PLAIN, as Zenoh's usrpwd on tcp/
    ("{transport: zeromq, listen: ['tcp/[::1]:0']}", False),
    ("{transport: zeromq, listen: [tcp/0.0.0.0:7447]}", True),  # off loopback: CURVE, and no allow_plaintext needed
    ("{transport: zeromq, listen: [tcp/127.0.0.1:0, tcp/192.168.1.5:7447]}", True),
    ("{listen: [tcp/0.0.0.0:7447], allow_plaintext: true}", False),  # Zenoh encrypts only its tls/ links
])
def test_a_zeromq_session_off_loopback_is_encrypted(tmp_path, bus, encrypted):
    m = load_manifest(write(tmp_path, GOOD.replace("session: t1", f"session: t1\nbus: {bus}")))
    assert m.encrypted() is encrypted
