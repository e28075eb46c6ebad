"""map_server maps read as nav2 reads them (framework/mapping/ros_map.py, irmap import-map)."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
import yaml

from irmap.framework.cli import main
from irmap.framework.errors import ManifestError
from irmap.framework.mapping.occupancy import FREE_P, OCCUPIED_P, load_npz, probability, save_npz, save_ros_map
from irmap.framework.mapping.ros_map import load_ros_map, score_against

RES = 0.025


def write_map(tmp_path, pixels: np.ndarray, name="m", image=None, **meta):
    img = tmp_path / f"{name}.pgm"
    if image is None:
        h, w = pixels.shape
        img.write_bytes(b"P5\n# a comment\n%d %d\n255\n" % (w, h) + pixels.astype(np.uint8).tobytes())
    else:
        img = image
    fields = {"image": img.name, "resolution": RES, "origin": [-0.05, 0.1, 0.0], "negate": 0,
              "occupied_thresh": 0.65, "free_thresh": 0.196, **meta}
    yml = tmp_path / f"{name}.yaml"
    yml.write_text(yaml.safe_dump(fields))
    return yml


def png_bytes(px: np.ndarray, filters: list[int]) -> bytes:
    """An 8-bit PNG written with the given filter type per row (an encoder of the PNG spec's filters, here)."""
    h, w, c = px.shape
    rows, prev = [], np.zeros(w * c, np.int32)
    for r in range(h):
        cur = px[r].reshape(-1).astype(np.int32)
        left = np.concatenate([np.zeros(c, np.int32), cur[:-c]])
        upleft = np.concatenate([np.zeros(c, np.int32), prev[:-c]])
        f = filters[r % len(filters)]
        if f == 0:
            pred = np.zeros_like(cur)
        elif f == 1:
            pred = left
        elif f == 2:
            pred = prev
        elif f == 3:
            pred = (left + prev) // 2
        else:
            p = left + prev - upleft
            pa, pb, pc = abs(p - left), abs(p - prev), abs(p - upleft)
            pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, upleft))
        rows.append(bytes([f]) + ((cur - pred) & 255).astype(np.uint8).tobytes())
        prev = cur

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    colour = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


def test_irmaps_own_files_read_back_as_their_trinary_classes(tmp_path):
    rng = np.random.default_rng(3)
    lo = rng.normal(0, 3, (7, 9)).astype(np.float32)
    ob = rng.random((7, 9)) < 0.7
    _pgm, yml = save_ros_map(tmp_path / "map", lo, ob, RES, (-0.1, 0.05))
    dense, meta = load_ros_map(yml)
    p = probability(lo)
    assert meta["mode"] == "trinary" and dense.resolution == RES and list(dense.origin) == [-0.1, 0.05]
    assert np.array_equal(dense.observed, ob & ((p > OCCUPIED_P) | (p < FREE_P)))  # row 0 is the lowest y again
    assert np.all(dense.logodds[ob & (p > OCCUPIED_P)] == 10) and np.all(dense.logodds[ob & (p < FREE_P)] == -10)


