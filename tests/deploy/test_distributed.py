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

from irmap.framework.tls import CREDENTIALS_FILE, init_certs

REPO = Path(__file__).resolve().parents[2]
#: 10.231.1.0/30 joins base and robot, 10.231.2.0/30 base and edge
LINKS = {"robot": ("10.231.1.1", "10.231.1.2"), "edge": ("10.231.2.1", "10.231.2.2")}
PORT = 7447
DURATION_S = 3  # 188 scans


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


@pytest.fixture
def hosts():
    """Three namespaces, base linked to robot and to edge; removed afterwards, even when the test fails."""
    tag = f"irm{os.getpid() % 100000}"
    ns = {h: f"{tag}{h[0]}" for h in ("base", "robot", "edge")}
    if os.geteuid() != 0 or _ip("netns", "add", ns["base"], check=False).returncode != 0:
        pytest.skip("cannot create network namespaces here (needs root and ip netns)")
    try:
        for h in ("robot", "edge"):
            _ip("netns", "add", ns[h])
        for n in ns.values():
            _ip("-n", n, "link", "set", "lo", "up")
        for h, (base_ip, host_ip) in LINKS.items():
            a, b = f"{tag}{h[0]}0", f"{tag}{h[0]}1"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", ns["base"])
            _ip("link", "set", b, "netns", ns[h])
            _ip("-n", ns["base"], "addr", "add", f"{base_ip}/30", "dev", a)
            _ip("-n", ns[h], "addr", "add", f"{host_ip}/30", "dev", b)
            _ip("-n", ns["base"], "link", "set", a, "up")
            _ip("-n", ns[h], "link", "set", b, "up")
        yield ns
    finally:
        for n in ns.values():
            subprocess.run(["ip", "netns", "pids", n], capture_output=True)  # nothing should be left; del kills links
            _ip("netns", "del", n, check=False)


def _nodes(with_hosts: bool) -> dict:
    world = str(REPO / "deploy/worlds/demo.yaml")
    nodes = {
        "sim": {"kind": "sim", "ends_session": True, "host": "robot",
                "config": {"world": world, "duration_s": DURATION_S, "seed": 1,
                           "consumers": ["classic", "nn", "grid"]}},
        "classic": {"kind": "classic", "host": "edge",
                    "config": {"range_model": str(REPO / "deploy/range_model.json")}},
        "nn": {"kind": "onnx_learner", "host": "edge",
               "config": {"model": str(REPO / "learners_onnx/models/nn.onnx")}},
        "grid": {"kind": "grid", "host": "base", "config": {"learners": ["classic", "nn"], "world": world}},
    }
    if not with_hosts:
        for spec in nodes.values():
            del spec["host"]
    return nodes


def _launch(cmd_prefix: list[str], manifest: Path, out: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, CI="1", IRMAP_STATE_DIR=str(out.parent / f"state-{out.name}"))
    log = (out.parent / f"{out.name}.log").open("w")
    return subprocess.Popen([*cmd_prefix, sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest),
                             "--out", str(out), *extra], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=out.parent)


def test_three_hosts_over_tls_map_exactly_as_one_host(hosts, tmp_path):
    certs = tmp_path / "certs"
    init_certs(certs, ["base", "robot", "edge"],
               names={"base": [b for b, _ in LINKS.values()], "robot": [LINKS["robot"][1]],
                      "edge": [LINKS["edge"][1]]})
    tls = {h: {"ca": str(certs / "ca.pem"), "cert": str(certs / f"{h}.pem"), "key": str(certs / f"{h}.key")}
           for h in ("base", "robot", "edge")}
    manifest = {
        "session": "three",
        "bus": {"credentials": str(certs / CREDENTIALS_FILE)},
        "hosts": {
            "base": {"role": "base", "listen": [f"tls/{b}:{PORT}" for b, _ in LINKS.values()], "tls": tls["base"]},
            "robot": {"role": "robot", "connect": [f"tls/{LINKS['robot'][0]}:{PORT}"], "tls": tls["robot"]},
            "edge": {"role": "edge", "connect": [f"tls/{LINKS['edge'][0]}:{PORT}"], "tls": tls["edge"]},
        },
        "nodes": _nodes(with_hosts=True),
    }
    path = tmp_path / "three.yaml"
    path.write_text(yaml.safe_dump(manifest))
    check = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "check", str(path)], capture_output=True,
                           text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
    procs = {}
    try:
        # any order: the robot and edge hosts come up first and wait for the base host's router
        for h in ("robot", "edge", "base"):
            procs[h] = _launch(["ip", "netns", "exec", hosts[h]], path, tmp_path / h, "--host", h)
            time.sleep(1.0)
        rcs = {h: p.wait(timeout=240) for h, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    logs = {h: (tmp_path / f"{h}.log").read_text() for h in procs}
    assert rcs == {"robot": 0, "edge": 0, "base": 0}, logs
    m = json.loads((tmp_path / "base" / "metrics.json").read_text())
    for learner in ("classic", "nn"):
        s = m["streams"][learner]
        assert (s["scans_integrated"], s["scans_lost"], s["scans_duplicated"]) == (188, 0, 0), s

    # the same nodes on one host, plaintext loopback: the same maps, bit for bit
    one = tmp_path / "one.yaml"
    one.write_text(yaml.safe_dump({"session": "one", "nodes": _nodes(with_hosts=False)}))
    single = _launch([], one, tmp_path / "single")
    assert single.wait(timeout=240) == 0, (tmp_path / "single.log").read_text()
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
