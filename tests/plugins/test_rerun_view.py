"""RerunView against the real Rerun SDK and the real ``rerun`` CLI.

Analytics: the Python SDK does not collect any; the CLI does (a
``cli_command_invoked`` event per command) unless ``CI`` is set, to any value,
or ``rerun analytics disable`` was run. Rerun 0.41 has no ``RERUN_ANALYTICS``
variable. Every CLI call here runs with ``CI=1`` and its XDG directories in
``tmp_path``, so it neither records usage nor touches the user's home.
"""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
import types
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb
from rerun.error_utils import strict_mode

from irmap.framework.messages import IsmPatch, MapQuality, MapSnapshot, NodeStatus, Scan
from irmap.framework.mapping.occupancy import probability
from irmap.plugins.rerun_view import QUALITY_FIELDS, SIM_TIME, UNOBSERVED_RGB, RerunView, ir_range, map_rgb
from irmap.framework.mapping.occupancy import PAPER_RESOLUTION
from irmap.framework.mapping.robot import STEP_S, shipped_robot

#: the shipped Khepera III's description (deploy/robots/khepera3.yaml)
K3 = shipped_robot()

RERUN_CLI = Path(sys.executable).parent / "rerun"
LEARNERS = ("classic", "mlp")
N_SCANS = 300
RES = PAPER_RESOLUTION


def _cli(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "CI": "1",
        "XDG_CONFIG_HOME": str(tmp_path / "xdg-config"),
        "XDG_DATA_HOME": str(tmp_path / "xdg-data"),
    }
    return subprocess.run([str(RERUN_CLI), *args], env=env, capture_output=True, text=True, timeout=60)


def _scan(seq: int, rng: np.random.Generator) -> Scan:
    pose = np.array([0.5 + 0.002 * seq, 0.4 + 0.001 * seq, 0.02 * seq])
    return Scan(
        robot="k3",
        seq=seq,
        t=seq * STEP_S,
        ir=rng.uniform(7, 3983, 9).astype(np.float32),
        pose_true=pose,
        pose_odom=pose + 0.01,
    )


def _patch(seq: int, learner: str, rng: np.random.Generator) -> IsmPatch:
    cells = rng.integers(0, 40, (25, 2)).astype(np.int32)
    logodds = rng.normal(0.0, 2.0, 25).astype(np.float32)
    return IsmPatch(robot="k3", seq=seq, learner=learner, model_hash="h", resolution=RES, cells=cells, logodds=logodds)


def _snapshot(seq: int, learner: str, rng: np.random.Generator) -> MapSnapshot:
    shape = (40, 48)
    return MapSnapshot(
        robot="k3",
        learner=learner,
        seq=seq,
        resolution=RES,
        origin=np.array([-0.1, -0.2]),
        logodds=rng.normal(0.0, 3.0, shape).astype(np.float32),
        observed=(rng.random(shape) > 0.3).astype(np.uint8),
    )


def _quality(seq: int, learner: str) -> MapQuality:
    return MapQuality(robot="k3", learner=learner, seq=seq, scans_integrated=seq + 1, fitness_all=0.9,
                      fitness_occupied=0.7, coverage=min(1.0, seq / N_SCANS))


def _rows_per_entity(printed: str) -> Counter[str]:
    rows: Counter[str] = Counter()
    for n, path in re.findall(r"with (\d+) rows \([^)]*\) - (/.+?) - data columns", printed):
        rows[path] += int(n)
    return rows


@pytest.fixture(scope="module")
def session_rrd(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, RerunView]:
    tmp = tmp_path_factory.mktemp("rerun")
    rng = np.random.default_rng(7)
    stream = rr.RecordingStream("irmap", recording_id="test-session")
    view = RerunView(stream)
    truth = np.zeros((40, 48), dtype=bool)
    truth[[0, -1], :] = truth[:, [0, -1]] = True
    view.log_world(truth, (-0.1, -0.2), RES)
    path = tmp / "session.rrd"
    stream.save(path, default_blueprint=view.blueprint(list(LEARNERS)))
    for seq in range(N_SCANS):
        view.log_scan(_scan(seq, rng))
        for learner in LEARNERS:
            view.log_patch(_patch(seq, learner, rng))
        if seq % 150 == 149:
            for learner in LEARNERS:
                view.log_map(_snapshot(seq, learner, rng))
        if seq % 100 == 99:
            for learner in LEARNERS:
                view.log_quality(_quality(seq, learner))
    status = NodeStatus(node="grid", kind="grid", pid=1, uptime_s=2.0, received=N_SCANS, rejected=0, published=4)
    view.log_status(status)
    view.log_text("swap mlp -> classic", level="warning")
    view.log_text("mlp: model a -> b at scan 120", seq=120)
    view.flush()  # the scans it holds for columns
    stream.flush()
    stream.disconnect()  # writes the footer: the file is complete
    return path, view


