"""Hot-swapping an ``onnx_learner``'s model: the two steps (prepare, commit) by query under a full-speed scan
stream, refused models (too big, too slow, not a model), late answers, a restart of the learner, and the
manifest's schedule in simulated time. Real sessions (launcher, learner, grid) on loopback; the test process is
the scan source and does the simulator's flow control (docs/protocol.md, section 7)."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import serve_robot, wait_until

from irmap.framework import codec
from irmap.framework.bus import TRANSPORTS, Bus
from irmap.framework.errors import ModelError
from irmap.framework.messages import (IsmPatch, NodeStatus, Progress, RunState, Scan, SwapCommit, SwapRequest,
                                liveliness_key, node_of)
from irmap.learners_onnx.contract import file_hash
from irmap.plugins.onnx_learner import Config
from irmap.plugins.onnx_swap import HORIZON_SCANS

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "learners_onnx/models"
A, B, C, D = MODELS / "nn.onnx", MODELS / "nn_plus.onnx", MODELS / "dt.onnx", MODELS / "nb.onnx"
#: the simulator's control step (s): synthetic scans are spaced like the real ones in simulated time
DT = 0.016
#: scans published and not yet integrated by the grid, at most (a simulator's window)
WINDOW = 16


def t_of(seq: int) -> float:
    return seq * DT


def scan(seq: int) -> Scan:
    """A plausible scan: the robot drives a circle in the arena, the readings are noise."""
    a = seq * 0.01
    pose = np.array([0.5 + 0.3 * np.cos(a), 0.5 + 0.3 * np.sin(a), np.arctan2(np.cos(a), -np.sin(a))])
    ir = np.random.default_rng(seq).uniform(5, 4000, 9).astype(np.float32)
    return Scan(robot="k3", seq=seq, t=t_of(seq), ir=ir, pose_true=pose, pose_odom=pose)


def slow_copy(src: Path, dst: Path, width: int = 2048, layers: int = 8) -> Path:
    """``src`` made slow and left right: a valid model whose answers are src's plus 0 * (a chain of ``layers``
    [N, width] x [width, width] products of its input), hundreds of ms a scan in a file of 8 kB."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    m = onnx.load(str(src))
    g = m.graph
    k = g.input[0].type.tensor_type.shape.dim[1].dim_value
    for node in g.node:
        node.output[:] = ["fast" if o == "probabilities" else o for o in node.output]
    for name, value in (("slow_in_shape", np.array([k, width], np.int64)),
                        ("slow_w_shape", np.array([width, width], np.int64)),
                        ("slow_axes", np.array([1], np.int64)), ("slow_zero", np.array(0.0, np.float32))):
        g.initializer.append(numpy_helper.from_array(value, name))

    def filled(v: float):
        return helper.make_tensor("value", TensorProto.FLOAT, [1], [v])

    nodes = [helper.make_node("ConstantOfShape", ["slow_in_shape"], ["slow_in"], value=filled(1e-3)),
             helper.make_node("ConstantOfShape", ["slow_w_shape"], ["slow_w"], value=filled(1e-4)),
             helper.make_node("MatMul", ["features", "slow_in"], ["slow_h0"])]
    nodes += [helper.make_node("MatMul", [f"slow_h{i}", "slow_w"], [f"slow_h{i + 1}"]) for i in range(layers)]
    nodes += [helper.make_node("ReduceSum", [f"slow_h{layers}", "slow_axes"], ["slow_sum"], keepdims=1),
              helper.make_node("Mul", ["slow_sum", "slow_zero"], ["slow_nothing"]),
              helper.make_node("Add", ["fast", "slow_nothing"], ["probabilities"])]
    g.node.extend(nodes)
    onnx.save(m, str(dst))
    return dst


