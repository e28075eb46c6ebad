"""The conventions every ``irmap`` command keeps (docs/cli.md), run as a user would: real processes.

Exit codes from one table, errors on stderr with nothing on stdout, ``--json``
that parses with the documented keys, progress bars on a terminal only,
``--quiet`` everywhere, plain help with a description, completion scripts.
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import shutil
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import pytest

from irmap.framework.errors import ExitCode

REPO = Path(__file__).resolve().parents[2]
WORLDS = REPO / "deploy" / "worlds"
RST = ("``", ":mod:", ":func:", ":class:", ":meth:")


def irmap(*args: str, cwd: Path = REPO, env: dict | None = None, timeout: float = 120, **kw):
    return subprocess.run([sys.executable, "-m", "irmap.framework.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout, **kw)


def on_a_terminal(*args: str, cwd: Path) -> tuple[int, bytes]:
    """Run ``irmap ARGS`` with stderr on a pseudo-terminal 100 columns wide; its exit code and what it drew there."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # tqdm draws nothing 0 columns wide
    drawn: list[bytes] = []

    def read() -> None:
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: every writer has closed the terminal
                return
            if not chunk:
                return
            drawn.append(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        proc = subprocess.run([sys.executable, "-m", "irmap.framework.cli", *args], stdout=subprocess.PIPE,
                              stderr=slave, cwd=cwd, timeout=120)
    finally:
        os.close(slave)
    reader.join(10)
    os.close(master)
    return proc.returncode, b"".join(drawn)


# -- one table of exit codes ----------------------------------------------------------------------------------------


def table_rows(markdown: str, header: str) -> dict[int, str]:
    """The rows of the Markdown table whose header row starts with ``| header |``: code -> meaning."""
    lines = markdown.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {header} |"))
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[int(cells[0])] = cells[1]
    return rows


def test_the_exit_codes_are_one_table_and_the_docs_and_help_give_it():
    assert [int(c) for c in ExitCode] == [0, 1, 2, 3, 4, 130]
    for doc, header in ((REPO / "docs" / "cli.md", "code"), (REPO / "README.md", "exit code")):
        assert sorted(table_rows(doc.read_text(), header)) == [int(c) for c in ExitCode], doc
    help_text = irmap("--help").stdout
    listed = re.findall(r"^  (\d+) +\S", help_text.split("exit status (every command):")[1], re.M)
    assert [int(c) for c in listed] == [int(c) for c in ExitCode]
    from irmap.framework import launcher
    from irmap.plugins.swap_cli import SwapUnknown

    assert (launcher.EXIT_OK, launcher.EXIT_FAILED, launcher.EXIT_LOST) == (ExitCode.OK, ExitCode.FAILURE,
                                                                         ExitCode.LOST)
    assert SwapUnknown("the commit got no answer").exit_code == ExitCode.LOST  # the outcome is not known


def test_errors_go_to_stderr_with_their_exit_code_and_nothing_on_stdout(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    cases = {
        ("check", str(tmp_path / "missing.yaml")): (ExitCode.USAGE, "cannot read file"),
        ("check", str(tmp_path / "missing.yaml"), "--json"): (ExitCode.USAGE, "cannot read file"),
        ("launch", "demo", "--no-such-option"): (ExitCode.USAGE, "unrecognized arguments: --no-such-option"),
        ("nodes", "--json"): (ExitCode.USAGE, "no irmap session is running"),
        ("map", "get", "--json"): (ExitCode.USAGE, "no irmap session is running"),
        ("swap", "nn"): (ExitCode.USAGE, "give MODEL.onnx or --commit TOKEN"),
        ("evaluate", "--models", "nn", "nope", "--out", str(tmp_path / "ev"), "--json"):
            (ExitCode.USAGE, "no model nope in "),
        ("world", "check", str(tmp_path / "missing.yaml")): (ExitCode.USAGE, "missing.yaml"),
        # a file that cannot be written is a failure while running, told without a traceback
        ("world", "random", "--seed", "1", "--out", str(a_file / "x.yaml")): (ExitCode.FAILURE, str(a_file)),
        ("completion", "fish"): (ExitCode.USAGE, "invalid choice: 'fish'"),
        (): (ExitCode.USAGE, "usage: irmap"),
    }
    for args, (code, said) in cases.items():
        r = irmap(*args, cwd=tmp_path)
        assert (r.returncode, r.stdout) == (code, ""), (args, r.returncode, r.stdout, r.stderr)
        assert said in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "ev").exists()  # refused before anything was written


# -- help ------------------------------------------------------------------------------------------------------------


def every_parser():
    import argparse

    from irmap.framework.cli import build_parser

    def walk(p, path):
        yield path, p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, child in action.choices.items():
                    yield from walk(child, (*path, name))

    return list(walk(build_parser(), ()))


def test_every_command_has_a_plain_description_and_quiet():
    parsers = every_parser()
    names = {" ".join(path) for path, _ in parsers}
    assert {"check", "launch", "nodes", "echo", "completion", "map get", "map save", "world check", "dataset",
            "train", "tune", "evaluate", "calibrate", "swap"} <= names
    for path, p in parsers:
        text = p.format_help()
        assert p.description and p.description.strip(), f"irmap {' '.join(path)}: no description"
        assert not [m for m in RST if m in text], f"irmap {' '.join(path)} --help shows markup:\n{text}"
        runs = not any(type(a).__name__ == "_SubParsersAction" for a in p._actions)
        if path and runs:
            assert "--quiet" in p._option_string_actions, f"irmap {' '.join(path)}: no --quiet"


@pytest.mark.parametrize("command", [("dataset",), ("train",), ("tune",), ("nodes",), ("map", "get"),
                                     ("world", "check"), ("evaluate",)])
def test_help_as_printed_is_plain_text_with_a_description(command):
    r = irmap(*command, "--help")
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    usage, _, rest = r.stdout.partition("\n\n")
    description = rest.split("\n\n")[0]
    assert usage.startswith(f"usage: irmap {' '.join(command)}") and len(description) > 40, r.stdout
    assert not description.startswith(("positional arguments", "options")), r.stdout
    assert not [m for m in RST if m in r.stdout], r.stdout


# -- progress bars: on a terminal only -------------------------------------------------------------------------------


def test_progress_bars_are_drawn_on_a_terminal_only_and_never_with_quiet(tmp_path):
    square = str(WORLDS / "train_square.yaml")
    data = tmp_path / "d.npz"
    piped = irmap("dataset", "--world", square, "--duration", "0.5", "--out", str(data), cwd=tmp_path)
    assert piped.returncode == 0 and piped.stdout.startswith(f"{data}: 31 scans"), piped.stderr
    assert "\r" not in piped.stderr and "dataset:" not in piped.stderr, piped.stderr
    # the control: the same command on a terminal draws its bar, and --quiet draws none there either
    rc, drawn = on_a_terminal("dataset", "--world", square, "--duration", "0.5", "--out", str(tmp_path / "t.npz"),
                              cwd=tmp_path)
    assert rc == 0 and b"\rdataset: 100%" in drawn, drawn
    rc, drawn = on_a_terminal("dataset", "--world", square, "--duration", "0.5", "--out", str(tmp_path / "q.npz"),
                              "--quiet", cwd=tmp_path)
    assert rc == 0 and b"dataset:" not in drawn, drawn
    # the other commands with a bar, into a pipe
    for args in (("calibrate", "--samples", "10", "--out", str(tmp_path / "cal")),
                 ("train", "--learner", "nn", "--epochs", "2", "--data", str(data), "--out", str(tmp_path / "nn.onnx")),
                 ("tune", "--model", str(REPO / "learners_onnx/models/nn.onnx"), "--data", str(data),
                  "--out", str(tmp_path / "tuned.onnx"))):
        r = irmap(*args, cwd=tmp_path)
        assert r.returncode == 0, (args, r.stderr)
        assert "\r" not in r.stderr and "%|" not in r.stderr, (args, r.stderr)
        assert r.stdout.strip(), args  # the result still prints


# -- completion ------------------------------------------------------------------------------------------------------


def test_completion_scripts_for_bash_zsh_and_tcsh_complete_the_commands(tmp_path):
    scripts = {}
    for shell in ("bash", "zsh", "tcsh"):
        r = irmap("completion", shell)
        assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
        scripts[shell] = r.stdout
    assert scripts["zsh"].startswith("#compdef irmap")
    for shell, script in scripts.items():
        assert all(c in script for c in ("launch", "nodes", "evaluate", "calibrate")), shell  # plugins' too
    assert "complete irmap" in scripts["tcsh"]
    bash = tmp_path / "irmap.bash"
    bash.write_text(scripts["bash"])
    complete = ('source "$1"; shift; COMP_WORDS=("$@"); COMP_CWORD=$(( $# - 1 )); '
                'COMP_LINE="$*"; COMP_POINT=${#COMP_LINE}; _shtab_irmap; printf "%s\\n" "${COMPREPLY[@]}"')

    def candidates(*words: str) -> list[str]:
        r = subprocess.run(["bash", "-c", complete, "complete", str(bash), "irmap", *words], capture_output=True,
                           text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        return r.stdout.split()

    assert candidates("la") == ["launch"]
    assert candidates("map", "") == ["get", "save"]
    assert candidates("completion", "") == ["bash", "zsh", "tcsh"]
    assert "--json" in candidates("map", "get", "--j")
    if shutil.which("zsh"):
        zsh = tmp_path / "_irmap"
        zsh.write_text(scripts["zsh"])
        assert subprocess.run(["zsh", "-n", str(zsh)], capture_output=True, timeout=30).returncode == 0


# -- --json of evaluate: the session's log stays off stdout ----------------------------------------------------------


def test_evaluate_json_is_alone_on_stdout_with_the_documented_keys(tmp_path):
    out = tmp_path / "ev"
    r = irmap("evaluate", "--duration", "2", "--models", "nn", "--out", str(out), "--json", cwd=tmp_path, timeout=170)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads(r.stdout)  # the launcher's lines went to stderr
    assert "launch |" in r.stderr and "done (sim finished)" in r.stderr
    assert set(report) == {"world", "duration_s", "seed", "controller", "models", "command", "out", "files", "rows"}
    assert report["models"] == ["nn"] and report["seed"] == 1 and report["duration_s"] == 2.0
    assert report["controller"] == "wander"
    assert all(Path(p).exists() for p in report["files"].values()), report["files"]
    rows = {row["stream"]: row for row in report["rows"]}
    assert list(rows) == ["classic", "nn"]
    keys = {"stream", "heldout_mse", "fitness_all", "fitness_occupied", "thr_all", "thr_occupied", "coverage",
            "cells_scored", "step_ms_median", "step_ms_p99", "ism", "paper"}
    assert all(set(row) == keys for row in rows.values())
    assert rows["classic"]["paper"] is None and rows["classic"]["heldout_mse"] is None
    assert rows["nn"]["paper"] == {"method": "Neural Network", "mse": 0.1269, "fitness_all": 0.8641,
                                   "fitness_occupied": 0.741, "time_step_s": 1.43}
    assert 0 < rows["nn"]["fitness_all"] <= 1 and rows["nn"]["cells_scored"] > 0 and rows["nn"]["heldout_mse"] > 0


# -- a live session: launch --quiet, nodes / map --json, refusals ----------------------------------------------------


def test_a_live_session_answers_json_and_refusals_exit_4(tmp_path):
    from irmap.framework.bus import Bus
    from irmap.framework.errors import ManifestError
    from irmap.framework.messages import MapSnapshot
    from irmap.framework.sessions import find

    manifest = tmp_path / "m.yaml"
    manifest.write_text(f"""\
session: conventions
nodes:
  sim:
    kind: sim
    ends_session: true
    config: {{world: {WORLDS / 'demo.yaml'}, duration_s: 300, realtime: true, consumers: [classic, nn, grid]}}
  classic: {{kind: classic}}
  nn: {{kind: onnx_learner, config: {{model: {REPO / 'learners_onnx/models/nn.onnx'}}}}}
  grid: {{kind: grid, config: {{learners: [classic, nn]}}}}
""")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not an onnx file " * 20)
    launch = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "launch", str(manifest), "--out",
                               str(tmp_path / "out"), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    impostor = None
    try:
        deadline = time.monotonic() + 90
        got = irmap("map", "get", "--json")
        while got.returncode != 0 or not all(m["cells_observed"] for m in json.loads(got.stdout)["maps"]):
            assert time.monotonic() < deadline and launch.poll() is None, got.stdout + got.stderr
            time.sleep(0.3)
            got = irmap("map", "get", "--json")
        entry = find("conventions")
        # a registry whose entry for this session holds the wrong password: the router lets nobody in with it
        # (Zenoh gives up after 10 s, so this one runs beside the checks below)
        other = tmp_path / "other_registry"
        other.mkdir(mode=0o700)
        record = json.loads((Path(os.environ["IRMAP_STATE_DIR"]) / entry.filename).read_text())
        password = record["auth"]["password"]
        record["auth"]["password"] = ("y" if password[0] == "x" else "x") + password[1:]
        (other / entry.filename).write_text(json.dumps(record))
        (other / entry.filename).chmod(0o600)
        impostor = subprocess.Popen([sys.executable, "-m", "irmap.framework.cli", "nodes", "--json"],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    env=dict(os.environ, IRMAP_STATE_DIR=str(other)))

        maps = json.loads(got.stdout)
        assert (maps["session"], maps["robot"]) == ("conventions", "k3")
        assert [m["learner"] for m in maps["maps"]] == ["classic", "nn"]
        for m in maps["maps"]:
            assert set(m) == {"learner", "seq", "shape", "resolution", "origin", "cells_observed"}
            assert m["seq"] >= 0 and m["resolution"] == 0.025 and len(m["origin"]) == 2
            assert 0 < m["cells_observed"] <= m["shape"][0] * m["shape"][1]

        saved = irmap("map", "save", str(tmp_path / "now"), "--learner", "classic", "--json")
        assert saved.returncode == 0, saved.stderr
        [one] = json.loads(saved.stdout)["maps"]
        assert one["learner"] == "classic" and one["files"][0] == str(tmp_path / "now_classic.npz")
        assert all(Path(f).is_file() for f in one["files"]) and len(one["files"]) == 3

        nodes = irmap("nodes", "--json")
        assert nodes.returncode == 0, nodes.stderr
        listed = json.loads(nodes.stdout)
        assert listed["session"] == "conventions"
        assert sorted(n["node"] for n in listed["nodes"]) == ["classic", "grid", "nn", "sim"]
        assert all({"kind", "pid", "uptime_s", "received", "rejected", "published", "extra"} <= set(n)
                   for n in listed["nodes"]), listed

        missing = irmap("map", "get", "--learner", "nope", "--timeout", "2", "--json")
        assert (missing.returncode, missing.stdout) == (ExitCode.USAGE, "")
        assert "no map for learner 'nope'" in missing.stderr

        # a map server that refuses: its error reply is a refusal, exit code 4
        def refuse(_key: str, _payload: bytes):
            raise ManifestError("maps of learner 'refuser' are not for you")

        with Bus.client(entry.endpoints, auth=entry.credentials) as bus:
            bus.serve(MapSnapshot.key_pattern("conventions", robot="k3", learner="refuser"), refuse)
            for _ in range(20):  # until the router knows of the new queryable
                refused = irmap("map", "get", "--learner", "refuser", "--timeout", "2")
                if refused.returncode != ExitCode.USAGE:
                    break
                time.sleep(0.25)
        assert (refused.returncode, refused.stdout) == (ExitCode.REFUSED, ""), refused.stderr
        assert "the grid refused the map request: maps of learner 'refuser' are not for you" in refused.stderr

        # the learner refuses a model that is no model, and a token it never gave: 4, nothing changed
        refused = irmap("swap", "nn", str(garbage), "--timeout", "10")
        assert (refused.returncode, refused.stdout) == (ExitCode.REFUSED, ""), refused.stderr
        assert f"nn did not swap to {garbage}" in refused.stderr and "not a usable irmap model" in refused.stderr
        unknown = irmap("swap", "nn", "--commit", "0123456789abcdef", "--timeout", "10", "--quiet")
        assert (unknown.returncode, unknown.stdout) == (ExitCode.REFUSED, ""), unknown.stderr
        assert unknown.stderr.startswith("error: nn did not swap to the model prepared as 0123456789abcdef")
        # bad input is not a refusal: a node that nothing answers for
        nobody = irmap("swap", "nope", str(garbage), "--timeout", "2")
        assert (nobody.returncode, nobody.stdout) == (ExitCode.USAGE, "")
        assert "no answer from learner 'nope'" in nobody.stderr

        out, err = impostor.communicate(timeout=60)
        assert (impostor.returncode, out) == (ExitCode.REFUSED, ""), err
        assert "the router of session 'conventions'" in err and "refused those of its registry entry" in err
        assert password not in err and record["auth"]["password"] not in err
        assert launch.poll() is None  # all of it while the session ran
    finally:
        for proc in (impostor, launch):  # Ctrl-C: the session ends as at the end of its run
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        stdout, stderr = launch.communicate(timeout=120)
        if impostor is not None:
            impostor.communicate(timeout=60)
    assert launch.returncode == ExitCode.OK, stdout + stderr
    # --quiet: the summary line alone, no log line of the launcher or of a node
    assert stdout.startswith("scans published ") and stdout.count("\n") == 1 and "classic: integrated" in stdout, stdout
    assert "launch |" not in stdout + stderr
    assert (tmp_path / "out" / "logs" / "grid.log").read_text()  # the logs are kept all the same
