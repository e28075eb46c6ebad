"""The launcher with real processes over real Zenoh: restarts, failures, isolation, clean stops.

The node kinds come from ``thirdparty/``: a plugin package outside this repo's
distribution, found through its own ``irmap.nodes`` entry points, exactly as a
user's package would be.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import wait_until

from irmap.framework import codec
from irmap.framework.bus import Bus
from irmap.framework.errors import DecodeError
from irmap.framework.messages import NodeStatus, Progress, liveliness_key
from irmap.framework.sessions import find

THIRDPARTY = Path(__file__).parent / "thirdparty"


def env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(THIRDPARTY), e.get("PYTHONPATH")]))
    return e


def launch(tmp_path: Path, manifest: str, *args: str, name: str = "m",
           state_dir: Path | None = None) -> tuple[subprocess.Popen, Path, Path]:
    path = tmp_path / f"{name}.yaml"
    path.write_text(textwrap.dedent(manifest))
    out = tmp_path / f"out-{name}"
    log = open(tmp_path / f"{name}.log", "w")
    e = env()
    if state_dir is not None:
        e["IRMAP_STATE_DIR"] = str(state_dir)
    proc = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(path), "--out", str(out), *args],
                            stdout=log, stderr=subprocess.STDOUT, env=e)
    return proc, out, tmp_path / f"{name}.log"


def running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


class Watcher:
    """A bus client on a running session that keeps the latest NodeStatus per node."""

    def __init__(self, session: str):
        entry = wait_until(lambda: _try_find(session), what=f"session {session} registered")
        self.session = session
        self.bus = Bus.client(entry.endpoints, auth=entry.credentials)
        self.status: dict[str, NodeStatus] = {}
        self.bus.subscribe(NodeStatus.key_pattern(session), self._on)

    def _on(self, sample) -> None:
        try:
            msg = codec.decode(sample.payload, sample.encoding)
        except DecodeError:
            return
        self.status[msg.node] = msg

    def alive(self) -> set[str]:
        return {k.rsplit("/", 1)[-1] for k in self.bus.alive(liveliness_key(self.session), timeout=1.0)}

    def pid(self, node: str) -> int:
        return wait_until(lambda: self.status.get(node) and self.status[node].pid, what=f"status of {node}")

    def close(self) -> None:
        self.bus.close()


def _try_find(session: str):
    try:
        return find(session)
    except Exception:
        return None


def stop(proc: subprocess.Popen, sig=signal.SIGINT, timeout=30) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    return proc.wait(timeout=timeout)


def test_a_node_killed_with_sigkill_is_restarted(tmp_path):
    proc, out, log = launch(tmp_path, """\
        session: restart1
        nodes:
          victim:
            kind: crasher
            restart: {policy: on-failure, max_restarts: 3, window_s: 60, backoff_s: 0.1}
    """)
    w = Watcher("restart1")
    try:
        first = w.pid("victim")
        os.kill(first, signal.SIGKILL)
        second = wait_until(lambda: w.status["victim"].pid != first and w.status["victim"].pid, what="restarted victim")
        assert running(second) and not running(first)
        assert "victim" in wait_until(w.alive, what="victim alive again")
    finally:
        w.close()
        rc = stop(proc)
    assert rc == 0, log.read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["nodes"]["victim"]["restarts"] == 1
    assert metrics["nodes"]["victim"]["exit_codes"][0] == -signal.SIGKILL
    assert "restarting in 0.10 s" in log.read_text()


def test_a_failed_node_without_restart_fails_the_session(tmp_path):
    proc, out, log = launch(tmp_path, """\
        session: fail1
        nodes:
          idle: {kind: crasher}
          bad: {kind: crasher, config: {after_s: 0.5, code: 3}}
    """)
    rc = proc.wait(timeout=60)
    text = log.read_text()
    assert rc == 1, text
    assert "bad failed (code 3)" in text and "session failed: bad" in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["nodes"]["bad"]["exit_codes"] == [3]
    assert metrics["nodes"]["idle"]["exit_codes"] == [0]  # stopped cleanly by SIGTERM


def test_restarts_are_bounded_within_the_window(tmp_path):
    proc, out, log = launch(tmp_path, """\
        session: flappy
        nodes:
          flap:
            kind: crasher
            restart: {policy: always, max_restarts: 2, window_s: 60, backoff_s: 0.05}
            config: {after_s: 0.2, code: 0}
    """)
    rc = proc.wait(timeout=90)
    assert rc == 1, log.read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["nodes"]["flap"]["restarts"] == 2
    assert metrics["nodes"]["flap"]["exit_codes"] == [0, 0, 0]


TWO = """\
    session: iso
    nodes:
      ticker:
        kind: ticker
        ends_session: true
        config: {count: 150, rate_hz: 300, wait_for: counter, linger_s: 0.5}
      counter: {kind: counter}