def test_session_logs_without_errors(session_rrd: tuple[Path, RerunView]) -> None:
    path, view = session_rrd
    assert view.errors == 0
    assert path.stat().st_size > 0


def test_rrd_verify_accepts_the_file(session_rrd: tuple[Path, RerunView], tmp_path: Path) -> None:
    path, _ = session_rrd
    done = _cli(tmp_path, "rrd", "verify", str(path))
    assert done.returncode == 0, done.stderr
    # CI=1 kept the CLI from opening an analytics session.
    assert not list((tmp_path / "xdg-data").rglob("*.json"))


def test_rrd_print_lists_every_entity_with_exact_rows(session_rrd: tuple[Path, RerunView], tmp_path: Path) -> None:
    path, _ = session_rrd
    done = _cli(tmp_path, "rrd", "print", str(path))
    assert done.returncode == 0, done.stderr
    assert re.search(r'Recording,\s*"irmap",\s*"test-session"', done.stdout)
    assert re.search(r'Blueprint,\s*"irmap"', done.stdout)
    rows = _rows_per_entity(done.stdout)
    for learner in LEARNERS:
        assert rows[f"/world/ism/{learner}"] == N_SCANS
        assert rows[f"/maps/{learner}"] == 2
        assert rows[f"/world/map/{learner}"] == 2
    assert rows["/world/robot"] == N_SCANS
    assert rows["/world/robot/ir"] == N_SCANS
    assert rows["/world/odom"] == N_SCANS
    assert rows["/scan/ir"] == N_SCANS + 1  # + the static series names
    assert rows["/events"] == 2
    for learner in LEARNERS:
        for name in QUALITY_FIELDS:
            assert rows[f"/quality/{learner}/{name}"] == 3 + 1  # + the static series name
    for counter in ("received", "rejected", "published"):
        assert rows[f"/nodes/grid/{counter}"] == 1
    for static in ("/world", "/world/robot/body", "/world/truth", "/maps/truth", "/viewport"):
        assert rows[static] >= 1, static


def test_garbage_is_counted_not_raised(caplog: pytest.LogCaptureFixture) -> None:
    view = RerunView(rr.RecordingStream("irmap", recording_id="garbage"))
    not_a_patch = types.SimpleNamespace(seq=3, resolution=RES, cells=None, logodds=np.zeros(2), learner="x")
    calls = [
        lambda: view.log_scan(None),
        lambda: view.log_scan(None),
        lambda: view.log_patch(not_a_patch),
        lambda: view.log_map(None),
        lambda: view.log_status(None),
        lambda: view.log_text(None),
        lambda: view.log_world(np.zeros(5), (0.0, 0.0), RES),
    ]
    with caplog.at_level(logging.DEBUG, logger="irmap.plugins.rerun_view"), warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        for call in calls:
            assert call() is None
        assert view.blueprint(None) is None
    assert not seen
    assert view.errors == len(calls) + 1
    assert not strict_mode()  # the per-call strict mode did not leak
    levels = [r.levelno for r in caplog.records if "log_scan" in r.getMessage()]
    assert levels == [logging.WARNING, logging.DEBUG]


def test_data_rerun_rejects_is_counted_not_warned(monkeypatch: pytest.MonkeyPatch) -> None:
    view = RerunView(rr.RecordingStream("irmap", recording_id="rejected"))
    monkeypatch.setattr("irmap.plugins.rerun_view._prob_colors", lambda logodds: "not a colour")
    rng = np.random.default_rng(1)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        view.log_patch(_patch(0, "classic", rng))
    assert not seen  # in strict mode Rerun raises instead of warning, and the view counts it
    assert view.errors == 1
    monkeypatch.undo()
    view.log_patch(_patch(1, "classic", rng))
    assert view.errors == 1


def test_ir_range_inverts_the_mean_lookup_table() -> None:
    table = K3.ir_lookup
    got = ir_range(table[:, 1])
    assert got == pytest.approx(np.minimum(table[:, 0], K3.ir_max_range))
    assert ir_range(np.array([5000.0, 0.0])) == pytest.approx([0.0, K3.ir_max_range])