def test_negate_scale_raw_and_every_png_filter_as_nav2_reads_them(tmp_path):
    px = np.array([[0, 100, 160, 254], [255, 205, 30, 128]], np.uint8)  # image row 0: the highest y
    shade = (255 - px[::-1]) / 255
    d, _ = load_ros_map(write_map(tmp_path, px))
    want = np.where(shade > 0.65, 100, np.where(shade < 0.196, 0, -1))
    assert np.array_equal(np.where(d.observed, np.where(d.logodds > 0, 100, 0), -1), want)
    d, _ = load_ros_map(write_map(tmp_path, px, "neg", negate=1))
    shade_n = px[::-1] / 255
    assert np.array_equal(d.observed, (shade_n > 0.65) | (shade_n < 0.196))
    d, _ = load_ros_map(write_map(tmp_path, px, "scale", mode="scale"))
    between = (shade >= 0.196) & (shade <= 0.65)
    scaled = np.rint(100 * (shade - 0.196) / (0.65 - 0.196))
    assert np.allclose(probability(d.logodds[between].astype(np.float64)), scaled[between] / 100, atol=1e-4)  # 0: log-odds -10
    d, _ = load_ros_map(write_map(tmp_path, np.array([[0, 50, 100, 101]], np.uint8), "raw", mode="raw"))
    assert d.observed.tolist() == [[True, True, True, False]]
    assert probability(d.logodds[0, 1].astype(np.float64)) == pytest.approx(0.5)
    # the same pixels as a PNG, grey and RGBA, every filter type: the same map as the PGM
    ref, _ = load_ros_map(write_map(tmp_path, px, "ref"))
    for channels in (1, 4):
        img = px[:, :, None].repeat(min(channels, 3), axis=2)
        if channels == 4:
            img = np.concatenate([img, np.full(px.shape + (1,), 255, np.uint8)], axis=2)
        for filters in ([0], [1, 2], [3, 4]):
            path = tmp_path / f"m{channels}{filters[0]}.png"
            path.write_bytes(png_bytes(img, filters))
            got, _ = load_ros_map(write_map(tmp_path, px, f"png{channels}{filters[0]}", image=path))
            assert np.array_equal(got.observed, ref.observed) and np.array_equal(got.logodds, ref.logodds), filters


def test_a_map_that_cannot_be_read_says_what_is_wrong(tmp_path):
    px = np.zeros((2, 2), np.uint8)
    with pytest.raises(ManifestError, match="origin yaw 0.5: irmap's maps are axis-aligned"):
        load_ros_map(write_map(tmp_path, px, origin=[0.0, 0.0, 0.5]))
    with pytest.raises(ManifestError, match="mode 'fuzzy'"):
        load_ros_map(write_map(tmp_path, px, "b", mode="fuzzy"))
    bad = tmp_path / "c.yaml"
    bad.write_text(yaml.safe_dump({"image": "c.pgm", "resolution": RES}))
    with pytest.raises(ManifestError, match="missing origin, negate, occupied_thresh, free_thresh"):
        load_ros_map(bad)
    (tmp_path / "d.pgm").write_bytes(b"GIF89a")
    with pytest.raises(ManifestError, match="neither a binary PGM nor a PNG"):
        load_ros_map(write_map(tmp_path, px, "d", image=tmp_path / "d.pgm"))


def test_maps_are_scored_against_an_imported_one_on_their_common_cells(tmp_path, capsys):
    truth = np.array([[-10, -10, 10], [-10, 10, 10]], np.float32)
    _pgm, yml = save_ros_map(tmp_path / "ref", truth, np.ones((2, 3), bool), RES, (0.0, 0.0))
    guess = np.array([[-10, 10, -10, 0]], np.float32)  # one row, shifted one cell to the left: x from -0.025
    save_npz(tmp_path / "guess.npz", guess, np.array([[True, True, True, False]]), RES, (-RES, 0.0))
    ref, _ = load_ros_map(yml)
    s = score_against(load_npz(tmp_path / "guess.npz"), ref)
    # its cells x = 0 and 0.025 of row 0 are scored: free (right, p ~ 0) and free (wrong, p ~ 1)
    assert s["cells_scored"] == 2 and s["coverage"] == pytest.approx(2 / 6)
    assert s["fitness_all"] == pytest.approx(0.5, abs=1e-4) and np.isnan(s["fitness_occupied"])
    assert main(["import-map", str(yml), "--out", str(tmp_path / "ref.npz"), "--score", str(tmp_path / "guess.npz"),
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["cells_known"] == 6 and report["cells_occupied"] == 3 and (tmp_path / "ref.npz").exists()
    assert report["scores"][str(tmp_path / "guess.npz")]["cells_scored"] == 2
    assert main(["import-map", str(yml)]) == 2
    assert "nothing to do" in capsys.readouterr().err
