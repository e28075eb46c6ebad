"""One manifest over three hosts: network namespaces this test makes (robot: the simulator; edge: the learners;
base: the router and the grid), joined by veth pairs whose addresses are the only ones used, every link TLS with
mutual authentication. The session ends 0 on every host, every stream is exact, and the maps are bit for bit
those of the same manifest run on one host. The namespaces are removed however the test ends."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from irmap.deploy.netns import LINKS, PORT, Hosts, certificates, distribute, launch_hosts
from irmap.framework.tls import CREDENTIALS_FILE, init_certs

REPO = Path(__file__).resolve().parents[2]
DURATION_S = 3  # 188 scans


@pytest.fixture
def hosts():
    """Three namespaces, base linked to robot and to edge; removed afterwards, even when the test fails."""
    why = Hosts.available()
    if why:
        pytest.skip(f"cannot create network namespaces here: {why}")
    with Hosts() as h:
        yield h


def _one_host() -> dict:
    world = str(REPO / "deploy/worlds/demo.yaml")
    return {"session": "three", "nodes": {
        "sim": {"kind": "sim", "ends_session": True,
                "config": {"world": world, "duration_s": DURATION_S, "seed": 1, "consumers": ["classic", "nn", "grid"]}},
        "classic": {"kind": "classic", "config": {"range_model": str(REPO / "deploy/range_model.json")}},
        "nn": {"kind": "onnx_learner", "config": {"model": str(REPO / "learners_onnx/models/nn.onnx")}},
        "grid": {"kind": "grid", "config": {"learners": ["classic", "nn"], "world": world}},
    }}


@pytest.mark.parametrize("transport", ["zenoh", "zeromq"])
def test_three_hosts_over_tls_or_curve_map_exactly_as_one_host(hosts, tmp_path, transport):
    certs = tmp_path / "certs"
    certificates(certs)
    manifest = distribute(_one_host(), certs, REPO / "deploy", transport)
    assert {n: s["host"] for n, s in manifest["nodes"].items()} == {"sim": "robot", "classic": "edge", "nn": "edge",
                                                                    "grid": "base"}
    path = tmp_path / "three.yaml"
    path.write_text(yaml.safe_dump(manifest))
    check = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "check", str(path)], capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    # any order: the robot and edge hosts come up first and wait for the base host's router
    rcs = launch_hosts(hosts, path, tmp_path, timeout=240)
    logs = {h: (tmp_path / f"{h}.log").read_text() for h in rcs}
    assert rcs == {"robot": 0, "edge": 0, "base": 0}, logs
    m = json.loads((tmp_path / "base" / "metrics.json").read_text())
    for learner in ("classic", "nn"):
        s = m["streams"][learner]
        # each scan integrated once; a copy that came twice (a late scan the grid also asked the replay for, on a
        # loaded machine) is counted and dropped, and the maps below stay bit for bit those of one host
        assert (s["scans_integrated"], s["scans_lost"]) == (188, 0), s
    assert json.loads((tmp_path / "robot" / "metrics.json").read_text())["scans_published"] == 188
    if transport == "zenoh":
        # the router's access control refused nothing the shipped nodes send (framework/acl.py, DenialAudit)
        assert m["bus"]["denied"] == {}, m["bus"]
        assert "access control refused" not in logs["base"]
    else:  # every host's CURVE handshake passed: each presented the credentials' keys
        assert m["bus"] == {"transport": "zeromq", "refused_connections": 0}, m["bus"]

    # the same nodes on one host, plaintext loopback: the same maps, bit for bit
    one = tmp_path / "one.yaml"
    one.write_text(yaml.safe_dump({**_one_host(), "session": "one"}))
    env = dict(os.environ, CI="1", IRMAP_STATE_DIR=str(tmp_path / "state-single"))
    single = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(one), "--out",
                             str(tmp_path / "single")], capture_output=True, text=True, timeout=240, env=env)
    assert single.returncode == 0, single.stdout + single.stderr
    for learner in ("classic", "nn"):
        assert (tmp_path / "base" / "maps" / f"{learner}.npz").read_bytes() == \
               (tmp_path / "single" / "maps" / f"{learner}.npz").read_bytes(), learner


def test_check_refuses_a_topology_that_cannot_run(tmp_path):
    from irmap.framework.errors import ManifestError
    from irmap.framework.manifest import load_manifest

    certs = tmp_path / "certs"
    init_certs(certs, ["base", "robot"])
    tls = {h: {"ca": str(certs / "ca.pem"), "cert": str(certs / f"{h}.pem"), "key": str(certs / f"{h}.key")}
           for h in ("base", "robot")}
    good = {"session": "t", "bus": {"credentials": str(certs / CREDENTIALS_FILE)},
            "hosts": {"base": {"role": "base", "listen": ["tls/10.0.0.1:7447"], "tls": tls["base"]},
                      "robot": {"role": "robot", "tls": tls["robot"]}},
            "nodes": {"sim": {"kind": "sim", "host": "robot", "config": {"world": str(REPO / "deploy/worlds/demo.yaml")}},
                      "grid": {"kind": "grid", "host": "base", "config": {"learners": ["classic"]}}}}

    def load(doc: dict, **kw):
        path = tmp_path / "m.yaml"
        path.write_text(yaml.safe_dump(doc))
        return load_manifest(path, **kw)

    assert load(good, host="robot").hosts["robot"].role == "robot"
    with pytest.raises(ManifestError, match="--host nope: no such host"):
        load(good, host="nope")
    cases = [
        (lambda d: d["nodes"]["grid"].pop("host"), "nodes.grid names no host"),
        (lambda d: d["nodes"]["grid"].update(host="edge"), "nodes.grid.host is 'edge'"),
        (lambda d: d["hosts"]["robot"].update(role="base"), "exactly one host of role base"),
        (lambda d: d["bus"].pop("credentials"), "needs bus.credentials"),
        (lambda d: d["hosts"]["robot"].pop("tls"), "a tls/ endpoint needs hosts.robot.tls"),
        (lambda d: d["hosts"]["base"].update(listen=["tcp/10.0.0.1:7447"]), "plaintext endpoint(s) off loopback"),
        (lambda d: d["hosts"]["robot"].update(listen=["tls/10.0.0.2:7447"]), "only the base host listens"),
    ]
    for mutate, want in cases:
        doc = json.loads(json.dumps(good))
        mutate(doc)
        with pytest.raises(ManifestError) as err:
            load(doc)
        assert want in str(err.value), (want, str(err.value))


def test_a_host_that_speaks_another_protocol_is_refused_and_told_which_side_to_upgrade():
    from irmap.framework.errors import LaunchError
    from irmap.framework.launcher import refuse_protocol
    from irmap.framework.messages import HostHello, schema_versions

    mine = HostHello(host="robot", irmap_version="0.1.0", schemas=schema_versions())
    refuse_protocol(mine, HostHello(host="base", irmap_version="0.1.0", schemas=schema_versions()))  # same: joins
    newer = {**schema_versions(), "irmap.Scan": 3}
    with pytest.raises(LaunchError) as err:
        refuse_protocol(mine, HostHello(host="base", irmap_version="0.2.0", schemas=newer))
    assert "upgrade host robot to irmap 0.2.0" in str(err.value) and "irmap.Scan: robot 2, base 3" in str(err.value)
    with pytest.raises(LaunchError, match="upgrade host base to irmap 0.3.0"):
        refuse_protocol(HostHello(host="edge", irmap_version="0.3.0", schemas=newer), mine.model_copy(
            update={"host": "base"}))


@pytest.mark.parametrize("transport", ["zenoh", "zeromq"])
def test_a_partition_of_the_edge_host_loses_nothing(hosts, tmp_path, transport):
    """The edge host's link goes down for 5 s mid-run, then up: every scan is still integrated once."""
    import threading

    world = str(REPO / "deploy/worlds/demo.yaml")
    one = {"session": "part", "nodes": {
        "sim": {"kind": "sim", "ends_session": True,
                "config": {"world": world, "duration_s": 10, "seed": 1, "realtime": True,
                           "consumers": ["classic", "grid"]}},
        "classic": {"kind": "classic"},
        "grid": {"kind": "grid", "config": {"learners": ["classic"], "world": world}}}}
    certificates(tmp_path / "certs")
    path = tmp_path / "part.yaml"
    path.write_text(yaml.safe_dump(distribute(one, tmp_path / "certs", REPO / "deploy", transport)))
    cut: dict[str, bool] = {}

    def partition() -> None:
        base_log, robot_log = tmp_path / "base.log", tmp_path / "robot.log"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "all 1 nodes alive" not in (
                base_log.read_text() if base_log.exists() else ""):
            time.sleep(0.1)
        time.sleep(2.0)  # the drive is under way
        link = f"{hosts.tag}e0"
        cut["down"] = subprocess.run(["ip", "-n", hosts.ns["base"], "link", "set", link, "down"]).returncode == 0
        cut["ran_at_down"] = "run over" not in robot_log.read_text()
        time.sleep(5.0)
        cut["ran_at_up"] = "run over" not in robot_log.read_text()
        cut["up"] = subprocess.run(["ip", "-n", hosts.ns["base"], "link", "set", link, "up"]).returncode == 0

    t = threading.Thread(target=partition, daemon=True)
    t.start()
    rcs = launch_hosts(hosts, path, tmp_path, timeout=240)
    t.join(timeout=30)
    assert cut == {"down": True, "ran_at_down": True, "ran_at_up": True, "up": True}, cut
    assert rcs == {"robot": 0, "edge": 0, "base": 0}, {h: (tmp_path / f"{h}.log").read_text() for h in rcs}
    s = json.loads((tmp_path / "base" / "metrics.json").read_text())["streams"]["classic"]
    # each scan integrated exactly once; a copy that arrived twice across the cut (live and replayed) is
    # counted and dropped, never integrated twice
    assert (s["scans_integrated"], s["scans_lost"]) == (625, 0), s


