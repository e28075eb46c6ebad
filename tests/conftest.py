"""Shared test set-up: no usage analytics, a private session registry, loopback buses."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest

# The Rerun CLI and viewer send usage analytics unless told not to. Rerun 0.41
# ignores RERUN_ANALYTICS; it honours `rerun analytics disable` (run by
# `make test`) and skips analytics whenever the CI variable exists at all.
os.environ.setdefault("CI", "1")

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True)
def _state_dir(tmp_path_factory, monkeypatch):
    """Each test gets its own running-session registry (see framework.sessions)."""
    monkeypatch.setenv("IRMAP_STATE_DIR", str(tmp_path_factory.mktemp("state")))


@pytest.fixture
def router():
    """A Zenoh router on a fresh loopback port, multicast scouting off."""
    from irmap.framework.bus import Bus, resolve_listen

    endpoints = resolve_listen(["tcp/127.0.0.1:0"])
    bus = Bus.router(endpoints)
    yield endpoints
    bus.close()


def wait_until(pred, timeout: float = 30.0, what: str = "condition"):
    """``pred()``'s first truthy value, polled every 50 ms; AssertionError naming ``what`` after ``timeout`` s.

    Test modules import it (``from conftest import wait_until``): pytest puts
    this folder on ``sys.path`` to import this file.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def serve_robot(bus, session: str, robot: str = "k3", model: str = "khepera3"):
    """Answer ``irmap/<session>/<robot>/description`` as the simulator does, for tests that publish scans
    themselves (no simulator): the shipped description of ``model``."""
    from irmap.framework import codec
    from irmap.framework.mapping.robot import robot_file, shipped_robot
    from irmap.framework.messages import RobotDescriptionMsg

    msg = RobotDescriptionMsg(robot=robot, model=model, hash=shipped_robot(model).content_hash,
                              yaml=robot_file(model).read_text())
    key = msg.key(session)
    payload, encoding = codec.encode(msg)
    return bus.serve(key, lambda _k, _p: [(key, payload, encoding)])
