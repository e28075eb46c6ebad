"""TLS with mutual authentication: ``irmap certs init``, real Zenoh links that refuse a peer without a
certificate of the session CA, manifests that refuse plaintext off loopback and readable keys, and a
whole session over TLS."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from irmap.framework.bus import Bus, free_port
from irmap.framework.errors import ManifestError
from irmap.framework.manifest import load_manifest
from irmap.framework.tls import init_certs

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    base = tmp_path_factory.mktemp("tls")
    return init_certs(base / "session", ["base", "robot"]), init_certs(base / "other", ["robot"])


def _client_conf(port: int, tls) -> zenoh.Config:
    """A client that gives up after 2 s (the Bus's clients retry for 10)."""
    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([f"tls/localhost:{port}"]))
    c.insert_json5("connect/timeout_ms", "2000")
    if tls is not None:
        tls.insert_into(c)
    return c


def test_certs_init_keeps_every_key_its_owners_and_overwrites_nothing(tmp_path):
    out = tmp_path / "c"
    r = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "certs", "init", str(out), "--host",
                        "base=10.0.0.1,base.lab", "--host", "robot"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in out.iterdir()}
    assert {n: m for n, m in modes.items() if n.endswith(".key")} == {"ca.key": 0o600, "base.key": 0o600,
                                                                      "robot.key": 0o600}
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((out / "base.pem").read_bytes())
    alt = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"base", "localhost", "base.lab"} <= set(alt.get_values_for_type(x509.DNSName))
    assert {str(a) for a in alt.get_values_for_type(x509.IPAddress)} >= {"10.0.0.1", "127.0.0.1"}
    before = (out / "ca.key").read_bytes()
    again = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "certs", "init", str(out), "--host", "x"],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "holds a session CA already" in again.stderr and again.stdout == ""
    assert (out / "ca.key").read_bytes() == before


def test_a_tls_router_admits_the_session_ca_s_hosts_only(certs):
    session, other = certs
    port = free_port("127.0.0.1")
    got = []
    with Bus.router([f"tls/localhost:{port}"], tls=session["base"]) as router:
        router.subscribe("t/**", lambda s: got.append(s.payload))
        with Bus.client([f"tls/localhost:{port}"], tls=session["robot"]) as ok:
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:
                ok.publish("t/ok", b"from robot", "text/plain")
                time.sleep(0.2)
        assert got and got[0] == b"from robot"
        n = len(got)
        # no certificate, or one another CA signed: refused at the handshake, nothing delivered
        for label, tls in (("no certificate", None), ("another CA's", other["robot"])):
            conf = _client_conf(port, tls)
            if tls is None:
                conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(session["robot"].ca)))
            with pytest.raises(Exception, match="Unable to connect"):
                zenoh.open(conf)
        time.sleep(0.3)
        assert len(got) == n


def _manifest(tmp_path: Path, bus: dict) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(json.dumps({"session": "tls", "bus": bus, "nodes": {"sim": {
        "kind": "sim", "ends_session": True,
        "config": {"world": str(REPO / "deploy/worlds/demo.yaml"), "duration_s": 2, "consumers": ["classic", "grid"]}},
        "classic": {"kind": "classic"},
        "grid": {"kind": "grid", "config": {"learners": ["classic"]}}}}))
    return path


def test_a_manifest_refuses_plaintext_off_loopback_tls_without_files_and_a_readable_key(tmp_path, certs):
    session, _ = certs
    with pytest.raises(ManifestError, match=r"plaintext endpoint\(s\) off loopback: tcp/0.0.0.0:7447"):
        load_manifest(_manifest(tmp_path, {"listen": ["tcp/0.0.0.0:7447"]}))
    load_manifest(_manifest(tmp_path, {"listen": ["tcp/0.0.0.0:7447"], "allow_plaintext": True}))
    with pytest.raises(ManifestError, match="a tls/ endpoint needs bus.tls"):
        load_manifest(_manifest(tmp_path, {"listen": ["tls/localhost:0"]}))
    f = session["base"]
    tls = {"ca": str(f.ca), "cert": str(f.cert), "key": str(f.key)}
    load_manifest(_manifest(tmp_path, {"listen": ["tls/0.0.0.0:0"], "tls": tls}))
    leaky = tmp_path / "leaky.key"
    leaky.write_bytes(f.key.read_bytes())
    os.chmod(leaky, 0o644)
    with pytest.raises(ManifestError) as err:
        load_manifest(_manifest(tmp_path, {"listen": ["tls/localhost:0"], "tls": {**tls, "key": str(leaky)}}))
    assert "others may read this private key (mode 0644)" in str(err.value) and f"chmod 600 {leaky}" in str(err.value)
    assert "m.yaml:1 bus.tls.key" in str(err.value)


