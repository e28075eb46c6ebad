"""Authenticated by default: each session's router accepts only its own fresh credentials.

The intruder here is plain ``zenoh`` (it imports nothing of irmap): it knows the
protocol and reads the router's endpoint from the registry, as any local
process could, but has no credentials, or wrong ones.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest
from conftest import wait_until

from irmap.framework import codec
from irmap.framework.bus import AUTH_ENV, Bus, Credentials, resolve_listen
from irmap.framework.errors import BusError, LaunchError
from irmap.framework.messages import NodeStatus, Progress, liveliness_key, node_of
from irmap.framework.sessions import SessionEntry, find, register, state_dir

THIRDPARTY = Path(__file__).parent / "thirdparty"


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(THIRDPARTY), e.get("PYTHONPATH")]))
    return e


def launch(tmp_path: Path, manifest: str, *args: str, name: str = "m") -> tuple[subprocess.Popen, Path, Path]:
    path = tmp_path / f"{name}.yaml"
    path.write_text(textwrap.dedent(manifest))
    out, log = tmp_path / f"out-{name}", tmp_path / f"{name}.log"
    proc = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(path), "--out", str(out), *args],
                            stdout=log.open("w"), stderr=subprocess.STDOUT, env=env())
    return proc, out, log


def registered(session: str) -> SessionEntry | None:
    try:
        return find(session)
    except LaunchError:
        return None


def raw_conf(mode: str, endpoint: str, user: str | None = None, password: str | None = None):
    """A Zenoh configuration written with zenoh alone, as an intruder (or a foreign client) would."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


# -- the bus ---------------------------------------------------------------------------------------


#: how long a client the router refuses keeps trying (a refusal is the same at once or after 10 s)
REFUSED_WAIT_MS = 2000


def test_a_router_with_credentials_serves_only_clients_that_present_them(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the router's dictionary file goes
    creds = Credentials.fresh()
    endpoints = resolve_listen(["tcp/127.0.0.1:0"])
    with Bus.router(endpoints, auth=creds):
        assert list(tmp_path.iterdir()) == []  # the dictionary file is gone once the router is open
        with pytest.raises(BusError) as none:
            Bus.client(endpoints, connect_timeout_ms=REFUSED_WAIT_MS)
        assert "accepts only clients with the session's credentials" in str(none.value)
        assert "none were given" in str(none.value)
        with pytest.raises(BusError) as wrong:
            Bus.client(endpoints, auth=Credentials(creds.user, creds.password + "x"), connect_timeout_ms=REFUSED_WAIT_MS)
        assert creds.password not in str(wrong.value)
        with Bus.client(endpoints, auth=creds) as a, Bus.client(endpoints, auth=creds) as b:
            got: list[bytes] = []
            b.subscribe("irmap/a/k3/scan", lambda s: got.append(s.payload))
            time.sleep(0.3)
            for i in range(50):
                a.publish("irmap/a/k3/scan", bytes([i]), "application/octet-stream")
            wait_until(lambda: len(got) >= 50, what="50 samples")
            time.sleep(0.2)
            assert got == [bytes([i]) for i in range(50)]


def test_credentials_hide_the_password_and_leave_the_environment_when_taken(monkeypatch):
    creds = Credentials.fresh()
    assert len(creds.password) >= 43 and creds.password not in repr(creds) and creds.user in repr(creds)
    assert Credentials.fresh().password != creds.password
    monkeypatch.setenv(AUTH_ENV, creds.env()[AUTH_ENV])
    assert Credentials.take_from_env() == creds
    assert AUTH_ENV not in os.environ  # a process the node starts does not inherit them
    assert Credentials.take_from_env() is None
    with pytest.raises(BusError, match="bad user"):
        Credentials("a:b", "pw")


# -- the registry ----------------------------------------------------------------------------------


def entry(session: str = "s", **kw) -> SessionEntry:
    return SessionEntry(session, ["tcp/127.0.0.1:1"], os.getpid(), "/tmp/out", "m.yaml",
                        auth=Credentials.fresh().to_dict(), **kw)


def test_the_registry_is_created_private_and_its_entries_are_0600(tmp_path, monkeypatch):
    monkeypatch.setenv("IRMAP_STATE_DIR", str(tmp_path / "new" / "reg"))
    e = entry()
    path = register(e)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(state_dir().stat().st_mode) == 0o700
    assert json.loads(path.read_text())["auth"] == e.auth and find("s").credentials == e.credentials


def test_a_registry_open_to_others_is_made_private_and_one_of_another_user_refused(tmp_path, monkeypatch, caplog):
    reg = tmp_path / "reg"
    reg.mkdir()
    reg.chmod(0o755)
    monkeypatch.setenv("IRMAP_STATE_DIR", str(reg))
    with caplog.at_level(logging.WARNING, logger="irmap.framework.sessions"):
        register(entry())
    assert stat.S_IMODE(reg.stat().st_mode) == 0o700
    assert [r.getMessage() for r in caplog.records] == [
        f"the session registry {reg} was open to others (mode 755); it holds session credentials: made it 0700"]
    me = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: me + 1)
    with pytest.raises(LaunchError) as err:
        find("s")
    assert f"the session registry {reg} belongs to uid {me}, not to you (uid {me + 1})" in str(err.value)
    assert "IRMAP_STATE_DIR" in str(err.value)


