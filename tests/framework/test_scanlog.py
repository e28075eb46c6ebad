"""The scan log (framework/scanlog.py): records as the bus carries them, a torn end, a restart's reopening."""

from __future__ import annotations

import numpy as np
import pytest

from irmap.framework import codec
from irmap.framework.messages import Scan
from irmap.framework.scanlog import HEADER, ScanLogError, ScanLogWriter, read_scan_log


def scan(seq: int, robot: str = "k3") -> Scan:
    return Scan(robot=robot, seq=seq, t=seq * 0.016, ir=np.arange(9, dtype=np.float32) + seq,
                pose_true=np.array([0.1, 0.2, seq / 10]), pose_odom=np.array([0.1, 0.2, seq / 11]))


def test_records_are_bus_samples_read_back_in_order(tmp_path):
    path = tmp_path / "scans.irlog"
    w = ScanLogWriter(path)
    for k in range(5):
        w.append(scan(k))
    w.close()
    data = path.read_bytes()
    assert data.startswith(HEADER)
    payload, encoding = codec.encode(scan(0))
    enc = encoding.encode()
    first = len(enc).to_bytes(4, "little") + enc + len(payload).to_bytes(4, "little") + payload
    assert data[len(HEADER):len(HEADER) + len(first)] == first  # exactly what the documentation says
    got = list(read_scan_log(path))
    assert [m.seq for m in got] == [0, 1, 2, 3, 4] and np.array_equal(got[3].ir, scan(3).ir)


def test_a_torn_end_is_not_a_record_and_a_restart_keeps_what_came_before_it(tmp_path):
    path = tmp_path / "scans.irlog"
    w = ScanLogWriter(path)
    for k in range(6):
        for robot in ("a", "b"):
            w.append(scan(k, robot))
    w.close()
    whole = path.read_bytes()
    path.write_bytes(whole[:-7])  # the crash cut b's scan 5
    assert [(m.robot, m.seq) for m in read_scan_log(path)][-2:] == [("b", 4), ("a", 5)]
    again = ScanLogWriter(path, keep_below=4)  # the slowest consumer had done scan 3: 4 and on are sent again
    assert (again.last, again.has(scan(3, "b")), again.has(scan(4, "a"))) == ({"a": 3, "b": 3}, True, False)
    for k in range(4, 6):
        for robot in ("a", "b"):
            again.append(scan(k, robot))
    again.close()
    assert path.read_bytes() == whole
    path.write_bytes(whole[:-7])
    cut = ScanLogWriter(path, keep_below=10)  # everything kept but the torn record, which is cut off
    assert cut.last == {"a": 5, "b": 4}
    cut.close()
    assert path.read_bytes() == whole[:whole.rfind(b"application/msgpack") - 4]


def test_a_file_that_is_not_a_log_is_refused(tmp_path):
    bad = tmp_path / "x.irlog"
    bad.write_bytes(b"hello")
    with pytest.raises(ScanLogError, match="not an irmap scan log"):
        list(read_scan_log(bad))
    bad.write_bytes(HEADER[:-4] + (9).to_bytes(4, "little"))
    with pytest.raises(ScanLogError, match="another format version"):
        list(read_scan_log(bad))


def test_records_a_crash_lost_below_the_resume_point_are_written_again_by_the_resimulation(tmp_path):
    path = tmp_path / "scans.irlog"
    w = ScanLogWriter(path)
    ends = []
    for k in range(6):
        w.append(scan(k))
        w.flush()
        ends.append(path.stat().st_size)
    w.close()
    whole = path.read_bytes()
    path.write_bytes(whole[:ends[2]])  # the buffer lost scans 3 to 5; the consumers had done 4 (resume at 5)
    again = ScanLogWriter(path, keep_below=5)
    assert [again.has(scan(k)) for k in range(6)] == [True, True, True, False, False, False]
    for k in range(3, 6):  # 3 and 4 re-simulated (logged as the log lacks them), 5 on published
        again.append(scan(k))
    again.close()
    assert path.read_bytes() == whole
