"""Triangle meshes for the static world, built once per scene from 2-D geometry (z up).

Pure numpy, no viser: ribbons along polylines (lane lines, kerbs), walls (barriers), flat
polygons and strips (road surface), a tiled rectangle (ground) and the boxes a car is made of.

Large flat surfaces are cut into pieces of bounded size (`grid`, `strip(max_len=)`): a triangle
kilometres wide that passes under the camera gets its depth interpolated so coarsely by a
software rasterizer (SwiftShader) that the grass 5 cm below the road came out in front of it.
"""

from __future__ import annotations

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]  # vertices (V, 3) float32, faces (F, 3) uint32


def as_polyline(points: object) -> np.ndarray:
    """(N, >=2) array-like -> (N, 2) float64 with consecutive duplicates removed."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 2 or p.shape[1] < 2:
        raise ValueError(f"a polyline needs shape (N>=2, >=2), got {p.shape}")
    p = p[:, :2]
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9
    return p[keep]


def is_closed(p: np.ndarray) -> bool:
    return len(p) > 2 and bool(np.linalg.norm(p[0] - p[-1]) < 1e-6)


def _normals(p: np.ndarray, closed: bool) -> np.ndarray:
    """Unit left-normals at each vertex (mitred by averaging neighbouring segment normals)."""
    seg = np.diff(p, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    seg_n = np.stack([-seg[:, 1], seg[:, 0]], axis=1)
    n = np.empty_like(p)
    n[1:-1] = seg_n[:-1] + seg_n[1:]
    if closed:
        n[0] = n[-1] = seg_n[0] + seg_n[-1]
    else:
        n[0], n[-1] = seg_n[0], seg_n[-1]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    # Keep the offset width constant through corners (mitre), bounded for hairpins.
    cos_half = np.empty(len(p))
    cos_half[1:-1] = np.einsum("ij,ij->i", n[1:-1], seg_n[1:])
    cos_half[0] = np.dot(n[0], seg_n[0])
    cos_half[-1] = np.dot(n[-1], seg_n[-1])
    return n / np.clip(cos_half, 0.5, 1.0)[:, None]


def ribbon(points: object, width: float, z: float = 0.0) -> Mesh:
    """A flat strip of `width` centred on a polyline, lying at height `z`."""
    p = as_polyline(points)
    n = _normals(p, is_closed(p)) * (width / 2.0)
    left, right = p + n, p - n
    m = len(p)
    v = np.empty((2 * m, 3), dtype=np.float32)
    v[0::2, :2], v[1::2, :2] = left, right
    v[:, 2] = z
    i = np.arange(m - 1, dtype=np.uint32) * 2
    faces = np.concatenate([np.stack([i, i + 1, i + 2], 1), np.stack([i + 1, i + 3, i + 2], 1)])
    return v, faces


def wall(
    points: object, height: float, thickness: float, shift: float = 0.0, bottom: float = 0.0
) -> Mesh:
    """A wall of `height` and `thickness` standing on a polyline (both sides and the top),
    its middle `shift` metres to the polyline's left (negative: right), its sides reaching
    down to `bottom` (the ground, below the road)."""
    p = as_polyline(points)
    unit = _normals(p, is_closed(p))
    n = unit * (thickness / 2.0)
    p = p + unit * shift
    m = len(p)
    corners = [(p + n, bottom), (p + n, height), (p - n, height), (p - n, bottom)]
    v = np.empty((4 * m, 3), dtype=np.float32)
    for k, (xy, z) in enumerate(corners):
        v[k::4, :2], v[k::4, 2] = xy, z
    i = np.arange(m - 1, dtype=np.uint32) * 4
    faces = []
    for a, b in ((0, 1), (1, 2), (2, 3)):  # outer side, top, inner side
        faces += [
            np.stack([i + a, i + b, i + 4 + b], 1),
            np.stack([i + a, i + 4 + b, i + 4 + a], 1),
        ]
    return v, np.concatenate(faces)


def resample(points: object, spacing: float) -> np.ndarray:
    """Points every `spacing` metres of arc length along a polyline (ends kept)."""
    p = as_polyline(points)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    count = max(int(np.ceil(s[-1] / spacing)), 1)
    t = np.linspace(0.0, s[-1], count + 1)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def striped_ribbon(points: object, width: float, stripe: float, z: float) -> tuple[Mesh, Mesh]:
    """A ribbon cut into stripes of length `stripe`, split into two alternating meshes
    (a red-and-white kerb, a dashed line when one half is not drawn)."""
    v, f = ribbon(resample(points, stripe), width, z)
    # ribbon() lists the first triangle of every quad, then the second: quad k owns faces
    # k and k + (number of quads).
    even = np.tile(np.arange(len(f) // 2) % 2 == 0, 2)
    return (v, f[even]), (v, f[~even])


def strip(left: object, right: object, z: float = 0.0, max_len: float | None = None) -> Mesh:
    """The surface between two edge polylines sampled at the same stations (a road given by
    its left and right edges; a closed circuit when the edges are closed), stations added so
    that no piece is longer than `max_len` metres along either edge."""
    lft, rgt = np.asarray(left, dtype=np.float64)[:, :2], np.asarray(right, dtype=np.float64)[:, :2]
    if lft.shape != rgt.shape or len(lft) < 2:
        raise ValueError(f"edges must have the same shape (N>=2, 2): {lft.shape} vs {rgt.shape}")
    if max_len is not None:
        lft, rgt = _subdivide(lft, rgt, max_len)
    m = len(lft)
    v = np.empty((2 * m, 3), dtype=np.float32)
    v[0::2, :2], v[1::2, :2] = lft, rgt
    v[:, 2] = z
    i = np.arange(m - 1, dtype=np.uint32) * 2
    faces = np.concatenate([np.stack([i, i + 1, i + 2], 1), np.stack([i + 1, i + 3, i + 2], 1)])
    return v, faces


def _subdivide(
    left: np.ndarray, right: np.ndarray, max_len: float
) -> tuple[np.ndarray, np.ndarray]:
    """Both edges with evenly spaced stations inserted into every segment longer than
    `max_len` on either edge (the stations stay paired)."""
    seg = np.maximum(
        np.linalg.norm(np.diff(left, axis=0), axis=1),
        np.linalg.norm(np.diff(right, axis=0), axis=1),
    )
    pieces = np.maximum(np.ceil(seg / max_len), 1).astype(int)
    start = np.repeat(np.arange(len(seg)), pieces)  # the segment each new station lies on
    frac = (np.arange(len(start)) - np.repeat(np.cumsum(pieces) - pieces, pieces)) / np.repeat(
        pieces, pieces
    )

    def along(p: np.ndarray) -> np.ndarray:
        inner = p[start] + frac[:, None] * (p[start + 1] - p[start])
        return np.vstack((inner, p[-1:]))

    return along(left), along(right)


def grid(lo: object, hi: object, cell: float, z: float = 0.0) -> Mesh:
    """The flat rectangle from corner `lo` (x, y) to corner `hi` at height `z`, cut into
    squares of at most `cell` metres."""
    (x0, y0), (x1, y1) = np.asarray(lo, dtype=np.float64)[:2], np.asarray(hi, dtype=np.float64)[:2]
    xs = np.linspace(x0, x1, max(int(np.ceil((x1 - x0) / cell)), 1) + 1)
    ys = np.linspace(y0, y1, max(int(np.ceil((y1 - y0) / cell)), 1) + 1)
    gx, gy = np.meshgrid(xs, ys)
    v = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1).astype(np.float32)
    nx = len(xs)
    i = (np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    i = i.astype(np.uint32)
    faces = np.concatenate(
        [np.stack([i, i + 1, i + nx + 1], 1), np.stack([i, i + nx + 1, i + nx], 1)]
    )
    return v, faces


def _signed_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def polygon(points: object, z: float = 0.0) -> Mesh:
    """A flat simple polygon at height `z`, triangulated by ear clipping (built once, so the
    O(n^2) cost of a few hundred vertices does not matter)."""
    p = as_polyline(points)
    if is_closed(p):
        p = p[:-1]
    if len(p) < 3:
        raise ValueError("a polygon needs at least 3 distinct vertices")
    if _signed_area(p) < 0:
        p = p[::-1]
    idx = list(range(len(p)))
    tris: list[tuple[int, int, int]] = []

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))

    guard = 0
    while len(idx) > 3 and guard < 10 * len(p) ** 2:
        guard += 1
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = p[i0], p[i1], p[i2]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex corner: not an ear
            inside = False
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                q = p[j]
                if cross(a, b, q) >= 0 and cross(b, c, q) >= 0 and cross(c, a, q) >= 0:
                    inside = True
                    break
            if not inside:
                tris.append((i0, i1, i2))
                idx.pop(k)
                break
        else:
            break  # degenerate input: stop rather than loop forever
    if len(idx) == 3:
        tris.append((idx[0], idx[1], idx[2]))
    v = np.zeros((len(p), 3), dtype=np.float32)
    v[:, :2], v[:, 2] = p, z
    return v, np.asarray(tris, dtype=np.uint32).reshape(-1, 3)


def box(center: object, size: object, yaw: float, bottom: float = 0.0) -> Mesh:
    """A box (length, width, height) standing on the ground at `center` (x, y), rotated by
    `yaw` about z, its sides reaching down to `bottom` (its top stays at the height)."""
    cx, cy = np.asarray(center, dtype=np.float64)[:2]
    lx, ly, lz = np.asarray(size, dtype=np.float64)
    corners = np.array(
        [[sx * lx / 2, sy * ly / 2, z] for z in (bottom, lz) for sy in (-1, 1) for sx in (-1, 1)]
    )
    c, s = np.cos(yaw), np.sin(yaw)
    x = cx + c * corners[:, 0] - s * corners[:, 1]
    y = cy + s * corners[:, 0] + c * corners[:, 1]
    v = np.stack([x, y, corners[:, 2]], axis=1).astype(np.float32)
    f = np.array(
        [
            [0, 2, 1],
            [1, 2, 3],
            [4, 5, 6],
            [5, 7, 6],
            [0, 1, 4],
            [1, 5, 4],
            [2, 6, 3],
            [3, 6, 7],
            [0, 4, 2],
            [2, 4, 6],
            [1, 3, 5],
            [3, 7, 5],
        ],
        dtype=np.uint32,
    )
    return v, f


def merge(meshes: list[Mesh]) -> Mesh:
    """One mesh from many (one viser node, one draw call)."""
    vs, fs, offset = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
    if not vs:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(vs).astype(np.float32), np.concatenate(fs).astype(np.uint32)