def test_a_joining_launcher_takes_the_sessions_credentials_and_registers_beside_it(tmp_path, monkeypatch):
    from irmap.framework.sessions import credentials_for

    monkeypatch.setenv("IRMAP_STATE_DIR", str(tmp_path / "reg"))
    with pytest.raises(LaunchError) as none:
        credentials_for("s", ["tcp/127.0.0.1:1"])
    assert "no session named 's' is registered on this machine" in str(none.value)
    assert "--only" in str(none.value) and "another machine" in str(none.value)
    first = entry()
    register(first)
    creds, joins = credentials_for("s", ["tcp/127.0.0.1:1"])
    assert joins and creds == first.credentials
    fresh, joins = credentials_for("t", [])
    assert not joins and fresh != creds
    second = SessionEntry("s", ["tcp/127.0.0.1:2"], os.getppid(), "/tmp/b", "m.yaml", auth=creds.to_dict(),
                          joined=True)
    assert register(second).name == f"s@{os.getppid()}.json"
    assert find("s").endpoints == ["tcp/127.0.0.1:1"]  # the first launcher's entry
    assert find(None).session == "s"  # one session, in two parts


# -- a running session -----------------------------------------------------------------------------

SESSION = """\
    session: auth1
    nodes:
      ticker: {kind: ticker, config: {rate_hz: 20, wait_for: counter}}
      counter: {kind: counter}
"""


def test_an_intruder_without_the_credentials_gets_nothing_and_injects_nothing(tmp_path):
    import zenoh

    proc, out, log = launch(tmp_path, SESSION)
    try:
        entry = wait_until(lambda: registered("auth1"), what="session registered")
        path = state_dir() / "auth1.json"
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(state_dir().stat().st_mode) == 0o700
        raw = json.loads(path.read_text())
        endpoint, user, password = raw["endpoints"][0], raw["auth"]["user"], raw["auth"]["password"]
        with Bus.client(entry.endpoints, auth=entry.credentials) as insider:
            wait_until(lambda: {"ticker", "counter"} <= {node_of(k) for k in insider.alive(liveliness_key("auth1"))},
                       what="both nodes alive")
            # a client without credentials, or with wrong ones, cannot open its session at all
            for who, pw in ((None, None), (user, password[:-1] + ("A" if password[-1] != "A" else "B")),
                            ("intruder", password)):
                with pytest.raises(zenoh.ZError):
                    zenoh.open(raw_conf("client", endpoint, who, pw))
            # a peer opens even when it reaches no one: it hears nothing and is heard by no one
            seen_inside: list[str] = []
            insider.subscribe("irmap/auth1/t/progress/intruder", lambda s: seen_inside.append(s.key))
            heard_inside: list[str] = []
            insider.subscribe("irmap/auth1/t/progress/ticker", lambda s: heard_inside.append(s.key))
            payload, encoding = codec.encode(Progress(robot="t", node="intruder", seq=1))
            with zenoh.open(raw_conf("peer", endpoint)) as intruder:
                heard: list[str] = []
                for pattern in ("irmap/auth1/**", NodeStatus.key_pattern("auth1")):
                    intruder.declare_subscriber(pattern, lambda s: heard.append(str(s.key_expr)))
                token = intruder.liveliness().declare_token("irmap/auth1/@node/grid2")
                for i in range(20):
                    intruder.put("irmap/auth1/t/progress/intruder", payload, encoding=encoding)
                time.sleep(2.0)
                # (a session hears its own puts: those 20, and nothing else)
                assert [k for k in heard if not k.endswith("/intruder")] == [] and len(heard) == 20
                assert len(heard_inside) > 0  # the session was ticking meanwhile
                # no grid2 (a liveliness query is asked until it answers: one may come back empty on a loaded machine)
                wait_until(lambda: [node_of(k) for k in insider.alive(liveliness_key("auth1"))] == ["counter", "ticker"],
                           what="the session's two nodes, and no grid2")
                token.undeclare()
            # the same intruder, given the registry's credentials, is a client like the nodes (the control)
            with zenoh.open(raw_conf("client", endpoint, user, password)) as member:
                got: list[str] = []
                member.declare_subscriber("irmap/auth1/t/progress/*", lambda s: got.append(str(s.key_expr)))
                member_token = member.liveliness().declare_token("irmap/auth1/@node/member")
                time.sleep(0.3)
                for i in range(5):
                    mine, _ = codec.encode(Progress(robot="t", node="member", seq=i))
                    member.put("irmap/auth1/t/progress/member", mine, encoding=encoding)
                wait_until(lambda: len(got) >= 10, what="samples for a client with credentials")
                wait_until(lambda: [node_of(k) for k in insider.alive(liveliness_key("auth1"))]
                           == ["counter", "member", "ticker"], what="the member's token")
                member_token.undeclare()
            assert seen_inside == []
            # `irmap nodes` finds the session and its credentials in the registry
            nodes = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "nodes"], capture_output=True, text=True,
                                   timeout=60, env=env())
            assert nodes.returncode == 0, nodes.stderr
            assert "session auth1: 2 live node(s)" in nodes.stdout
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60)
    text = log.read_text()
    assert rc == 0, text
    metrics = json.loads((out / "metrics.json").read_text())
    counted = metrics["nodes"]["counter"]["counted"]
    assert sorted(counted) == ["member", "ticker"] and counted["member"] == 5 and counted["ticker"] > 0
    assert metrics["nodes"]["counter"]["rejected"] == {}
    # the password is in no file of the output folder, and in no log line
    files = [f for f in out.rglob("*") if f.is_file()] + [log]
    assert len(files) > 3 and any(f.parent.name == ".run" for f in files)
    assert [f for f in files if password.encode() in f.read_bytes()] == []
    assert [f for f in files if user.encode() in f.read_bytes()] == []
    assert not (state_dir() / "auth1.json").exists()


