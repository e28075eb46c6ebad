"""ROS map_server maps read into irmap's map form (issue #14: ``irmap import-map``), as nav2 reads them.

nav2's ``map_io.cpp`` (``loadMapFromFile``) is the reference: a YAML file with
``image`` (relative to the YAML's folder), ``resolution``, ``origin`` [x, y, yaw],
``negate``, ``occupied_thresh``, ``free_thresh`` and ``mode`` (``trinary`` by
default, ``scale`` or ``raw``); each pixel's shade is ``(255 - v) / 255``
(``v / 255`` with ``negate``; a colour pixel's value is the mean of its channels);
image row 0 is the highest y. Then

- trinary: shade > occupied_thresh is occupied (100), shade < free_thresh free (0),
  anything between unknown (-1);
- scale: the same ends, and between them ``round(100 (shade - free) / (occupied - free))``;
  a pixel with alpha below 255 is unknown;
- raw: the pixel value itself is the occupancy (0..100; anything else unknown).

irmap's form (``DenseMap``): a known cell is observed with log-odds ``logit(value / 100)``
clamped to the grid's clamp (so 100 and 0 are +10 and -10), an unknown one is not
observed. Images: binary PGM (P5, 8 bit) and PNG (8 bit grey, grey + alpha, RGB or
RGBA, not interlaced): map_saver writes PGM, many tools PNG.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import yaml

from irmap.framework.errors import ManifestError
from irmap.framework.mapping.occupancy import DEFAULT_CLAMP, DenseMap, logodds

MODES = ("trinary", "scale", "raw")


def _pgm(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    parts, pos = [], 2
    while len(parts) < 3:  # width, height, maxval, each after whitespace and comments
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        parts.append(int(data[pos:end]))
        pos = end
    w, h, maxval = parts
    pos += 1  # the single whitespace before the pixels
    if maxval != 255 or len(data) - pos < w * h:
        raise ManifestError(f"{path}: a PGM of {maxval} levels or short of its {w} x {h} pixels",
                            ["give an 8-bit binary PGM (P5), as map_saver writes"])
    return np.frombuffer(data[pos:pos + w * h], np.uint8).reshape(h, w).astype(np.float64), None


def _png(data: bytes, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    pos, idat, ihdr = 8, b"", None
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    if ihdr is None:
        raise ManifestError(f"{path}: a PNG without its header chunk")
    w, h, depth, colour, _comp, _filt, interlace = ihdr
    channels = {0: 1, 4: 2, 2: 3, 6: 4}.get(colour)
    if depth != 8 or channels is None or interlace:
        raise ManifestError(f"{path}: a PNG of {depth}-bit colour type {colour}{' interlaced' if interlace else ''}",
                            ["give an 8-bit grey, grey + alpha, RGB or RGBA PNG, not interlaced, or a PGM"])
    raw = zlib.decompress(idat)
    stride = w * channels
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int32)
    for r in range(h):
        f, line = raw[r * (stride + 1)], np.frombuffer(raw, np.uint8, stride, r * (stride + 1) + 1).astype(np.int32)
        cur = np.zeros(stride, np.int32)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) & 255
        else:  # Sub, Average, Paeth depend on the pixel to the left: byte by byte
            for i in range(stride):
                a = cur[i - channels] if i >= channels else 0
                b, c = prev[i], prev[i - channels] if i >= channels else 0
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[i] = (line[i] + pred) & 255
        out[r], prev = cur, cur
    px = out.reshape(h, w, channels).astype(np.float64)
    alpha = px[:, :, -1] if channels in (2, 4) else None
    colour_channels = px[:, :, :3] if channels >= 3 else px[:, :, :1]
    return colour_channels.mean(axis=2), alpha


def load_ros_map(path: str | Path) -> tuple[DenseMap, dict]:
    """A map_server map (its YAML file) as irmap's map, and the YAML's fields; :class:`ManifestError` naming the
    file and what is wrong otherwise."""
    path = Path(path)
    try:
        meta = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ManifestError(f"{path}: cannot read it as a map_server YAML file", [str(exc).splitlines()[0]]) from None
    if not isinstance(meta, dict):
        raise ManifestError(f"{path}: not a map_server YAML file (a mapping with image, resolution, origin)")
    missing = [k for k in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh") if k not in meta]
    if missing:
        raise ManifestError(f"{path}: missing {', '.join(missing)}", ["a map_server YAML file has image, resolution, "
                                                                     "origin, negate, occupied_thresh, free_thresh"])
    mode = meta.get("mode", "trinary")
    origin = meta["origin"]
    problems = []
    if mode not in MODES:
        problems.append(f"mode {mode!r}: one of {', '.join(MODES)}")
    if not (isinstance(origin, list) and len(origin) == 3 and all(isinstance(v, (int, float)) for v in origin)):
        problems.append(f"origin {origin!r}: [x, y, yaw]")
    elif abs(float(origin[2])) > 1e-9:
        problems.append(f"origin yaw {origin[2]}: irmap's maps are axis-aligned; rotate the image and give yaw 0")
    if not (isinstance(meta["resolution"], (int, float)) and meta["resolution"] > 0):
        problems.append(f"resolution {meta['resolution']!r}: a positive cell size in m")
    occ, free = meta["occupied_thresh"], meta["free_thresh"]
    if not (isinstance(occ, (int, float)) and isinstance(free, (int, float)) and 0 <= free < occ <= 1):
        problems.append(f"free_thresh {free!r} and occupied_thresh {occ!r}: 0 <= free < occupied <= 1")
    if problems:
        raise ManifestError(f"{path}: not a usable map_server map", problems)
    image = (path.parent / str(meta["image"])).resolve()
    try:
        data = image.read_bytes()
    except OSError as exc:
        raise ManifestError(f"{path}: its image {image} cannot be read ({exc.strerror or exc})") from None
    if data[:2] == b"P5":
        px, alpha = _pgm(data, image)
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        px, alpha = _png(data, image)
    else:
        raise ManifestError(f"{image}: neither a binary PGM nor a PNG", ["give the image map_saver wrote (PGM)"])
    px = px[::-1]  # row 0 of the image is the highest y; irmap's row 0 the lowest
    alpha = None if alpha is None else alpha[::-1]
    shade = px / 255.0 if int(meta["negate"]) else (255.0 - px) / 255.0
    value = np.full(px.shape, -1.0)
    if mode == "raw":
        raw = np.rint(px)
        value = np.where((raw >= 0) & (raw <= 100), raw, -1.0)
    else:
        value[shade > occ] = 100.0
        value[shade < free] = 0.0
        if mode == "scale":
            between = (shade >= free) & (shade <= occ)
            value[between] = np.rint(100.0 * (shade[between] - free) / (occ - free))
            if alpha is not None:
                value[alpha < 255] = -1.0
    known = value >= 0
    l = np.where(known, np.clip(logodds(np.clip(value / 100.0, 0.0, 1.0)), *DEFAULT_CLAMP), 0.0).astype(np.float32)
    res = float(meta["resolution"])
    return DenseMap(l, known, res, np.array([float(origin[0]), float(origin[1])])), {**meta, "mode": mode}


def score_against(dense: DenseMap, reference: DenseMap) -> dict[str, float]:
    """Equation (10) of ``dense`` against ``reference`` taken as the truth: over the cells the reference knows
    (occupied above p = 0.5, free below) and ``dense`` observed; ``coverage`` is the share of the reference's
    known cells ``dense`` observed. Both on one lattice: the same resolution, origins a whole number of cells
    apart (else ValueError)."""
    from irmap.framework.mapping.occupancy import on_lattice, origin_cell, probability

    if abs(dense.resolution - reference.resolution) > 1e-12:
        raise ValueError(f"cells of {dense.resolution} m and {reference.resolution} m: give maps of one resolution")
    res = dense.resolution
    for m in (dense, reference):
        cells = np.asarray(m.origin, np.float64) / res
        if np.any(np.abs(cells - np.rint(cells)) > 1e-6):
            raise ValueError(f"origin {list(m.origin)} is not on the {res} m lattice: shift the map by under a cell")
    l, o = on_lattice(dense.logodds, dense.observed, dense.origin, res, *origin_cell(reference.origin, res),
                      reference.observed.shape)
    known = reference.observed & (reference.logodds != 0)
    truth = reference.logodds > 0
    both = known & o
    err = np.abs(probability(l[both]) - truth[both])
    occ = truth[both]
    nan = float("nan")
    return {"fitness_all": float(1 - err.mean()) if both.any() else nan,
            "fitness_occupied": float(1 - err[occ].mean()) if occ.any() else nan,
            "cells_scored": int(both.sum()), "coverage": float(both.sum() / known.sum()) if known.any() else nan}
