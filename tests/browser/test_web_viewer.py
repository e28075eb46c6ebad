"""A real browser watches a live session: headless chromium opens the web viewer the ``rerun`` node serves.

The demo session runs with ``rerun.serve=true`` on free ports; ``watch.mjs``
(playwright-core driving Debian's chromium, software WebGL) opens the address
the node logged, waits for the recording to stream in from the node's gRPC
server and screenshots the page until the maps show. The test checks that the
page got the recording over gRPC while the session ran (HTTP 200, bytes counted
at the protocol level) and that a screenshot shows the maps, by its pixels in
the three panels of the blueprint's top row: the ground truth's black walls,
and each learner map's blue-grey unobserved cells and dark occupied ones.

``IRMAP_UPDATE_SCREENSHOT=1`` also writes the screenshot to docs/img/viewer.png
(the README's). chromium and playwright-core come from ``make browser``; the
test fails without them (``IRMAP_SKIP_BROWSER=1`` skips it instead).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from irmap.framework.bus import free_port
from irmap.plugins.rerun_view import UNOBSERVED_RGB

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
CHROMIUM = Path(os.environ.get("CHROMIUM", "/usr/bin/chromium"))
NODE = shutil.which("node")
DRIVER = HERE / "watch.mjs"
SCREENSHOT = REPO / "docs/img/viewer.png"
#: what the page must have received from the gRPC port before the screenshots
MIN_BYTES = 200_000
UPDATE = bool(os.environ.get("IRMAP_UPDATE_SCREENSHOT"))
#: seconds from the first data to the first screenshot, between the next ones, and how long the
#: browser may take to show the maps in all (software WebGL on two busy cores is slow)
FIRST_SHOT_S, SHOT_INTERVAL_S, TIMEOUT_S = 12, 3, 90
#: the README's screenshot waits for maps of more of the arena
MIN_SHOT_S = 45 if UPDATE else 0


def _missing() -> list[str]:
    missing = []
    if not CHROMIUM.exists():
        missing.append(f"{CHROMIUM}")
    if NODE is None:
        missing.append("node")
    if not (HERE / "node_modules/playwright-core/package.json").exists():
        missing.append("tests/browser/node_modules/playwright-core")
    return missing


@pytest.fixture(scope="module")
def browser_tools() -> None:
    missing = _missing()
    if missing:
        message = f"missing {', '.join(missing)}: run `make browser`"
        if os.environ.get("IRMAP_SKIP_BROWSER"):
            pytest.skip(message)
        pytest.fail(message)  # make test installs them: missing here is a broken set-up, not a skip


class Launch:
    """``irmap launch`` in the background, its output collected line by line."""

    def __init__(self, out: Path, session: str, *sets: str, only: list[str] | None = None):
        args = [sys.executable, "-m", "irmap.framework.cli", "launch", str(REPO / "deploy/demo.yaml"), "--out", str(out),
                "--session", session, *(["--only", *only] if only else [])]
        for s in sets:
            args += ["--set", s]
        self.proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for_line(self, pattern: str, timeout: float) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if m := re.search(pattern, line):
                    return m
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r}:\n{self.output}")

    def stop(self, timeout: float = 60) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self._reader.join(5)

    @property
    def output(self) -> str:
        return "".join(self.lines)


def _near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 12) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - np.array(rgb)) <= tol, axis=-1)


#: The demo's streams this test runs (software WebGL keeps up with two maps on two busy cores, not with three):
#: the demo less nn_plus, in the blueprint's order.
LEARNERS = ["classic", "nn"]
NODES = ["sim", *LEARNERS, "grid", "rerun"]
#: --set values that take nn_plus out of the demo, and the map stage over it
WITHOUT_NN_PLUS = (f"sim.consumers=[{', '.join([*LEARNERS, 'grid'])}]", f"grid.learners=[{', '.join(LEARNERS)}]",
                   "grid.stages=[]", f"rerun.learners=[{', '.join(LEARNERS)}]")


def _map_panels(png: Path, n: int) -> list[np.ndarray]:
    """The top row of the viewer: ground truth, then each learner's map, side by side (the blueprint's first row)."""
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB"))
    height, width, _ = img.shape
    band = img[int(0.05 * height):int(0.33 * height)]  # below the viewer's top bar, above the world view
    return [band[:, i * width // n:(i + 1) * width // n] for i in range(n)]


def _shows_the_maps(png: Path) -> list[str]:
    """What the screenshot lacks (nothing: it shows the ground truth and every learner's map)."""
    names = LEARNERS
    truth, *learners = _map_panels(png, 1 + len(names))
    # (the viewer's own background may be white: a light theme) the ground truth's black walls and obstacles;
    # each learner map's blue-grey unobserved cells and its dark, occupied ones
    lacks = [] if _near(truth, (0, 0, 0), 30).sum() > 2_000 else ["ground-truth walls"]
    for name, panel in zip(names, learners, strict=True):
        unobserved, occupied = _near(panel, UNOBSERVED_RGB).sum(), _near(panel, (0, 0, 0), 60).sum()
        if unobserved < 2_000 or occupied < 200:
            lacks.append(f"{name} map ({unobserved} unobserved, {occupied} dark px)")
    return lacks


def test_a_browser_watching_a_live_session_receives_it_and_shows_the_maps(browser_tools, tmp_path):
    grpc_port, web_port = free_port(), free_port()
    start = time.monotonic()
    # At the wall clock's pace (software WebGL needs the CPU the pipeline would take), one scan in 5 drawn
    # (the viewer's decoding is what lags here); the session is stopped once the browser is done.
    launch = Launch(tmp_path / "out", "browser", "sim.duration_s=300", "sim.realtime=true", "rerun.serve=true",
                    f"rerun.grpc_port={grpc_port}", f"rerun.web_port={web_port}", "rerun.scan_every=5",
                    *WITHOUT_NN_PLUS, only=NODES)
    shots: list[dict] = []
    report: dict = {}
    try:
        url = launch.wait_for_line(r"watch live in a browser on this machine: (\S+)", timeout=60).group(1)
        assert url == f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        launch.wait_for_line(r"all \d+ nodes alive", timeout=60)
        driver = subprocess.Popen(
            [NODE, str(DRIVER), url, str(grpc_port), str(tmp_path / "shot"), str(MIN_BYTES), str(FIRST_SHOT_S), str(SHOT_INTERVAL_S),
             str(TIMEOUT_S)], cwd=HERE, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        try:
            for line in driver.stdout:  # one line per screenshot, until it is told to stop
                report = json.loads(line)
                if report.get("done"):
                    break
                report["lacks"] = _shows_the_maps(Path(report["path"]))
                shots.append(report)
                if not report["lacks"] and report["at_s"] >= MIN_SHOT_S and not driver.stdin.closed:
                    driver.stdin.write("enough\n")
                    driver.stdin.close()
            driver.wait(30)
        finally:
            if driver.poll() is None:
                driver.kill()
        still_running = launch.proc.poll() is None
    finally:
        code = launch.stop()
    elapsed = time.monotonic() - start
    assert driver.returncode == 0, f"{report}\n{driver.stderr.read()}"
    # the page read the recording from the session's gRPC server, while the session ran
    assert still_running, launch.output
    assert report.get("done") and report["grpc"]["statuses"] and set(report["grpc"]["statuses"]) == {200}, report
    assert report["grpc"]["bytes"] >= MIN_BYTES, report["grpc"]
    assert code == 0, launch.output  # SIGINT ends the session cleanly, the recording written
    assert (tmp_path / "out/session.rrd").stat().st_size > 0
    # and showed the maps, within the time allowed
    assert shots and not shots[-1]["lacks"], [(shot["at_s"], shot["lacks"]) for shot in shots]
    if UPDATE:
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shots[-1]["path"], SCREENSHOT)
    print(f"browser test: {elapsed:.1f} s; the maps showed {shots[-1]['at_s']:.1f} s after the page opened "
          f"({len(shots)} screenshots, {report['grpc']['bytes']} bytes over gRPC)")
