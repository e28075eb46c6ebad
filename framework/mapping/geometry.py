"""Planar geometry for worlds: polygons are ``N x 2`` float arrays.

Pure numpy, shared by world validation, ground truth and the simulator's
extrusion of obstacles.
"""

from __future__ import annotations

import numpy as np


def rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _segments_touch(p1, p2, q1, q2) -> bool:
    """Whether closed segments p1p2 and q1q2 share a point (touching counts)."""
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 and d2 and d3 and d4:
        return True

    def on(a, b, c, d):  # c on segment ab, given collinear (d == 0)
        return d == 0 and min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    return on(q1, q2, p1, d1) or on(q1, q2, p2, d2) or on(p1, p2, q1, d3) or on(p1, p2, q2, d4)


def is_simple(poly: np.ndarray) -> bool:
    """No two edges meet except neighbours at their shared vertex (O(n^2): polygons are small)."""
    n = len(poly)
    pts = [tuple(p) for p in poly]
    if len(set(pts)) != n:
        return False
    edges = [(pts[k], pts[(k + 1) % n]) for k in range(n)]
    for a in range(n):
        for b in range(a + 1, n):
            if b == a + 1 or (a == 0 and b == n - 1):
                # Neighbours share a vertex; they only fail by folding back onto each other.
                (p, q), (r, s) = (edges[a], edges[b]) if b == a + 1 else (edges[b], edges[a])
                if _cross(p, q, s) == 0 and np.dot(np.subtract(q, p), np.subtract(s, q)) < 0:
                    return False
                continue
            if _segments_touch(*edges[a], *edges[b]):
                return False
    return True


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule, vectorised over points."""
    x, y = pts[..., 0][..., None], pts[..., 1][..., None]
    ax, ay = poly[:, 0], poly[:, 1]
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = ax + (y - ay) * (bx - ax) / (by - ay)
    crosses = ((ay > y) != (by > y)) & (x < xs)
    return (crosses.sum(-1) % 2) == 1


def distance_to_boundary(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a = poly[None, :, :]
    ab = np.roll(poly, -1, axis=0)[None] - a
    ap = pts.reshape(-1, 1, 2) - a
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    d = np.hypot(*np.moveaxis(ap - t[..., None] * ab, -1, 0))
    return d.min(-1).reshape(pts.shape[:-1])


def disc_polygon_distance(centre, poly: np.ndarray) -> float:
    """0 inside the polygon, else the distance to its boundary."""
    c = np.asarray(centre, float).reshape(1, 2)
    return 0.0 if points_in_polygon(c, poly)[0] else float(distance_to_boundary(c, poly)[0])


def clip_area(poly: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> float:
    """Area of poly inside the box (Sutherland-Hodgman: exact for any simple subject, convex clip)."""
    out = [tuple(p) for p in poly]
    for axis, bound, keep_below in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        inp, out = out, []
        if not inp:
            return 0.0
        for k, cur in enumerate(inp):
            prev = inp[k - 1]
            cin = cur[axis] <= bound if keep_below else cur[axis] >= bound
            pin = prev[axis] <= bound if keep_below else prev[axis] >= bound
            if cin != pin:
                s = (bound - prev[axis]) / (cur[axis] - prev[axis])
                p = (prev[0] + s * (cur[0] - prev[0]), prev[1] + s * (cur[1] - prev[1]))
                out.append((bound, p[1]) if axis == 0 else (p[0], bound))
            if cin:
                out.append(cur)
    return abs(signed_area(np.array(out))) if len(out) >= 3 else 0.0


def cells_overlapping_polygon(poly: np.ndarray, ii: np.ndarray, jj: np.ndarray, res: float) -> np.ndarray:
    """Cells (ii, jj) whose square overlaps the polygon with positive area.

    Cells far from the boundary are decided by their centre (vectorised);
    only the few the boundary passes near are clipped exactly.
    """
    centres = np.stack([(jj + 0.5) * res, (ii + 0.5) * res], -1)
    inside = points_in_polygon(centres, poly)
    near = distance_to_boundary(centres, poly) <= res * 0.7072
    for r, c in zip(*np.nonzero(near)):
        j, i = jj[r, c], ii[r, c]
        inside[r, c] = clip_area(poly, j * res, i * res, (j + 1) * res, (i + 1) * res) > 1e-12
    return inside


def triangulate(poly: np.ndarray) -> list[np.ndarray]:
    """Ear clipping of a simple counter-clockwise polygon into 3 x 2 triangles."""
    idx = list(range(len(poly)))
    tris = []
    while len(idx) > 3:
        for k in range(len(idx)):
            a, b, c = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            turn = _cross(poly[a], poly[b], poly[c])
            if turn == 0:  # collinear vertex: drop it, the outline is unchanged
                idx.pop(k)
                break
            if turn < 0:
                continue
            tri = poly[[a, b, c]]
            others = [poly[m] for m in idx if m not in (a, b, c)]
            if others and np.any(_in_triangle(np.array(others), tri)):
                continue
            tris.append(tri)
            idx.pop(k)
            break
        else:  # numerically degenerate leftovers: no ear found
            break
    if len(idx) == 3 and _cross(*poly[idx]) > 0:
        tris.append(poly[idx])
    return tris


def _in_triangle(pts: np.ndarray, tri: np.ndarray) -> np.ndarray:
    d = [(tri[(k + 1) % 3, 0] - tri[k, 0]) * (pts[:, 1] - tri[k, 1])
         - (tri[(k + 1) % 3, 1] - tri[k, 1]) * (pts[:, 0] - tri[k, 0]) for k in range(3)]
    return (d[0] >= 0) & (d[1] >= 0) & (d[2] >= 0)