"""


def test_two_sessions_on_one_machine_do_not_mix(tmp_path):
    """Even under the same session name (two registries, as two users would have), the buses stay apart."""
    a, out_a, log_a = launch(tmp_path, TWO, name="a", state_dir=tmp_path / "user-a")
    b, out_b, log_b = launch(tmp_path, TWO.replace("count: 150", "count: 90"), name="b", state_dir=tmp_path / "user-b")
    assert a.wait(timeout=90) == 0, log_a.read_text()
    assert b.wait(timeout=90) == 0, log_b.read_text()
    ma = json.loads((out_a / "metrics.json").read_text())
    mb = json.loads((out_b / "metrics.json").read_text())
    for m, n, log in ((ma, 150, log_a), (mb, 90, log_b)):
        nodes = m["nodes"]
        assert (nodes["ticker"]["ticks"], nodes["counter"]["counted"]) == (n, {"ticker": n}), log.read_text()


def test_same_session_name_twice_is_refused(tmp_path):
    a, _, log_a = launch(tmp_path, "session: dup\nnodes:\n  idle: {kind: crasher}\n", name="a")
    try:
        wait_until(lambda: _try_find("dup"), what="first session")
        b, _, log_b = launch(tmp_path, "session: dup\nnodes:\n  idle: {kind: crasher}\n", name="b")
        assert b.wait(timeout=60) == 2
        assert "already running" in log_b.read_text() and "--session" in log_b.read_text()
    finally:
        assert stop(a) == 0, log_a.read_text()


def _children_of_session(w: Watcher, names: list[str]) -> list[int]:
    wait_until(lambda: set(names) <= w.alive(), what="all nodes alive")
    return [w.pid(n) for n in names]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["ctrl-c", "launcher-killed"])
def test_stopping_the_launcher_leaves_no_process_behind(tmp_path, sig):
    proc, out, log = launch(tmp_path, """\
        session: clean
        nodes:
          ticker: {kind: ticker, config: {rate_hz: 50}}
          counter: {kind: counter}
          idle: {kind: crasher}
    """)
    w = Watcher("clean")
    try:
        pids = _children_of_session(w, ["ticker", "counter", "idle"])
    finally:
        w.close()
    assert all(running(p) for p in pids)
    rc = stop(proc, sig)
    try:
        wait_until(lambda: not any(running(p) for p in pids), timeout=20, what="children gone")
    except AssertionError:
        states = {p: Path(f"/proc/{p}/status").read_text().splitlines()[:3] for p in pids if running(p)}
        raise AssertionError(f"still running: {states}\n{log.read_text()}") from None
    if sig == signal.SIGINT:
        assert rc == 0, log.read_text()
        assert json.loads((out / "metrics.json").read_text())["nodes"]["counter"]["counted"]["ticker"] > 0
        assert "SIGINT: stopping the session" in log.read_text()
    else:
        # the nodes wrote their parts as they stopped; the next irmap call reaps the stale entry and merges them
        assert not (out / "metrics.json").exists()
        from irmap.framework.sessions import running as live

        assert live() == []
        merged = json.loads((out / "metrics.json").read_text())
        assert merged["launcher"] == {"pid": proc.pid, "killed": True}
        assert merged["nodes"]["counter"]["counted"]["ticker"] > 0


def test_bad_payloads_are_counted_and_dropped_while_the_node_goes_on(tmp_path):
    proc, out, log = launch(tmp_path, """\
        session: garbage
        nodes:
          counter: {kind: counter}
    """)
    w = Watcher("garbage")
    try:
        wait_until(lambda: "counter" in w.alive(), what="counter alive")
        key = Progress.key_pattern("garbage", robot="t").replace("*", "evil")
        good = Progress(robot="t", node="evil", seq=1)
        payload, encoding = codec.encode(good)
        bad = [(b"\xc1", encoding), (payload, "application/json"), (payload[:-3], encoding),
               (payload, "application/msgpack;irmap.Progress/9"), (codec.encode(good)[0][:5], encoding)]
        for i in range(10):
            for p, e in bad:
                w.bus.publish(key, p, e)
            w.bus.publish(key, codec.encode(Progress(robot="t", node="evil", seq=i))[0], encoding)
        st = wait_until(lambda: w.status.get("counter") if w.status.get("counter") and
                        w.status["counter"].received + w.status["counter"].rejected >= 60 else None,
                        what="counter status")
        assert st.rejected == 50 and st.received == 10 and st.extra["counted"] == 10
        wait_until(lambda: "counter" in w.alive(), what="counter alive")
    finally:
        w.close()
        rc = stop(proc)
    assert rc == 0
    text = log.read_text()
    assert "dropped a bad payload" in text and "Traceback" not in text
    metrics = json.loads((out / "metrics.json").read_text())
    counter = metrics["nodes"]["counter"]
    assert counter["counted"] == {"evil": 10} and counter["rejected"] == {"decode": 50}


def test_cli_nodes_and_echo_find_the_running_session(tmp_path):
    proc, out, log = launch(tmp_path, """\
        session: intro
        nodes:
          ticker: {kind: ticker, config: {rate_hz: 20}}
          counter: {kind: counter}
    """)
    w = Watcher("intro")
    try:
        _children_of_session(w, ["ticker", "counter"])
        w.pid("counter")
        nodes = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "nodes"], capture_output=True, text=True,
                               timeout=60, env=env())
        assert nodes.returncode == 0, nodes.stderr
        assert "session intro: 2 live node(s)" in nodes.stdout
        assert [line.split()[0] for line in nodes.stdout.splitlines()[2:]] == ["counter", "ticker"]
        as_json = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "nodes", "--json"], capture_output=True,
                                 text=True, timeout=60, env=env())
        listed = json.loads(as_json.stdout)
        assert listed["session"] == "intro" and [n["node"] for n in listed["nodes"]] == ["counter", "ticker"]
        assert {n["node"]: n["pid"] for n in listed["nodes"]}["counter"] == w.pid("counter")
        echo = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "echo", "t/progress/ticker", "--count", "3",
                               "--timeout", "30"], capture_output=True, text=True, timeout=60, env=env())
        assert echo.returncode == 0, echo.stderr
        lines = echo.stdout.splitlines()
        assert len(lines) == 3 and all(l.startswith("irmap/intro/t/progress/ticker Progress robot='t'") for l in lines)
        endless = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "echo", "t/progress/ticker"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env())
        # its first line: it has found the session and is subscribed (on a loaded machine that takes seconds);
        # read with a deadline, and judged once the session is stopped (its stderr is complete only then)
        ready, _, _ = select.select([endless.stdout], [], [], 60)
        first = endless.stdout.readline() if ready else ""
    finally:
        w.close()
        assert stop(proc) == 0, log.read_text()
    # an echo with neither --count nor --timeout ends with its session
    _rest, err = endless.communicate(timeout=30)
    assert first.startswith("irmap/intro/t/progress/ticker Progress"), (first, err)
    assert endless.returncode == 0, err
    assert "session intro has ended" in err
    none = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "nodes"], capture_output=True, text=True,
                          timeout=60, env=env())
    assert none.returncode == 2 and "no irmap session is running" in none.stderr


def test_only_splits_a_session_across_two_launchers(tmp_path, monkeypatch):
    """Two launchers (as on two machines) run one session: B's router joins A's; B's ticker ends both."""
    from irmap.framework.bus import free_port

    port = free_port()
    manifest = TWO.replace("session: iso", "session: split")
    a, out_a, log_a = launch(tmp_path, manifest, "--only", "counter", "--set", f"bus.listen=[tcp/127.0.0.1:{port}]",
                             name="a")
    wait_until(lambda: _try_find("split"), what="launcher A")
    # one registry: B takes A's credentials from it (across machines: credential files, a later issue)
    b, out_b, log_b = launch(tmp_path, manifest, "--only", "ticker", "--set", f"bus.connect=[tcp/127.0.0.1:{port}]",
                             name="b")
    assert b.wait(timeout=90) == 0, log_b.read_text()
    assert a.wait(timeout=60) == 0, log_a.read_text()
    assert "ticker (remote) finished" in log_a.read_text()
    assert json.loads((out_b / "metrics.json").read_text())["nodes"]["ticker"]["ticks"] == 150
    assert json.loads((out_a / "metrics.json").read_text())["nodes"]["counter"]["counted"] == {"ticker": 150}