def _scans_per_s(robot_log: str) -> float:
    """The simulator's rate from its last line: "run over: N scans in T simulated s (W s wall)"."""
    import re

    n, wall = re.search(r"run over: (\d+) scans in [0-9.]+ simulated s \(([0-9.]+) s wall\)", robot_log).groups()
    return int(n) / float(wall)


def test_a_20_ms_robot_link_changes_the_pace_not_the_map(hosts, tmp_path):
    """The robot host reaches the base host through a relay that holds every chunk 20 ms each way (the kernel
    has no netem): the maps are bit for bit those of the direct link, only slower."""
    certs = tmp_path / "certs"
    certificates(certs)
    manifest = distribute(_one_host(), certs, REPO / "deploy")
    direct, delayed = tmp_path / "direct", tmp_path / "delayed"
    for out in (direct, delayed):
        out.mkdir()
    (direct / "m.yaml").write_text(yaml.safe_dump(manifest))
    manifest["hosts"]["robot"]["connect"] = ["tls/127.0.0.1:17447"]  # the relay, on the robot host's loopback
    (delayed / "m.yaml").write_text(yaml.safe_dump(manifest))
    assert launch_hosts(hosts, direct / "m.yaml", direct, timeout=240) == {"robot": 0, "edge": 0, "base": 0}
    relay = subprocess.Popen([*hosts.prefix("robot"), sys.executable, "-m", "irmap.deploy.netns", "--relay", "17447",
                              f"{LINKS['robot'][0]}:{PORT}", "0.020"])
    try:
        time.sleep(1.0)
        rcs = launch_hosts(hosts, delayed / "m.yaml", delayed, timeout=240)
    finally:
        relay.kill()
        relay.wait()
    assert rcs == {"robot": 0, "edge": 0, "base": 0}, (delayed / "robot.log").read_text()
    for learner in ("classic", "nn"):
        assert (direct / "base/maps" / f"{learner}.npz").read_bytes() == \
               (delayed / "base/maps" / f"{learner}.npz").read_bytes(), learner
    fast, slow = (_scans_per_s((d / "robot.log").read_text()) for d in (direct, delayed))
    print(f"scans/s: direct {fast:.0f}, 20 ms link {slow:.0f} (ratio {slow / fast:.2f})")
