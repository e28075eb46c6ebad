"""The scan log: every scan a session published, once each, in a file of its output folder (issue #14).

The Rerun recording drops what it must to keep up; the log drops nothing. The
simulator writes it (``sim.scan_log``, default ``scans.irlog``): each scan as it
is published, in order. A restarted simulator keeps the records of the scans
published before its crash, writes again those it re-simulates that the file
lost, and goes on: each scan is in the file exactly once, and the file is the
same bytes as an undisturbed run's.

**Format** (docs/protocol.md, "The scan log", is the normative text): the 8
bytes ``IRMAPLOG``, a u32 little-endian format version (1), then records, each

    u32 LE  E: the length of the encoding
    E bytes    the encoding, ASCII: the bus's (``application/msgpack;irmap.Scan/2``)
    u32 LE  P: the length of the payload
    P bytes    the payload: the MessagePack map the bus carries (docs/protocol.md section 4)

so a record is exactly a bus sample, and anything that decodes irmap's
messages reads the file. A record cut short at the end (a crash while writing)
is not a record: readers stop before it, and a writer reopening the file cuts it off.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import BinaryIO, Iterator

from irmap.framework import codec
from irmap.framework.errors import DecodeError, IrmapError, ManifestError
from irmap.framework.messages import Message
from irmap.framework.paths import ValidFile

MAGIC = b"IRMAPLOG"
VERSION = 1
HEADER = MAGIC + struct.pack("<I", VERSION)
#: the default file name in a session's output folder
DEFAULT_NAME = "scans.irlog"
_MAX_ENCODING = 256


class ScanLogError(IrmapError):
    """A file that is not a scan log, or one whose records do not decode."""


def _records(f: BinaryIO, path: Path) -> Iterator[tuple[int, str, bytes]]:
    """(offset after the record, encoding, payload) of each complete record."""
    head = f.read(len(HEADER))
    if head[:len(MAGIC)] != MAGIC:
        raise ScanLogError(f"{path}: not an irmap scan log (no {MAGIC.decode()} header)",
                           ["give the scans.irlog of a session's output folder"])
    if len(head) < len(HEADER) or struct.unpack("<I", head[len(MAGIC):])[0] != VERSION:
        raise ScanLogError(f"{path}: a scan log of another format version",
                           [f"this irmap reads version {VERSION}: use the irmap that wrote it"])
    while True:
        raw = f.read(4)
        if len(raw) < 4:
            return
        (e,) = struct.unpack("<I", raw)
        if e > _MAX_ENCODING:
            raise ScanLogError(f"{path}: a record at byte {f.tell() - 4} has a {e}-byte encoding: the file is damaged")
        encoding = f.read(e)
        raw = f.read(4)
        if len(encoding) < e or len(raw) < 4:
            return
        (n,) = struct.unpack("<I", raw)
        if n > codec.MAX_PAYLOAD:
            raise ScanLogError(f"{path}: a record at byte {f.tell() - 4 - e - 4} claims {n} bytes: the file is damaged")
        payload = f.read(n)
        if len(payload) < n:
            return
        yield f.tell(), encoding.decode("ascii", errors="replace"), payload


def read_scan_log(path: str | Path) -> Iterator[Message]:
    """Every message of the log, decoded, in order (a torn last record is left out)."""
    path = Path(path)
    with open(path, "rb") as f:
        for end, encoding, payload in _records(f, path):
            try:
                yield codec.decode(payload, encoding)
            except DecodeError as exc:
                raise ScanLogError(f"{path}: the record ending at byte {end} does not decode", [str(exc)]) from None


class ScanLogWriter:
    """Appends scans to ``path``. ``keep_below``: reopening after a restart, the records of scans with a seq
    below it are kept (what was published before the crash), the rest cut off; ``None``: a new file."""

    def __init__(self, path: str | Path, keep_below: int | None = None):
        self.path = Path(path)
        self.last: dict[str, int] = {}  # per robot, the highest seq in the file
        if keep_below is not None and self.path.exists() and self.path.stat().st_size >= len(HEADER):
            keep = len(HEADER)
            with open(self.path, "rb") as f:
                for end, encoding, payload in _records(f, self.path):
                    try:
                        msg = codec.decode(payload, encoding)
                    except DecodeError:  # damaged: cut there, as a torn record; what follows is written again
                        break
                    if msg.seq >= keep_below:
                        break
                    keep, self.last[msg.robot] = end, msg.seq
            self._f = open(self.path, "r+b")
            self._f.truncate(keep)
            self._f.seek(keep)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")
            self._f.write(HEADER)

    def append(self, msg: Message) -> None:
        payload, encoding = codec.encode(msg)
        enc = encoding.encode("ascii")
        self._f.write(struct.pack("<I", len(enc)) + enc + struct.pack("<I", len(payload)) + payload)
        self.last[msg.robot] = max(self.last.get(msg.robot, -1), msg.seq)

    def has(self, msg: Message) -> bool:
        """Whether the file holds ``msg``'s scan already (a restart re-simulating what it published before)."""
        return msg.seq <= self.last.get(msg.robot, -1)

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


def check_scan_log(path: Path) -> None:
    """A manifest's scan log (``sim.replay``): a file that starts as one (its records are read when replayed)."""
    with open(path, "rb") as f:
        head = f.read(len(HEADER))
    if head[:len(MAGIC)] != MAGIC:
        raise ManifestError(f"{path}", ["not an irmap scan log: give a session's scans.irlog"])
    if head != HEADER:
        raise ManifestError(f"{path}", [f"a scan log of another format version (this irmap reads {VERSION})"])


#: a config field naming a scan log, relative to the manifest's folder
ScanLogFile = ValidFile(check_scan_log, "scan log")
