"""Geometric collision checks in numpy/numba for batch rollouts, so that planners never touch the
live pybullet world. They test the same shapes the pybullet world is built from: the car's body
rectangle against the barriers' inner faces (as offsets from the track centreline) and against
oriented boxes (parked cars, curbs)."""

from __future__ import annotations

import numpy as np
from numba import njit

from server.sim.track import _project_rows


@njit(cache=True)
def track_contact(
    S: np.ndarray,
    hint: np.ndarray,
    cl: np.ndarray,
    nl: np.ndarray,
    heading: np.ndarray,
    lim_left: np.ndarray,
    lim_right: np.ndarray,
    hl: float,
    hw: float,
    window: int,
    out: np.ndarray,
) -> None:
    """out[i] = True when car i's rectangle crosses a barrier face at lateral offset
    lim_left (left, positive) or -lim_right (right) of the centreline; hint is updated."""
    n = S.shape[0]
    idx = np.empty(n, dtype=np.int64)
    d = np.empty(n)
    _project_rows(S[:, :2], cl, nl, hint, window, idx, d)
    for i in range(n):
        k = idx[i]
        hint[i] = k
        rel = S[i, 2] - heading[k]
        ext = hl * abs(np.sin(rel)) + hw * abs(np.cos(rel))  # half-extent along the normal
        out[i] = (d[i] + ext > lim_left[k]) or (-d[i] + ext > lim_right[k])


@njit(cache=True)
def boxes_contact(S: np.ndarray, boxes: np.ndarray, hl: float, hw: float, out: np.ndarray) -> None:
    """out[i] = True when car i's rectangle overlaps any box (K, 5: cx, cy, yaw, hl, hw);
    separating-axis test on the four edge normals."""
    for i in range(S.shape[0]):
        hit = False
        ca, sa = np.cos(S[i, 2]), np.sin(S[i, 2])
        for k in range(boxes.shape[0]):
            cb, sb = np.cos(boxes[k, 2]), np.sin(boxes[k, 2])
            tx, ty = boxes[k, 0] - S[i, 0], boxes[k, 1] - S[i, 1]
            sep = False
            for ax_x, ax_y in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
                ra = hl * abs(ca * ax_x + sa * ax_y) + hw * abs(-sa * ax_x + ca * ax_y)
                rb = boxes[k, 3] * abs(cb * ax_x + sb * ax_y) + boxes[k, 4] * abs(
                    -sb * ax_x + cb * ax_y
                )
                if abs(tx * ax_x + ty * ax_y) > ra + rb:
                    sep = True
                    break
            if not sep:
                hit = True
                break
        out[i] = hit