def test_a_session_over_tls_loses_nothing(tmp_path, certs):
    session, _ = certs
    f = session["base"]
    path = _manifest(tmp_path, {"listen": ["tls/localhost:0"],
                                "tls": {"ca": str(f.ca), "cert": str(f.cert), "key": str(f.key)}})
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(path), "--out", str(out)],
                       capture_output=True, text=True, timeout=180, env=dict(os.environ, CI="1"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "on tls/localhost:" in r.stdout and "scans published 125; classic: integrated 125, lost 0" in r.stdout


def test_a_learner_publishing_under_a_shared_stream_name_may_put_and_serve_it():
    """Learner nodes of several robots name their stream alike (config ``learner``): their host may put it,
    for its own nodes' robots only (the other robot's stream of that name may be on another host)."""
    from irmap.framework.acl import host_rules

    rules = host_rules("s", "edge", ["nn_a", "nn_b"], ["k3a/nn", "k3b/nn"])
    assert rules["put"][-4:] == ["irmap/s/*/ism/nn_a", "irmap/s/*/ism/nn_b", "irmap/s/k3a/ism/nn", "irmap/s/k3b/ism/nn"]
    assert "irmap/s/@replay/k3a/ism/nn" in rules["reply"] and "irmap/s/*/swap/nn_a/commit" in rules["reply"]
    assert "irmap/s/*/ism/nn" not in rules["put"]
    assert "irmap/s/*/swap/nn/commit" not in rules["reply"]  # a swap names the node


def test_access_control_lets_a_host_send_only_its_roles_keys(tmp_path):
    """Deny by default: a valid certificate of the robot host cannot forge a learner's patches or a base node's
    status, nor subscribe to the maps; the edge host may publish its own learner's patches only."""
    from irmap.framework.acl import access_control

    made = init_certs(tmp_path / "c", ["base", "robot", "edge"])
    acl = access_control("s", {"base": "base", "robot": "robot", "edge": "edge"},
                         {"base": ["grid"], "robot": ["sim"], "edge": ["nn"]})
    port = free_port("127.0.0.1")
    ep = [f"tls/localhost:{port}"]
    got: list[str] = []
    robot_saw: list[str] = []
    with Bus.router(ep, tls=made["base"], acl=acl) as router, Bus.client(ep, tls=made["base"]) as base, \
            Bus.client(ep, tls=made["robot"]) as robot, Bus.client(ep, tls=made["edge"]) as edge:
        base.subscribe("irmap/s/**", lambda smp: got.append(smp.key))
        base.subscribe("irmap/s/@status/*", lambda smp: got.append(smp.key))
        robot.subscribe("irmap/s/k3/map/*", lambda smp: robot_saw.append(smp.key))
        time.sleep(1.0)
        for _ in range(3):
            robot.publish("irmap/s/k3/scan", b"a scan", "text/plain")          # its own: delivered
            robot.publish("irmap/s/k3/ism/nn", b"forged patch", "text/plain")  # a learner's: dropped
            robot.publish("irmap/s/@status/grid", b"forged", "text/plain")     # a base node's: dropped
            edge.publish("irmap/s/k3/ism/nn", b"a patch", "text/plain")         # its own learner's: delivered
            edge.publish("irmap/s/k3/ism/classic", b"not its node", "text/plain")
            edge.publish("irmap/s/k3/scan", b"forged scan", "text/plain")
            base.publish("irmap/s/k3/map/nn", b"a map", "text/plain")           # the robot may not see it
            time.sleep(0.3)
        time.sleep(0.5)
        assert router is not None
    assert sorted(set(got)) == ["irmap/s/k3/ism/nn", "irmap/s/k3/map/nn", "irmap/s/k3/scan"], got
    assert got.count("irmap/s/k3/scan") == 3 and got.count("irmap/s/k3/ism/nn") == 3  # the edge's, not the robot's
    assert robot_saw == []


AUDIT_SCRIPT = r'''
import json, sys, time
from pathlib import Path
from irmap.framework.acl import DenialAudit, access_control
from irmap.framework.bus import Bus
from irmap.framework.tls import init_certs

folder, port = Path(sys.argv[1]), int(sys.argv[2])
made = init_certs(folder, ["base", "robot"])
acl = access_control("s", {"base": "base", "robot": "robot"}, {"base": ["grid"], "robot": ["sim"]})
audit = DenialAudit(lambda host, message, key: f"REFUSED {host} {message} {key}").start()
ep = [f"tls/localhost:{port}"]
got = []
with Bus.router(ep, tls=made["base"], acl=acl) as router, Bus.client(ep, tls=made["robot"]) as robot:
    router.subscribe("irmap/s/**", lambda smp: got.append(smp.key))
    router.subscribe("irmap/s/@status/*", lambda smp: got.append(smp.key))
    time.sleep(1.0)
    for _ in range(5):
        robot.publish("irmap/s/k3/ism/nn", b"forged patch", "text/plain")
    for _ in range(2):
        robot.publish("irmap/s/@status/grid", b"forged status", "text/plain")
    for _ in range(3):
        robot.publish("irmap/s/k3/scan", b"its own", "text/plain")
    print("a line of python on stdout", flush=True)
    deadline = time.monotonic() + 10
    while got.count("irmap/s/k3/scan") < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
audit.stop()
print("RESULT " + json.dumps({"counts": audit.counts(), "delivered": sorted(got)}))
'''


def test_what_access_control_refuses_is_counted_per_host_message_and_key(tmp_path):
    """The router's refusals, read from Zenoh's own decisions: counted exactly, said once per kind, and the
    process's other output passes through (a process of its own: Zenoh's log is set once per process)."""
    done = subprocess.run([sys.executable, "-c", AUDIT_SCRIPT, str(tmp_path / "c"), str(free_port("127.0.0.1"))],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env={k: v for k, v in os.environ.items() if k != "RUST_LOG"})
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.split("RESULT ", 1)[1])
    assert out["delivered"] == ["irmap/s/k3/scan"] * 3
    assert out["counts"] == {"robot": {"put irmap/s/k3/ism/nn": 5, "put irmap/s/@status/grid": 2}}
    said = [line for line in done.stdout.splitlines() if line.startswith("REFUSED")]
    assert sorted(said) == ["REFUSED robot Put irmap/s/@status/grid", "REFUSED robot Put irmap/s/k3/ism/nn"]
    assert "a line of python on stdout" in done.stdout
    assert "access_control" not in done.stdout + done.stderr  # Zenoh's decisions are the audit's, not the user's


