"""The ``rerun`` command and the recording files, for the Rerun logger (plugins/rerun_logger.py).

The logger runs the command itself (the web viewer, ``rerun rrd merge`` and
``verify`` when it repairs a recording its killed predecessor left), always
the executable and never the pip wrapper around it (a signal to the wrapper
would leave its child running), always with ``CI`` set (no usage analytics),
and always so that the child dies with the logger (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import ipaddress
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

from irmap.framework.bus import LOOPBACK

#: how long one ``rerun rrd merge`` or ``verify`` may take (s)
MERGE_TIMEOUT_S = 120.0


def last_scan(path: Path, recording_id: str) -> int:
    """The highest ``scan`` at which the recording ``recording_id`` in ``path`` holds a scan; -1 if none."""
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    from irmap.plugins.rerun_view import ROBOT_ENTITY, SCAN_SEQ

    reader = RrdReader(str(path))
    stores = [s for s in reader.recordings() if s.recording_id == recording_id]
    last = -1
    for store in stores[:1]:
        chunks = reader.stream(store=store).filter(content=f"/{ROBOT_ENTITY}", has_timeline=SCAN_SEQ, is_static=False)
        for chunk in chunks.to_chunks():
            seqs = chunk.to_record_batch().column(SCAN_SEQ)
            if len(seqs):
                last = max(last, int(pc.max(seqs).as_py()))
    return last


def host(bind: str) -> str:
    """Where a client on this machine reaches a listener bound to ``bind``."""
    ip = ipaddress.ip_address(bind)
    if ip.is_unspecified:
        return LOOPBACK
    return f"[{ip}]" if ip.version == 6 else str(ip)


def port_free(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host.strip("[]"), port), timeout=0.5):
            return True
    except OSError:
        return False


def rerun_cli() -> str:
    """The ``rerun`` command a user types (a Python wrapper, when pip installed it)."""
    viewer = Path(sys.executable).parent / "rerun"
    return str(viewer) if viewer.exists() else "rerun"


def rerun_binary() -> str:
    """The executable the wrapper runs as its own child: this node runs it directly, since a signal to the
    wrapper, or its death, would leave that child running (and listening)."""
    if os.environ.get("RERUN_CLI_PATH"):  # the wrapper's own override
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli
    except ImportError:
        return rerun_cli()
    exe = Path(rerun_cli.__file__).parent / "rerun"
    return str(exe) if exe.is_file() else rerun_cli()


def cli_env() -> dict[str, str]:
    # the rerun command reports usage unless CI is set (to anything); the SDK reports none: neither does this node
    return dict(os.environ, CI=os.environ.get("CI", "1"))


def die_with_us():
    """A ``preexec_fn``: the child gets SIGKILL when this process dies, however it dies (Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    prctl, parent = ctypes.CDLL(None, use_errno=True).prctl, os.getpid()  # resolved before the fork

    def preexec() -> None:
        prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # it died before we asked
            os._exit(1)

    return preexec


def spawn(cmd: list[str], out) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=cli_env(),
                            preexec_fn=die_with_us())


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    try:
        with subprocess.Popen([rerun_binary(), *args], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=cli_env(), preexec_fn=die_with_us()) as proc:
            try:
                out, err = proc.communicate(timeout=MERGE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
                err += f"\ntimed out after {MERGE_TIMEOUT_S:g} s"
            return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    except OSError as exc:  # no rerun command
        return subprocess.CompletedProcess([rerun_binary(), *args], 127, "", str(exc))


def end(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