def test_map_image_has_y_up_and_marks_unobserved() -> None:
    logodds = np.array([[9.0, -9.0], [0.0, 0.0]], dtype=np.float32)
    observed = np.array([[1, 1], [1, 0]], dtype=np.uint8)
    img = map_rgb(logodds, observed)
    assert img.shape == (2, 2, 3) and img.dtype == np.uint8
    # grid row 0 (lowest y) is the image's bottom row
    assert tuple(img[1, 0]) == (0, 0, 0) and tuple(img[1, 1]) == (255, 255, 255)
    assert tuple(img[0, 0]) == (128, 128, 128) and tuple(img[0, 1]) == UNOBSERVED_RGB
    assert probability(np.array([-1e4, 0.0, 1e4])) == pytest.approx([0.0, 0.5, 1.0])


class TimeRecorder:
    """A stand-in stream that records the time each entity was logged at."""

    def __init__(self) -> None:
        self.now: dict[str, float] = {}
        self.logged: list[tuple[str, dict[str, float], bool]] = []

    def reset_time(self) -> None:
        self.now = {}

    def set_time(self, timeline: str, *, sequence: int | None = None, duration: float | None = None) -> None:
        self.now[timeline] = sequence if sequence is not None else duration

    def log(self, path, *archetypes, static: bool = False, strict: bool = False) -> None:
        self.logged.append(("/".join(path) if isinstance(path, list) else path, dict(self.now), static))

    def send_columns(self, path, indexes, columns, strict: bool = False) -> None:
        """Columns (the view's held scans and patches): each row at its own index values."""
        cols = [(ix.timeline_name(), ix.as_arrow_array().to_pylist()) for ix in indexes]
        for row in range(len(cols[0][1])):
            now = {}
            for name, values in cols:
                v = values[row]
                now[name] = v.total_seconds() if hasattr(v, "total_seconds") else v
            self.logged.append((path, now, False))

    def at(self, path: str) -> dict[str, float]:
        return [now for p, now, static in self.logged if p == path and not static][-1]


def test_patches_maps_and_events_get_their_scans_time_even_when_that_scan_was_not_logged() -> None:
    stream = TimeRecorder()
    view = RerunView(stream)  # type: ignore[arg-type]
    rng = np.random.default_rng(3)
    for seq in (0, 5, 10):  # the logger logged one scan in 5
        view.log_scan(_scan(seq, rng))
    view.log_patch(_patch(10, "classic", rng))
    view.flush()  # scans and patches are held, then sent as columns
    assert stream.at("world/robot") == {"scan": 10, SIM_TIME: pytest.approx(10 * STEP_S)}
    assert stream.at("world/ism/classic") == {"scan": 10, SIM_TIME: pytest.approx(10 * STEP_S)}
    view.log_quality(_quality(12, "classic"))  # beyond the last scan seen: extrapolated
    assert stream.at("quality/classic/coverage") == {"scan": 12, SIM_TIME: pytest.approx(12 * STEP_S)}
    view.log_map(_snapshot(7, "nn", rng))  # between two: from the last two scans' pace
    assert stream.at("maps/nn") == {"scan": 7, SIM_TIME: pytest.approx(7 * STEP_S)}
    view.log_text("nn: model a -> b at scan 7", seq=7)
    assert stream.at("events") == {"scan": 7, SIM_TIME: pytest.approx(7 * STEP_S)}
    view.log_text("run done")  # no scan of its own: the latest
    assert stream.at("events") == {"scan": 10, SIM_TIME: pytest.approx(10 * STEP_S)}
    view.log_text("run running: last scan -1", seq=-1)  # before any scan: no time at all
    assert stream.at("events") == {}
    assert view.errors == 0


def _views(container: rrb.Container) -> list[rrb.View]:
    out: list[rrb.View] = []
    for part in container.contents:
        out += _views(part) if isinstance(part, rrb.Container) else [part]
    return out


def test_the_blueprint_shows_what_issue_5_asks_for() -> None:
    view = RerunView(rr.RecordingStream("irmap", recording_id="bp"))
    view.log_world(np.ones((4, 6), dtype=bool), (0.0, 0.0), RES)
    blueprint = view.blueprint(["classic", "nn"])
    views = {(v.class_identifier, v.origin, v.name) for v in _views(blueprint.root_container)}
    top_row = blueprint.root_container.contents[0]
    # the maps side by side with the ground truth, first
    assert [(v.origin, v.name) for v in top_row.contents] == [
        ("maps/truth", "ground truth"), ("maps/classic", "classic"), ("maps/nn", "nn")]
    assert ("3D", "world", "world (top-down)") in views  # the robot, its beams, the ISM patch
    assert ("TimeSeries", "quality", "fitness and coverage") in views
    assert ("TextLog", "events", "events") in views
    assert blueprint.time_panel.timeline == SIM_TIME