LAGGING_AUDIT_SCRIPT = r'''
import os, sys, time
from irmap.framework.acl import DenialAudit

DECISION = b"\x1b[2m2026-12-21T14:34:36.670322Z\x1b[0m TRACE zenoh::net::routing::interceptor::access_control: Using cached result: 0a1b2c3d is unauthorized to Put (ingress) on irmap/s/k3/ism/nn\n"

def slow(host, message, key):  # a pump that lags behind the log, as on a loaded machine
    time.sleep(float(sys.argv[1]))
    return f"REFUSED {host} {message} {key}"

audit = DenialAudit(slow).start()
os.write(1, b"a line Zenoh cuts into")  # as an unbuffered print writes: its text, then its newline apart
os.write(1, DECISION)
os.write(1, b"\n")
os.write(1, b"written before stop\n")
audit.stop(timeout=None if sys.argv[2] == "None" else float(sys.argv[2]))
print("COUNTS", audit.counts(), flush=True)
'''


@pytest.mark.parametrize("lag, timeout, passed", [(6.0, None, True), (1.5, 0.2, False)])
def test_the_audit_stops_after_its_pump_has_read_what_was_written_before(lag, timeout, passed):
    """Zenoh's log reaches the audit's pump through a pipe; a pump that lags (6 s here, longer than the 5 s
    it was once given) still counts and passes on every line written before stop(), a line a Zenoh record cut
    into included (whole, after the refusal); one that outlasts the wait is said on standard error, not
    silently cut short."""
    args = [str(lag), "None" if timeout is None else str(timeout)]
    done = subprocess.run([sys.executable, "-c", LAGGING_AUDIT_SCRIPT, *args], capture_output=True, text=True, timeout=60,
                          env={k: v for k, v in os.environ.items() if k != "RUST_LOG"})
    assert done.returncode == 0, done.stderr
    if passed:
        lines = done.stdout.splitlines()
        assert lines[:3] == ["REFUSED 0a1b2c3d Put irmap/s/k3/ism/nn", "a line Zenoh cuts into",
                             "written before stop"], done.stdout
        assert lines[3] == "COUNTS {'0a1b2c3d': {'put irmap/s/k3/ism/nn': 1}}"
        assert "audit had not read" not in done.stderr
    else:
        assert "the access-control audit had not read all of Zenoh's log after 0.2 s" in done.stderr
