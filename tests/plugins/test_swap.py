"""Hot-swapping an ``onnx_learner``'s model: by query (``irmap swap``) under a full-speed scan stream, refused
models, and the manifest's schedule in simulated time. Real sessions (launcher, learner, grid) on loopback; the
test process is the scan source and does the simulator's flow control (docs/protocol.md, section 7)."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from framework import codec
from framework.bus import Bus
from framework.errors import ModelError
from framework.messages import Progress, RunState, Scan, liveliness_key, node_of
from learners_onnx.contract import file_hash
from plugins.onnx_learner import Config

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "learners_onnx/models"
A, B, C = MODELS / "nn.onnx", MODELS / "nn_plus.onnx", MODELS / "dt.onnx"
#: the simulator's control step (s): synthetic scans are spaced like the real ones in simulated time
DT = 0.016
#: scans published and not yet integrated by the grid, at most (the simulator's default window)
WINDOW = 16


def t_of(seq: int) -> float:
    return seq * DT


def scan(seq: int) -> Scan:
    """A plausible scan: the robot drives a circle in the arena, the readings are noise."""
    a = seq * 0.01
    pose = np.array([0.5 + 0.3 * np.cos(a), 0.5 + 0.3 * np.sin(a), np.arctan2(np.cos(a), -np.sin(a))])
    ir = np.random.default_rng(seq).uniform(5, 4000, 9).astype(np.float32)
    return Scan(robot="k3", seq=seq, t=t_of(seq), ir=ir, pose_true=pose, pose_odom=pose)


class LiveSession:
    """``irmap launch`` of one learner (``nn``) and a grid, no simulator: the test publishes the scans."""

    def __init__(self, tmp_path: Path, name: str, **learner_config):
        self.name, self.out = name, tmp_path / "out"
        self.manifest = tmp_path / "session.yaml"
        config = {"model": str(A), **learner_config}
        self.manifest.write_text(json.dumps({"session": name, "nodes": {
            "nn": {"kind": "onnx_learner", "config": config},
            "grid": {"kind": "grid", "config": {"learners": ["nn"]}},
        }}))
        self.log = tmp_path / "launch.log"
        self.integrated = -1  # the grid's Progress: every scan up to it is integrated
        self.published = 0
        self.sent_at: list[float] = []  # perf_counter() at each scan's publication, by seq
        self._cond = threading.Condition()

    def __enter__(self) -> LiveSession:
        from framework.sessions import find

        self._log_file = self.log.open("w")
        self.proc = subprocess.Popen([sys.executable, "-m", "framework.cli", "launch", str(self.manifest), "--out",
                                      str(self.out)], stdout=self._log_file, stderr=subprocess.STDOUT, cwd=REPO)
        deadline = time.monotonic() + 60
        entry = None
        while entry is None:
            assert time.monotonic() < deadline and self.proc.poll() is None, self.log.read_text()
            try:
                entry = find(self.name)
            except Exception:
                time.sleep(0.1)
        self.bus = Bus.client(entry.endpoints)
        while {"nn", "grid"} - {node_of(k) for k in self.bus.alive(liveliness_key(self.name))}:
            assert time.monotonic() < deadline and self.proc.poll() is None, self.log.read_text()
            time.sleep(0.1)
        self.bus.subscribe(Progress.key_pattern(self.name, robot="k3", node="grid"), self._on_progress)
        return self

    def _on_progress(self, sample) -> None:
        msg = codec.decode(sample.payload, sample.encoding)
        with self._cond:
            self.integrated = max(self.integrated, msg.seq)
            self._cond.notify_all()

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
    return subprocess.run([sys.executable, "-m", "framework.cli", "swap", *args, "--session", session],
                          capture_output=True, text=True, timeout=60, cwd=REPO)


def hash_of(path: Path) -> str:
    return file_hash(path.read_bytes())


def spans(*pairs) -> dict:
    return {h: {"first_seq": a, "last_seq": b} for h, a, b in pairs}


# -- by query, under a full-speed stream -----------------------------------------------------------------------


def test_a_hot_swap_under_a_full_speed_stream_integrates_every_scan_exactly_once(tmp_path):
    with LiveSession(tmp_path, "swap-live") as s:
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
    n = s.published
    at = s.sent_at
    print(f"\n{n} scans at {(n - 1) / (at[-1] - at[0]):.0f} scans/s on average, {200 / (at[k + 100] - at[k - 100]):.0f} "
          f"scans/s over the 200 around the takeover at scan {k}")
    assert f"serving {hash_of(B)}" in swapped.stdout and f"instead of {hash_of(A)}" in swapped.stdout
    assert 200 <= k < n - 300  # during the stream, not before or after it
    st = metrics["streams"]["nn"]
    assert (st["scans_integrated"], st["scans_lost"], st["scans_duplicated"]) == (n, 0, 0), st
    # contiguous spans: no scan of A after k, none of B before it, so none answered by both or by neither
    assert st["models"] == spans((hash_of(A), 0, k - 1), (hash_of(B), k, n - 1)), st["models"]
    lm = metrics["learners"]["nn"]
    stored = s.out / "models" / "nn" / f"{hash_of(B)}.onnx"
    assert lm["swaps"] == [{"seq": k, "from": hash_of(A), "to": hash_of(B), "path": str(stored), "source": "query"}]
    assert stored.read_bytes() == B.read_bytes() and lm["model"] == hash_of(B) and lm["scans"] == n
    assert lm["learner"] == "nn_plus" and lm["feature_set"] == "beams v1" and lm["swaps_refused"] == 0


# -- refused models ------------------------------------------------------------------------------------------------


def test_a_model_that_does_not_fit_is_refused_with_its_reason_and_the_old_one_goes_on(tmp_path):
    onnx = pytest.importorskip("onnx")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not an onnx file " * 20)
    wrong = onnx.load(str(A))  # a 3-input graph whose metadata names the 15-input beams features
    for p in wrong.metadata_props:
        if p.key == "irmap.feature_set":
            p.value = "beams"
    wrong_path = tmp_path / "wrong_width.onnx"
    onnx.save(wrong, str(wrong_path))

    with LiveSession(tmp_path, "swap-refused") as s:
        s.stream(100)
        refused = [irmap_swap("swap-refused", "nn", str(p)) for p in (garbage, wrong_path)]
        nobody = irmap_swap("swap-refused", "nope", str(B), "--timeout", "3")
        s.stream(100)
        metrics = s.finish()
    for r, reason in zip(refused, ("not a valid ONNX model", "input has 3 columns but feature set beams v1 has 15")):
        assert r.returncode == 2 and r.stdout == "", r.stdout + r.stderr
        assert "did not swap to" in r.stderr and reason in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert f"it goes on serving {hash_of(A)}" in r.stderr, r.stderr
    assert nobody.returncode == 2 and "no answer from learner 'nope'" in nobody.stderr, nobody.stderr
    # the patches kept coming, every one with the old model's hash
    st = metrics["streams"]["nn"]
    assert (st["scans_integrated"], st["scans_lost"], st["scans_duplicated"]) == (200, 0, 0), st
    assert st["models"] == spans((hash_of(A), 0, 199))
    lm = metrics["learners"]["nn"]
    assert lm["swaps"] == [] and lm["swaps_refused"] == 2 and lm["model"] == hash_of(A)
    assert not list((s.out / "models" / "nn").glob("*.onnx"))  # refused files are not kept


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
    assert metrics["learners"]["nn"]["swaps"] == [
        {"seq": k1, "from": hash_of(A), "to": hash_of(B), "path": str(B), "source": "schedule"},
        {"seq": k2, "from": hash_of(B), "to": hash_of(C), "path": str(C), "source": "schedule"},
    ]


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
    import logging

    from framework.node import NodeContext
    from plugins.onnx_learner import OnnxLearnerNode

    broken = tmp_path / "broken.onnx"
    broken.write_bytes(B.read_bytes()[:300])
    cfg = Config(model=A, swap=[{"at_s": 1, "model": B}, {"at_s": 2, "model": broken}])
    with Bus.client(router) as bus:
        node = OnnxLearnerNode(NodeContext(session="s", name="nn", kind="onnx_learner", bus=bus, out_dir=tmp_path,
                                           log=logging.getLogger("test")), cfg)
        with pytest.raises(ModelError) as err:
            node.setup()
    text = str(err.value)
    assert text.startswith("nn: the swap schedule names models that cannot be served")
    assert f"swap[1] (at_s 2): {broken}: not a usable irmap model" in text and "not a valid ONNX model" in text
    assert "swap[0]" not in text and node.metrics() == {}
