"""The robot is data: an e-puck, described by one file, drives and maps with the classic model, and the
learned models, trained for the Khepera III, refuse its scans with a reason instead of mapping nonsense."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from irmap.framework import codec
from irmap.framework.errors import ManifestError
from irmap.framework.mapping.robot import load_robot, parse_robot, robot_file, shipped_robot
from irmap.framework.messages import RobotDescriptionMsg, Scan

REPO = Path(__file__).resolve().parents[2]


def launch(manifest: Path | str, out: Path, *sets: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    env = dict(os.environ, IRMAP_STATE_DIR=str(out.parent / f"state-{out.name}"), CI="1")
    return subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=out.parent, env=env)


def test_the_two_shipped_robots_differ_in_what_the_nodes_read():
    k3, ep = shipped_robot("khepera3"), shipped_robot("epuck")
    assert (k3.n_ir, ep.n_ir) == (9, 8)
    assert k3.ir_ray_length == pytest.approx(0.4455) and ep.ir_ray_length == pytest.approx(0.07)
    assert k3.content_hash != ep.content_hash
    # the e-puck's table inverted: its own rows come back
    np.testing.assert_allclose(ep.range_from_value(ep.ir_lookup[:, 1]), ep.ir_lookup[:, 0])


def test_a_broken_description_names_file_line_and_field(tmp_path):
    text = robot_file("epuck").read_text().replace("heading_deg: -90.0", "heading_deg: -190.0")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ManifestError) as err:
        load_robot(bad)
    line = next(i for i, s in enumerate(text.splitlines(), 1) if "-190.0" in s)
    assert f"bad.yaml:{line}" in str(err.value) and "heading_deg" in str(err.value)
    data = yaml.safe_load(robot_file("epuck").read_text())
    data["wanderer"]["front"] = [0, 9]
    with pytest.raises(ManifestError, match="out of range"):
        parse_robot(yaml.safe_dump(data), "bus")


def test_a_scan_carries_as_many_readings_as_its_robot_has_sensors():
    for n in (8, 9):
        msg = Scan(robot="r", seq=0, t=0.0, ir=np.ones(n, np.float32), pose_true=np.zeros(3), pose_odom=np.zeros(3))
        payload, enc = codec.encode(msg)
        assert enc.endswith("irmap.Scan/2") and len(codec.decode(payload, enc).ir) == n
    desc = RobotDescriptionMsg(robot="r", model="epuck", hash=shipped_robot("epuck").content_hash,
                               yaml=robot_file("epuck").read_text())
    back = codec.decode(*codec.encode(desc))
    assert parse_robot(back.yaml, "bus").content_hash == back.hash


def test_an_epuck_drives_and_maps_with_the_classic_model(tmp_path):
    out = tmp_path / "epuck"
    proc = launch("epuck", out, "sim.duration_s=6")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["sim"]["robot"] == "epuck" and m["scans_published"] == 375
    s = m["streams"]["classic"]
    assert s["scans_integrated"] == 375 and s["scans_lost"] == 0
    assert s["occupied_scored"] > 0 and s["fitness_occupied"] > 0.5 and s["fitness_all"] > 0.5, s
    # the classic node learned the robot from the bus: it has no robot file in its config
    assert "robot epuck: epuck (description" in (out / "logs" / "classic.log").read_text()


def test_a_model_trained_for_another_robot_refuses_its_scans_and_nothing_stalls(tmp_path):
    """The learner counts each refused scan and still reports progress, so the run it paces goes on. (A grid
    that paces the run waits for patches a refusing learner never sends: the stall then fails the run.)"""
    manifest = yaml.safe_load((REPO / "deploy/epuck.yaml").read_text())
    nodes = manifest["nodes"]
    nodes["sim"]["config"].update(world=str(REPO / "deploy/worlds/demo.yaml"),
                                  description=str(REPO / "deploy/robots/epuck.yaml"), duration_s=2,
                                  consumers=["nn"], wait_for=["grid"])
    nodes["nn"] = {"kind": "onnx_learner",
                   "config": {"robot": "epuck", "model": str(REPO / "learners_onnx/models/nn.onnx")}}
    nodes["grid"]["config"].update(learners=["nn"], world=str(REPO / "deploy/worlds/demo.yaml"))
    for name in ("classic", "rerun"):
        del nodes[name]
    path = tmp_path / "wrong_robot.yaml"
    path.write_text(yaml.safe_dump(manifest))
    out = tmp_path / "wrong"
    proc = launch(path, out)
    assert proc.returncode == 3, proc.stdout + proc.stderr  # every scan lost to the map, and said so
    m = json.loads((out / "metrics.json").read_text())
    assert m["scans_published"] == 125
    # each scan refused as it came and again as the simulator's own copy (replay): never served
    rejected = m["nodes"]["nn"]["rejected"]
    assert set(rejected) == {"wrong_robot"} and rejected["wrong_robot"] >= 125
    assert m["streams"]["nn"]["scans_lost"] == 125 and m["streams"]["nn"]["scans_integrated"] == 0
    log = (out / "logs" / "nn.log").read_text()
    assert "was trained for the khepera3, the scans come from a epuck" in log
