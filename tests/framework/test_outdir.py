"""``irmap launch --out``: a folder that cannot be used, or that a live session uses, is refused before anything starts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from irmap.framework.cli import main
from irmap.framework.errors import LaunchError
from irmap.framework.outdir import check_out_dir
from irmap.framework.sessions import running

THIRDPARTY = Path(__file__).parent / "thirdparty"
HINT = "give another folder with --out DIR (the default is out/<session>)"
IDLE = "session: {name}\nnodes:\n  idle: {{kind: crasher}}\n"


def refusal(out: Path) -> str:
    with pytest.raises(LaunchError) as err:
        check_out_dir(out)
    return str(err.value)


def test_a_usable_folder_is_resolved_and_nothing_is_created(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert check_out_dir(Path("a/b/c")) == tmp_path / "a/b/c"
    assert os.listdir(tmp_path) == []  # the probe folder is gone again
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "metrics").mkdir()
    assert check_out_dir(tmp_path / "old") == tmp_path / "old"
    assert os.listdir(tmp_path / "old") == ["metrics"]


def test_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    assert refusal(tmp_path / "f") == f"--out {tmp_path / 'f'} is a file, not a folder\n  {HINT}"


def test_a_path_under_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    assert refusal(tmp_path / "f" / "a" / "b") == (
        f"--out {tmp_path / 'f/a/b'}: {tmp_path / 'f'} is a file, so no folder can be made under it\n  {HINT}")


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc")
def test_a_folder_that_cannot_be_created_is_refused():
    assert refusal(Path("/proc/irmap-out")).startswith("--out /proc/irmap-out: the folder cannot be created (in /proc): ")


@pytest.mark.parametrize("name, kind", [(".run", "file"), ("metrics", "file"), ("state", "file"), ("metrics.json", "folder")])
def test_what_a_launch_writes_must_not_be_in_the_way(tmp_path, name, kind):
    (tmp_path / name).mkdir() if kind == "folder" else (tmp_path / name).write_text("x")
    other = "folder" if kind == "file" else "file"
    assert refusal(tmp_path) == (f"--out {tmp_path}: {tmp_path / name} is a {kind}, but a launch writes a {other} there\n"
                                 f"  remove or rename {tmp_path / name}, or {HINT}")


def test_launch_prints_the_refusal_and_starts_nothing(tmp_path, capsys):
    manifest = tmp_path / "m.yaml"
    manifest.write_text("session: outfile\nnodes:\n  grid: {kind: grid, config: {learners: [classic]}}\n")
    (tmp_path / "f").write_text("x")
    assert main(["launch", str(manifest), "--out", str(tmp_path / "f" / "out")]) == 2
    err = capsys.readouterr().err
    assert err == f"error: --out {tmp_path / 'f/out'}: {tmp_path / 'f'} is a file, so no folder can be made under it\n  {HINT}\n"
    assert running() == [] and (tmp_path / "f").read_text() == "x"


def _env() -> dict[str, str]:
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join(filter(None, [str(THIRDPARTY), e.get("PYTHONPATH")]))
    return e


def test_an_out_folder_of_a_live_session_is_refused_whatever_its_name(tmp_path):
    (tmp_path / "first.yaml").write_text(IDLE.format(name="first"))
    (tmp_path / "second.yaml").write_text(IDLE.format(name="second"))
    out = tmp_path / "shared"
    log = open(tmp_path / "first.log", "w")
    first = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(tmp_path / "first.yaml"),
                              "--out", str(out)], stdout=log, stderr=subprocess.STDOUT, env=_env())
    try:
        deadline = time.monotonic() + 60  # a safety net: the registry entry and the run spec come within seconds
        while not ([e for e in running() if e.session == "first"] and (out / ".run" / "idle.json").exists()):
            assert first.poll() is None and time.monotonic() < deadline, (tmp_path / "first.log").read_text()
            time.sleep(0.05)
        (entry,) = running()
        assert entry.out_dir == str(out)  # registered resolved, so another working directory compares equal
        before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / ".run").glob("*.json")
                  if not p.name.endswith(".hb.json")}
        # the same folder by a relative path, from another working directory
        second = subprocess.run([sys.executable, "-m", "irmap.framework.cli", "launch", str(tmp_path / "second.yaml"),
                                 "--out", "shared"], capture_output=True, text=True, timeout=60, env=_env(),
                                cwd=tmp_path)
        assert second.returncode == 2, second.stderr
        assert second.stderr == (f"error: --out shared ({out}): session 'first' (launcher pid {first.pid}) is running and "
                                 f"writes there\n  {HINT}, or stop that session first\n")
        after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in (out / ".run").glob("*.json")
                 if not p.name.endswith(".hb.json")}
        assert after == before and list(before) == ["idle.json"]
        assert [e.session for e in running()] == ["first"]
    finally:
        if first.poll() is None:
            first.send_signal(signal.SIGINT)
        assert first.wait(timeout=60) == 0, (tmp_path / "first.log").read_text()
