"""The CLI's listing commands, run as a user would: ``irmap kinds``, ``irmap examples``, ``irmap check --json``.

The conventions every command keeps (exit codes, stderr, --quiet, completion) are in test_cli_conventions.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

THIRDPARTY = Path(__file__).parent / "thirdparty"


def irmap(*args: str, cwd: Path, pythonpath: str = "") -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=pythonpath)
    return subprocess.run([sys.executable, "-m", "irmap.framework.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=120)


def test_kinds_lists_ours_and_a_third_partys_with_their_config_fields(tmp_path):
    out = irmap("kinds", "--json", cwd=tmp_path, pythonpath=str(THIRDPARTY))
    assert out.returncode == 0, out.stderr
    kinds = {k["kind"]: k for k in json.loads(out.stdout)}
    assert {"sim", "classic", "onnx_learner", "grid", "rerun"} <= set(kinds) and "ticker" in kinds
    assert kinds["grid"]["module"] == "irmap.plugins.grid" and kinds["ticker"]["module"] == "irmap_testkinds"
    grid = {f["name"]: f for f in kinds["grid"]["fields"]}
    assert grid["learners"]["required"] and grid["checkpoint_every"]["default"] == "128"
    text = irmap("kinds", cwd=tmp_path)
    assert text.returncode == 0 and "onnx_learner  (irmap.plugins.onnx_learner)" in text.stdout


def test_a_shipped_manifest_is_found_by_name_and_checked_with_absolute_paths_from_any_folder(tmp_path):
    names = [e["name"] for e in json.loads(irmap("examples", "--json", cwd=tmp_path).stdout)]
    assert {"compare", "demo", "swap"} <= set(names) and names == sorted(names)
    listed, quiet = irmap("examples", cwd=tmp_path), irmap("examples", "--quiet", cwd=tmp_path)
    assert [line.split()[0] for line in quiet.stdout.splitlines()] == names  # the list, and no more
    assert "run one with: irmap launch NAME" in listed.stderr and "run one with" not in quiet.stderr
    out = irmap("check", "demo", "--json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    checked = json.loads(out.stdout)
    world = Path(checked["nodes"]["sim"]["config"]["world"])
    assert checked["ok"] and world.is_absolute() and world.is_file() and world.name == "demo.yaml"
    assert checked["bus"] == {"transport": "zenoh", "encrypted": False}
    on_zmq = irmap("check", "demo", "--set", "bus.transport=zeromq", "--set", "bus.listen=[tcp/0.0.0.0:0]",
                   cwd=tmp_path)
    assert on_zmq.returncode == 0 and "ok: session 'demo' on zeromq (CURVE), nodes:" in on_zmq.stdout
    model = Path(checked["nodes"]["nn"]["config"]["model"])
    assert model.is_file() and model.parent.name == "models"
    missing = irmap("check", "no_such_session", "--json", cwd=tmp_path)
    assert (missing.returncode, missing.stdout) == (2, "") and "no_such_session: cannot read file" in missing.stderr