def test_a_process_that_never_comes_up_is_hung_once_a_first_start_would_have_failed(tmp_path, capsys, monkeypatch):
    """The watchdog (Launcher._check_hang) on real processes: one with no heartbeat of its own started less than
    ALIVE_TIMEOUT_S + hang_timeout_s ago is left to its setup; one started longer ago (a restart stuck before it
    came up, the heartbeat file still its predecessor's: nothing else would ever end it) is killed with reason
    "hung"; as old, one that is up (a fresh heartbeat of its pid) or whose heartbeat says it is closing is left
    alone."""
    import time

    import irmap.framework.launcher as launcher_module
    from irmap.framework.launcher import ALIVE_TIMEOUT_S, Child, Launcher
    from irmap.framework.manifest import load_manifest
    from irmap.framework.runner import heartbeat_path

    monkeypatch.setattr(launcher_module, "_out", sys.stdout)  # bound at its import, before this test's capture
    path = tmp_path / "m.yaml"
    path.write_text("session: notup\nnodes:\n  classic:\n    kind: classic\n")
    manifest = load_manifest(path)
    launcher = Launcher(manifest, tmp_path / "out")
    heartbeat_path(launcher.out_dir, "classic").parent.mkdir(parents=True)
    spec = manifest.nodes["classic"]
    limit = ALIVE_TIMEOUT_S + spec.hang_timeout_s
    procs = []

    def child(started_ago: float) -> Child:
        procs.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"]))
        return Child("classic", spec, tmp_path / "spec.json", proc=procs[-1], started_at=time.monotonic() - started_ago)

    def beat(c: Child, t: float, phase: str) -> None:
        heartbeat_path(launcher.out_dir, "classic").write_text(json.dumps({"pid": c.proc.pid, "t": t, "phase": phase}))

    try:
        old, young, stuck, up, closing = (child(limit - 10), child(limit - 10), child(limit + 1), child(limit + 1),
                                          child(limit + 1))
        now = time.monotonic()
        beat(old, now - 300, "run")  # the process before the restart: its file is still there
        launcher._check_hang(young, now)
        launcher._check_hang(stuck, now)
        assert young.kill_reason is None and young.proc.poll() is None
        # SIGUSR1 (its stacks; a bare interpreter dies of it), then SIGKILL
        assert stuck.kill_reason == "hung" and stuck.proc.wait(timeout=10) in (-signal.SIGUSR1, -signal.SIGKILL)
        assert "WARNING classic is hung (not up" in capsys.readouterr().out
        beat(up, now - 0.5, "run")
        launcher._check_hang(up, now)
        assert up.kill_reason is None and up.proc.poll() is None
        beat(closing, now - 600, "closing")
        launcher._check_hang(closing, now)
        assert closing.kill_reason is None and closing.proc.poll() is None
    finally:
        for p in procs:
            p.kill()
            p.wait()


def test_a_node_killed_from_outside_as_it_stops_comes_back_to_finish(tmp_path):
    """The session ends (the ticker that ends it is done) and the crasher, stopped, dies of SIGKILL in its close
    (its outputs may be unwritten): its policy restarts it, it stops cleanly, and the session ends 0 with that
    restart counted."""
    marker = tmp_path / "killed"
    proc, out, log = launch(tmp_path, f"""\
        session: stopkill
        nodes:
          ticker:
            kind: ticker
            ends_session: true
            config: {{count: 20, rate_hz: 100}}
          victim:
            kind: crasher
            restart: {{policy: on-failure, max_restarts: 3, window_s: 60, backoff_s: 0.1}}
            config: {{killed_on_stop: {marker}}}
    """, name="stopkill")
    rc = proc.wait(timeout=120)
    text = log.read_text()
    assert rc == 0, text
    assert marker.exists() and "victim exited (signal 9); restarting" in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["nodes"]["victim"]["restarts"] == 1 and metrics["nodes"]["victim"]["restart_reasons"] == ["signal 9"]