class LiveSession:
    """``irmap launch`` of one learner (``nn``) and a grid, no simulator: the test publishes the scans."""

    def __init__(self, tmp_path: Path, name: str, restart: dict | None = None, hang_timeout_s: float | None = None,
                 transport: str = "zenoh", **learner_config):
        self.name, self.out = name, tmp_path / "out"
        self.manifest = tmp_path / "session.yaml"
        nn = {"kind": "onnx_learner", "config": {"model": str(A), **learner_config}}
        if restart:
            nn["restart"] = restart
        if hang_timeout_s:  # a learner the test stops is not hung
            nn["hang_timeout_s"] = hang_timeout_s
        self.manifest.write_text(json.dumps({"session": name, "bus": {"transport": transport}, "nodes": {
            "nn": nn, "grid": {"kind": "grid", "config": {"learners": ["nn"]}}}}))
        self.log = tmp_path / "launch.log"
        self.integrated = -1  # the grid's Progress: every scan up to it is integrated
        self.published = 0
        self.sent_at: list[float] = []  # perf_counter() at each scan's publication, by seq
        self.pids: dict[str, int] = {}  # the latest NodeStatus pid of each node
        self._cond = threading.Condition()

    def __enter__(self) -> LiveSession:
        from irmap.framework.sessions import find

        self._log_file = self.log.open("w")
        self.proc = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(self.manifest), "--out",
                                      str(self.out)], stdout=self._log_file, stderr=subprocess.STDOUT, cwd=REPO)
        deadline = time.monotonic() + 60
        entry = None
        while entry is None:
            assert time.monotonic() < deadline and self.proc.poll() is None, self.log.read_text()
            try:
                entry = find(self.name)
            except Exception:
                time.sleep(0.1)
        self.bus = Bus.client(entry.endpoints, auth=entry.credentials, transport=entry.transport)
        serve_robot(self.bus, self.name)  # as the simulator would: the learner asks at its first scan
        self.wait_alive("nn", "grid")
        self.bus.subscribe(Progress.key_pattern(self.name, robot="k3", node="grid"), self._on_progress)
        self.bus.subscribe(NodeStatus.key_pattern(self.name), self._on_status)
        return self

    def wait_alive(self, *nodes: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while set(nodes) - {node_of(k) for k in self.bus.alive(liveliness_key(self.name))}:
            assert time.monotonic() < deadline and self.proc.poll() is None, self.log.read_text()
            time.sleep(0.1)

    def _on_progress(self, sample) -> None:
        msg = codec.decode(sample.payload, sample.encoding)
        with self._cond:
            self.integrated = max(self.integrated, msg.seq)
            self._cond.notify_all()

    def _on_status(self, sample) -> None:
        msg = codec.decode(sample.payload, sample.encoding)
        with self._cond:
            self.pids[msg.node] = msg.pid
            self._cond.notify_all()

    def pid(self, node: str, other_than: int | None = None, timeout: float = 60.0) -> int:
        """The pid in the node's latest status (one that is not ``other_than``)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.pids.get(node) in (None, other_than):
                assert time.monotonic() < deadline, f"no status of {node} (other than pid {other_than})"
                self._cond.wait(0.1)
            return self.pids[node]

    def _wait_integrated(self, seq: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.integrated < seq:
                assert time.monotonic() < deadline, f"the grid is stuck at {self.integrated} (waiting for {seq})"
                self._cond.wait(0.05)

    def stream(self, n: int | None = None, until: threading.Event | None = None) -> tuple[int, float]:
        """Publish the next ``n`` scans (or until ``until`` is set) as fast as the window allows: (count, s)."""
        t0, count = time.perf_counter(), 0
        while (n is None or count < n) and not (until is not None and until.is_set()):
            seq = self.published
            self._wait_integrated(seq - WINDOW - 1)
            payload, encoding = codec.encode(scan(seq))
            self.bus.publish(Scan.key_pattern(self.name, robot="k3"), payload, encoding)
            self.sent_at.append(time.perf_counter())
            self.published, count = seq + 1, count + 1
        return count, time.perf_counter() - t0

    def drain(self) -> None:
        """Wait until the grid has integrated every scan published."""
        self._wait_integrated(self.published - 1)

    def finish(self) -> dict:
        """The run is done: the grid integrates the rest, the session stops; its metrics.json."""
        last = self.published - 1
        done = RunState(robot="k3", state="done", last_seq=last, t=t_of(last))
        self.bus.publish(done.key(self.name), *codec.encode(done))
        self._wait_integrated(last)
        self.proc.send_signal(signal.SIGINT)
        assert self.proc.wait(timeout=60) == 0, self.log.read_text()
        return json.loads((self.out / "metrics.json").read_text())

    def __exit__(self, *exc) -> None:
        self.bus.close()
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log_file.close()


def irmap_swap(session: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "irmap.framework.cli", "swap", *args, "--session", session],
                          capture_output=True, text=True, timeout=120, cwd=REPO)


def token_in(text: str) -> str:
    return re.search(r"token ([0-9a-f]{16})", text).group(1)


def hash_of(path: Path) -> str:
    return file_hash(path.read_bytes())


def spans(*pairs) -> dict:
    return {h: {"first_seq": a, "last_seq": b} for h, a, b in pairs}


def swap_entry(seq, old, new, path, source, token=None) -> dict:
    return {"seq": seq, "from": hash_of(old), "to": hash_of(new), "path": str(path), "source": source, "token": token}


# -- by query, under a full-speed stream -----------------------------------------------------------------------


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_a_hot_swap_under_a_full_speed_stream_integrates_every_scan_exactly_once(tmp_path, transport):
    with LiveSession(tmp_path, "swap-live", transport=transport) as s:
        s.stream(200)
        answered = threading.Event()

        def publish() -> None:  # full speed through the swap, then 300 more once the answer is in
            s.stream(until=answered)
            s.stream(300)

        publisher = threading.Thread(target=publish)
        publisher.start()
        try:
            swapped = irmap_swap("swap-live", "nn", str(B))
        finally:
            answered.set()
            publisher.join()
        metrics = s.finish()
    assert swapped.returncode == 0, swapped.stdout + swapped.stderr
    k = int(re.search(r"takeover seq (\d+)", swapped.stdout).group(1))
    token = token_in(swapped.stdout)
    n = s.published
    at = s.sent_at
    print(f"\n{n} scans at {(n - 1) / (at[-1] - at[0]):.0f} scans/s on average, {200 / (at[k + 100] - at[k - 100]):.0f} "
          f"scans/s over the 200 around the takeover at scan {k}")
    assert f"nn: prepared {hash_of(B)} (nn_plus, beams v1; step " in swapped.stderr and f"as token {token}" in swapped.stderr
    assert f"serving {hash_of(B)}" in swapped.stdout and f"instead of {hash_of(A)} from scan {k} on\n" in swapped.stdout
    assert 200 <= k < n - 300  # during the stream, not before or after it
    st = metrics["streams"]["nn"]
    assert (st["scans_integrated"], st["scans_lost"], st["scans_duplicated"]) == (n, 0, 0), st
    # contiguous spans: no scan of A after k, none of B before it, so none answered by both or by neither
    assert st["models"] == spans((hash_of(A), 0, k - 1), (hash_of(B), k, n - 1)), st["models"]
    lm = metrics["learners"]["nn"]
    stored = s.out / "models" / "nn" / f"{hash_of(B)}.onnx"
    assert lm["swaps"] == [swap_entry(k, A, B, stored, "query", token)]
    assert stored.read_bytes() == B.read_bytes() and lm["model"] == hash_of(B) and lm["scans"] == n
    assert lm["learner"] == "nn_plus" and lm["feature_set"] == "beams v1"
    assert (lm["swaps_refused"], lm["swaps_expired"]) == (0, 0)


# -- refused before anything changes -------------------------------------------------------------------------------


def test_a_file_over_the_size_limit_is_refused_before_a_byte_of_it_is_read(tmp_path):
    huge = tmp_path / "huge.onnx"
    with huge.open("wb") as f:
        f.truncate(64 * 2**30)  # sparse: 64 GiB that take no disk; reading it would take the memory
    r = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "swap", "nn", str(huge)],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert (r.returncode, r.stdout) == (2, ""), r.stdout + r.stderr
    assert r.stderr == (f"error: {huge}: 68719476736 bytes, over the limit of 16777216 bytes; nothing was read or "
                        f"sent\n  the limit is --max-bytes (default 16777216, 16 MiB); the node has its own, "
                        f"max_model_bytes in its config (the same default): raise both to swap a bigger model\n")
    # the limit is the one given; no session is looked for before the file passes it
    r = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "swap", "nn", str(B), "--max-bytes", "8000"],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and r.stderr.startswith(
        f"error: {B}: {B.stat().st_size} bytes, over the limit of 8000 bytes; nothing was read or sent\n"), r.stderr


def test_refused_models_and_an_expired_token_change_nothing_and_say_why(tmp_path):
    onnx = pytest.importorskip("onnx")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not an onnx file " * 20)
    wrong = onnx.load(str(A))  # a 3-input graph whose metadata names the 15-input beams features
    for p in wrong.metadata_props:
        if p.key == "irmap.feature_set":
            p.value = "beams"
    wrong_path = tmp_path / "wrong_width.onnx"
    onnx.save(wrong, str(wrong_path))
    slow = slow_copy(A, tmp_path / "slow.onnx")
    assert slow.stat().st_size < 20000 < C.stat().st_size

    with LiveSession(tmp_path, "swap-refused", max_model_bytes=20000, prepare_ttl_s=1.0) as s:
        s.stream(100)
        refused = {p: irmap_swap("swap-refused", "nn", str(p)) for p in (garbage, wrong_path, C, slow)}
        nobody = irmap_swap("swap-refused", "nope", str(B), "--timeout", "3")
        prepared = irmap_swap("swap-refused", "nn", str(B), "--no-commit")
        time.sleep(1.5)  # longer than prepare_ttl_s: the token expires unused
        late = irmap_swap("swap-refused", "nn", "--commit", token_in(prepared.stdout))
        s.stream(100)
        metrics = s.finish()
    reasons = {garbage: f"({garbage.stat().st_size} bytes, hash {hash_of(garbage)}): not a usable irmap model",
               wrong_path: "input has 3 columns but feature set beams v1 has 15",
               C: f"nn refused dt.onnx ({C.stat().st_size} bytes): over max_model_bytes 20000, nothing was stored",
               slow: f"nn refused slow.onnx ({slow.stat().st_size} bytes, hash {hash_of(slow)}): too slow to serve"}
    for p, r in refused.items():
        assert r.returncode == 4 and r.stdout == "", r.stdout + r.stderr
        assert f"did not swap to {p}" in r.stderr and reasons[p] in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert f"it goes on serving {hash_of(A)} (nn.onnx)" in r.stderr, r.stderr
    assert "raise nodes.nn.config.max_model_bytes in the manifest" in refused[C].stderr
    figure = re.search(r"one scan's step \(features \+ inference on the (\d+) cells in range of a test scan\) takes "
                       r"([0-9.e+]+) ms, over max_step_ms 10 ms", refused[slow].stderr)
    assert figure and float(figure.group(2)) > 10, refused[slow].stderr
    assert "raise nodes.nn.config.max_step_ms in the manifest" in refused[slow].stderr
    assert nobody.returncode == 2 and "no answer from learner 'nope'" in nobody.stderr, nobody.stderr
    assert "nothing was committed" in nobody.stderr
    assert prepared.returncode == 0 and "nothing changes until it is committed, within 1 s" in prepared.stdout
    token = token_in(prepared.stdout)
    assert late.returncode == 4 and late.stdout == "", late.stdout + late.stderr
    assert (f"nn: the swap prepared as token {token} (nn_plus.onnx, hash {hash_of(B)}) expired: it was not "
            f"committed within prepare_ttl_s 1 s; nothing changed, it serves {hash_of(A)}") in late.stderr, late.stderr
    # the patches kept coming, every one with the old model's hash
    st = metrics["streams"]["nn"]
    # the stream paused for the swaps: the grid's idle fetch (framework/replay.py, IDLE_FETCH_S) may meet the
    # second hundred's first scans live as well, and such a copy is counted duplicated and dropped, never integrated
    assert (st["scans_integrated"], st["scans_lost"]) == (200, 0) and st["scans_duplicated"] <= 100, st
    assert st["models"] == spans((hash_of(A), 0, 199))
    lm = metrics["learners"]["nn"]
    assert lm["swaps"] == [] and lm["model"] == hash_of(A)
    assert (lm["swaps_refused"], lm["swaps_expired"]) == (4, 1)
    assert not list((s.out / "models" / "nn").glob("*.onnx"))  # refused and expired files are not kept


# -- late answers: what the CLI says is what the node did ------------------------------------------------------


def test_when_the_commit_is_answered_late_the_cli_asks_again_and_says_what_the_node_did(tmp_path):
    with LiveSession(tmp_path, "swap-late", hang_timeout_s=60) as s:
        s.stream(100)
        s.drain()
        pid = s.pid("nn")
        words = []
        for model in (B, C):
            prepared = irmap_swap("swap-late", "nn", str(model), "--no-commit")
            assert prepared.returncode == 0, prepared.stdout + prepared.stderr
            token = token_in(prepared.stdout)
            # the learner freezes: the commit reaches it, its answer comes after the CLI stopped waiting
            os.kill(pid, signal.SIGSTOP)
            try:
                # B: time to answer once thawed; C: frozen for its 3 tries, within Zenoh's 10 s lease
                wait = "2" if model == B else "1"
                cli = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "swap", "nn", "--commit", token,
                                        "--timeout", wait, "--session", "swap-late"], cwd=REPO, text=True,
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE)
                errors = []
                # B: thawed once the first try timed out; C: frozen until the CLI gives up
                thaw_on = "asking again (2/3" if model == B else None
                for line in cli.stderr:
                    errors.append(line)
                    if thaw_on and thaw_on in line:
                        os.kill(pid, signal.SIGCONT)
                out = cli.stdout.read()
                rc = cli.wait(timeout=60)
            finally:
                os.kill(pid, signal.SIGCONT)
            words.append((token, rc, out, "".join(errors)))
            # the thawed node handles the commit it holds before the next scans come (its state file says so)
            state = s.out / "state" / "nn" / "learner.json"
            wait_until(lambda: token in state.read_text(), timeout=30, what=f"the commit of {token} taken")
            s.stream(50)
            s.drain()
        # C's commit was queued while the node was frozen: it took place; asked again, the node says so
        again = irmap_swap("swap-late", "nn", "--commit", words[1][0])
        metrics = s.finish()
    (tb, rc_b, out_b, err_b), (tc, rc_c, out_c, err_c) = words
    lm = metrics["learners"]["nn"]
    kb, kc = (e["seq"] for e in lm["swaps"])
    assert lm["swaps"] == [swap_entry(kb, A, B, s.out / "models/nn" / f"{hash_of(B)}.onnx", "query", tb),
                           swap_entry(kc, B, C, s.out / "models/nn" / f"{hash_of(C)}.onnx", "query", tc)]
    assert (kb, kc) == (100, 150)  # no scan came while the node was frozen
    assert rc_b == 0, out_b + err_b
    assert f"no answer to the commit of token {tb} within 2 s; asking again (2/3; a commit is idempotent)" in err_b
    assert (f"nn: serving {hash_of(B)} (nn_plus, beams v1) instead of {hash_of(A)} from scan {kb} on (answered "
            f"when the commit was asked the") in out_b and f"takeover seq {kb}; token {tb};" in out_b, out_b
    assert rc_c == 3 and out_c == "", out_c + err_c
    assert (f"error: could not find out whether nn serves the model prepared as {tc}: the commit of token {tc} got "
            f"no answer within 1 s, 3 times; it may have switched or not\n"
            f"  ask again: irmap swap nn --commit {tc} --session swap-late") in err_c, err_c
    assert "did not swap" not in err_b + err_c
    assert again.returncode == 0, again.stdout + again.stderr
    assert (f"nn: serving {hash_of(C)} (dt, paper v1) instead of {hash_of(B)} from scan {kc} on\n"
            f"takeover seq {kc}; token {tc};") in again.stdout, again.stdout
    st = metrics["streams"]["nn"]
    assert st["models"] == spans((hash_of(A), 0, 99), (hash_of(B), 100, 149), (hash_of(C), 150, 199)), st["models"]


# -- the model in service survives a restart of its node ---------------------------------------------------------


def test_a_learner_killed_after_swaps_comes_back_serving_its_model_with_every_swap_listed(tmp_path):
    k1, k3 = 50, 400
    schedule = [{"at_s": t_of(k1), "model": str(C)}, {"at_s": t_of(k3), "model": str(D)}]
    with LiveSession(tmp_path, "swap-restart", swap=schedule,
                     restart={"policy": "on-failure", "max_restarts": 1, "backoff_s": 0.1}) as s:
        s.stream(120)
        swapped = irmap_swap("swap-restart", "nn", str(B))
        s.stream(130)
        s.drain()  # every scan answered and integrated: the restarted learner resumes after them
        first = s.pid("nn")
        os.kill(first, signal.SIGKILL)
        second = s.pid("nn", other_than=first)
        s.wait_alive("nn")
        s.stream(250)
        metrics = s.finish()
    assert swapped.returncode == 0, swapped.stdout + swapped.stderr
    k2, token = int(re.search(r"takeover seq (\d+)", swapped.stdout).group(1)), token_in(swapped.stdout)
    n = s.published
    assert 120 <= k2 < 250 and n == 500 and second != first
    lm = metrics["learners"]["nn"]
    assert lm["swaps"] == [swap_entry(k1, A, C, C, "schedule"),
                           swap_entry(k2, C, B, s.out / "models/nn" / f"{hash_of(B)}.onnx", "query", token),
                           swap_entry(k3, B, D, D, "schedule")]
    assert lm["scans"] == n - 250 and lm["model"] == hash_of(D)  # the second process's scans
    assert metrics["nodes"]["nn"]["restarts"] == 1
    st = metrics["streams"]["nn"]
    assert (st["scans_integrated"], st["scans_lost"], st["scans_duplicated"]) == (n, 0, 0), st
    # the scans after the restart (250..399) carry the swapped-in model's hash, then the schedule goes on
    assert st["models"] == spans((hash_of(A), 0, k1 - 1), (hash_of(C), k1, k2 - 1), (hash_of(B), k2, k3 - 1),
                                 (hash_of(D), k3, n - 1)), st["models"]


def node_with(tmp_path: Path, router: list[str], **config):
    from irmap.framework.node import NodeContext
    from irmap.plugins.onnx_learner import OnnxLearnerNode

    bus = Bus.client(router)
    node = OnnxLearnerNode(NodeContext(session="s", name="nn", kind="onnx_learner", bus=bus, out_dir=tmp_path,
                                       log=logging.getLogger("test")), Config(model=A, **config))
    return node, bus


def ask(node, msg):
    handler = node.models.prepare if isinstance(msg, SwapRequest) else node.models.commit
    return handler(msg.key("s"), codec.encode(msg)[0])[0]


def test_scans_answered_again_after_a_restart_get_the_model_that_answered_them_first(tmp_path, router):
    """The history picks the model by seq; a commit after the restart never takes over a scan already answered."""
    got: list[IsmPatch] = []
    with Bus.client(router) as watcher:
        watcher.subscribe(IsmPatch.key_pattern("s", robot="k3", learner="nn"),
                          lambda sample: got.extend(codec.decode_all(sample.payload, sample.encoding)))
        first, bus = node_with(tmp_path, router)
        with bus:
            first.setup()
            for q in range(10):
                first._on_scan(scan(q))
            prepared = ask(first, SwapRequest(robot="k3", learner="nn", name="b.onnx", model=B.read_bytes()))
            committed = ask(first, SwapCommit(robot="k3", learner="nn", token=prepared.token))
            for q in range(10, 20):
                first._on_scan(scan(q))
            first.ctx.flush_progress()  # what it held back goes out, as the runner has it at a node's end
        # a new process of the node in the same run: it reads the state back and is given scans 5.. again
        second, bus = node_with(tmp_path, router)
        with bus:
            second.setup()
            for q in range(5, 15):
                second._on_scan(scan(q))
            again = ask(second, SwapCommit(robot="k3", learner="nn", token=prepared.token))
            prepared_c = ask(second, SwapRequest(robot="k3", learner="nn", name="c.onnx", model=C.read_bytes()))
            after_restart = ask(second, SwapCommit(robot="k3", learner="nn", token=prepared_c.token))
            swaps = second.metrics()["learners"]["nn"]["swaps"]
            second.ctx.flush_progress()
        deadline = time.monotonic() + 10
        while len(got) < 30 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert committed.takeover_seq == 10 and again == committed  # asked again after the restart: the same answer
    assert after_restart.takeover_seq == HORIZON_SCANS  # the first process may have answered up to its horizon
    assert [(p.seq, p.model_hash) for p in got] == (
        [(q, hash_of(A)) for q in range(10)] + [(q, hash_of(B)) for q in range(10, 20)]
        + [(q, hash_of(A)) for q in range(5, 10)] + [(q, hash_of(B)) for q in range(10, 15)])
    stored = tmp_path / "models/nn"
    assert swaps == [swap_entry(10, A, B, stored / f"{hash_of(B)}.onnx", "query", prepared.token),
                     swap_entry(HORIZON_SCANS, B, C, stored / f"{hash_of(C)}.onnx", "query", prepared_c.token)]


# -- the manifest's schedule -------------------------------------------------------------------------------------


def test_the_schedule_swaps_at_the_first_scan_of_its_simulated_time_whatever_the_wall_clock(tmp_path):
    schedule = [{"at_s": 1.0, "model": str(B)}, {"at_s": 2.0, "model": str(C)}]
    k1 = next(q for q in range(1000) if t_of(q) >= 1.0)
    k2 = next(q for q in range(1000) if t_of(q) >= 2.0)
    with LiveSession(tmp_path, "swap-schedule", swap=schedule) as s:
        s.stream(20)
        time.sleep(1.2)  # more wall-clock time than the first at_s: a wall-clock schedule would swap now
        s.stream(180)
        metrics = s.finish()
    n = s.published
    assert 20 < k1 < k2 < n
    st = metrics["streams"]["nn"]
    assert (st["scans_integrated"], st["scans_lost"], st["scans_duplicated"]) == (n, 0, 0), st
    assert st["models"] == spans((hash_of(A), 0, k1 - 1), (hash_of(B), k1, k2 - 1), (hash_of(C), k2, n - 1))
    assert metrics["learners"]["nn"]["swaps"] == [swap_entry(k1, A, B, B, "schedule"),
                                                  swap_entry(k2, B, C, C, "schedule")]


def test_the_schedule_is_validated_with_the_config():
    ok = Config(model=A, swap=[{"at_s": 0, "model": B}, {"at_s": 30, "model": C}])
    assert [e.at_s for e in ok.swap] == [0, 30] and Config(model=A).swap == []
    for bad, fragment in (([{"at_s": 30, "model": B}, {"at_s": 10, "model": C}], "swap[1].at_s is 10"),
                          ([{"at_s": 5, "model": B}, {"at_s": 5, "model": C}], "not after swap[0].at_s 5"),
                          ([{"at_s": -1, "model": B}], "greater than or equal to 0"),
                          ([{"at_s": float("nan"), "model": B}], "finite"),
                          ([{"at_s": 1, "model": MODELS / "missing.onnx"}], "does not point to a file"),
                          ([{"at_s": 1, "model": B, "gain": 2}], "Extra inputs")):
        with pytest.raises(ValueError, match=re.escape(fragment)):
            Config(model=A, swap=bad)


def test_a_scheduled_model_that_does_not_fit_fails_setup_naming_it(tmp_path, router):
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(B.read_bytes()[:300])
    node, bus = node_with(tmp_path, router, swap=[{"at_s": 1, "model": B}, {"at_s": 2, "model": broken}])
    with bus, pytest.raises(ModelError) as err:
        node.setup()
    text = str(err.value)
    assert text.startswith("nn: the swap schedule names models that cannot be served")
    assert f"swap[1] (at_s 2): {broken}: not a usable irmap model" in text and "not a valid ONNX model" in text
    assert "swap[0]" not in text and node.metrics() == {}


def test_a_scheduled_model_over_the_step_budget_fails_setup_with_its_figure_once_per_run(tmp_path, router):
    schedule = [{"at_s": 1, "model": B}]
    node, bus = node_with(tmp_path, router, swap=schedule, max_step_ms=0.001)
    with bus, pytest.raises(ModelError) as err:
        node.setup()
    text = str(err.value)
    assert f"swap[0] (at_s 1): {B}: too slow to serve" in text, text
    assert re.search(r"one scan's step \(features \+ inference on the \d+ cells in range of a test scan\) takes "
                     r"[0-9.e+]+ ms, over max_step_ms 0.001 ms", text), text
    # a process restarted within the run (its state file is there) does not time the schedule again:
    # the first process did, and a busy moment of the machine must not fail the restart
    fine, bus = node_with(tmp_path, router, swap=schedule)
    with bus:
        fine.setup()
    restarted, bus = node_with(tmp_path, router, swap=schedule, max_step_ms=0.001)
    with bus:
        restarted.setup()
    assert restarted.metrics()["learners"]["nn"]["swaps"] == []