SPLIT = """\
    session: split2
    nodes:
      ticker:
        kind: ticker
        ends_session: true
        config: {count: 60, rate_hz: 300, wait_for: counter, linger_s: 0.5}
      counter: {kind: counter}
"""


def test_a_second_launcher_joins_with_the_first_ones_credentials(tmp_path):
    from irmap.framework.bus import free_port

    port = free_port()
    a, out_a, log_a = launch(tmp_path, SPLIT, "--only", "counter", "--set", f"bus.listen=[tcp/127.0.0.1:{port}]",
                             name="a")
    b = None
    try:
        first = wait_until(lambda: registered("split2"), what="launcher A")
        b, out_b, log_b = launch(tmp_path, SPLIT, "--only", "ticker", "--set", f"bus.connect=[tcp/127.0.0.1:{port}]",
                                 name="b")
        joined = wait_until(lambda: list(state_dir().glob("split2@*.json")), what="launcher B registered")
        assert [p.name for p in joined] == [f"split2@{b.pid}.json"]
        entry_b = json.loads(joined[0].read_text())
        assert entry_b["joined"] is True and entry_b["auth"] == first.auth
        assert stat.S_IMODE(joined[0].stat().st_mode) == 0o600
        assert b.wait(timeout=90) == 0, log_b.read_text()
        assert a.wait(timeout=60) == 0, log_a.read_text()
    finally:
        for p in (a, b):
            if p is not None and p.poll() is None:
                p.kill()
    assert json.loads((out_b / "metrics.json").read_text())["nodes"]["ticker"]["ticks"] == 60
    assert json.loads((out_a / "metrics.json").read_text())["nodes"]["counter"]["counted"] == {"ticker": 60}
    password = first.auth["password"].encode()
    assert [f for f in [*out_a.rglob("*"), *out_b.rglob("*"), log_a, log_b]
            if f.is_file() and password in f.read_bytes()] == []


def test_a_launcher_that_joins_a_session_not_registered_here_says_what_to_do(tmp_path):
    proc, out, log = launch(tmp_path, SPLIT, "--only", "ticker", "--set", "bus.connect=[tcp/127.0.0.1:9]",
                            name="orphan")
    assert proc.wait(timeout=60) == 2
    text = log.read_text()
    assert "no session named 'split2' is registered on this machine" in text and "--only" in text
    assert "Traceback" not in text and not out.exists()
