"""Drawing primitives on continuous pixel coordinates (u = column, v = row): pure numpy and cv2.

Conventions are those of `kraken.raster.config`: a point (u, v) is in pixel (floor(v), floor(u));
pixel (r, c) has its centre at (c + 0.5, r + 0.5); rows grow downwards, so "y up" is -v.
Functions that return pixels give flat indices r * W + c into an (H, W) image, in a
deterministic order; writing values at them in that order makes later entries win.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import cv2
import numpy as np

__all__ = [
    "polyline_tangents",
    "densify_polylines",
    "clip_segments",
    "points_to_flat",
    "box_pixels",
    "disk_pixels",
    "disk_kernel",
    "closed_rings",
    "polygons_to_cv",
    "fill_polygons",
]

# Outlines are drawn as densified point scatters, like lanes, not with cv2.polylines: OpenCV 4
# and 5 rasterise fixed-point lines differently, and the raster must be the same bytes in both
# environments. Filled polygons (road area only) do use cv2.fillPoly; the pinned-hash test
# catches a change there.
# OpenCV fixed-point drawing: 4 fractional bits (1/16 px). Vertices are clamped to +-2**20 px
# (786 km at 0.75 m/px, far beyond any map) so that coordinate * 16 stays inside int32.
CV_SHIFT = 4
_CV_LIMIT = float(2**20)


def polyline_tangents(uv: np.ndarray, same_next: np.ndarray) -> np.ndarray:
    """Tangent angle at every polyline point, counter-clockwise from +x with y up.

    Args:
      uv: float64 (n, 2) points of several polylines, concatenated.
      same_next: bool (n,) whether point i + 1 belongs to the same polyline as point i.

    Returns:
      float64 (n,) radians: the direction of the segment that starts at the point; the last
      point of a polyline takes its last segment's; a lone point gets 0.
    """
    n = len(uv)
    seg = np.zeros(n, np.float64)
    if n > 1:
        d = uv[1:] - uv[:-1]
        seg[:-1] = np.arctan2(-d[:, 1], d[:, 0])  # v grows downwards: y = -v
    same_prev = np.zeros(n, bool)
    same_prev[1:] = same_next[:-1]
    last = ~same_next & same_prev
    seg[last] = seg[np.flatnonzero(last) - 1]
    seg[~same_next & ~same_prev] = 0.0
    return seg


def clip_segments(a: np.ndarray, b: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Liang-Barsky clipping of segments a -> b to the square [lo, hi] x [lo, hi].

    Args:
      a, b: float64 (n, 2) segment ends.
      lo, hi: the square's bounds, on both axes.

    Returns:
      (t0, t1) float64 (n,): the part a + t (b - a), t in [t0, t1], lies in the square;
      t0 > t1 when no part does.
    """
    d = b - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis in (0, 1):
            p, q_lo, q_hi = d[:, axis], a[:, axis] - lo, hi - a[:, axis]
            r_lo, r_hi = -q_lo / p, q_hi / p  # where the line crosses lo and hi
            entering = np.where(p > 0, r_lo, r_hi)
            leaving = np.where(p > 0, r_hi, r_lo)
            moving = p != 0
            t0 = np.where(moving, np.maximum(t0, entering), t0)
            t1 = np.where(moving, np.minimum(t1, leaving), t1)
            outside = ~moving & ((q_lo < 0) | (q_hi < 0))
            t1 = np.where(outside, -1.0, t1)
    return t0, t1


def densify_polylines(
    uv: np.ndarray, same_next: np.ndarray, lo: float, hi: float, max_step: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Adds points along segments longer than `max_step` pixels, inside a square only.

    Each long segment is first clipped to the square [lo, hi]^2 (the raster plus a margin); its
    clipped part gets n = ceil(length / max_step) points at the midpoints of n equal pieces,
    so consecutive points inside the square are at most `max_step` apart.

    Args:
      uv: float64 (n, 2) polyline points (see `polyline_tangents`).
      same_next: bool (n,) whether point i + 1 belongs to the same polyline.
      lo, hi: the square's bounds in pixels, on both axes.
      max_step: largest allowed distance between consecutive points, pixels.

    Returns:
      (samples float64 (m, 2); source int64 (m,) index of the point whose segment each sample
      lies on). Samples keep polyline order; every input point is a sample.
    """
    n = len(uv)
    if n < 2:
        return uv, np.arange(n, dtype=np.int64)
    d = uv[1:] - uv[:-1]
    length = np.hypot(d[:, 0], d[:, 1])
    long_seg = np.flatnonzero(same_next[:-1] & (length > max_step))
    if len(long_seg) == 0:
        return uv, np.arange(n, dtype=np.int64)
    a, b = uv[long_seg], uv[long_seg + 1]
    # Segments with both ends in the square clip to [0, 1] exactly: clip only the others
    # (tf.Example lanes, sampled 1 m apart, have almost every segment long and inside).
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    crossing = np.flatnonzero(((a < lo) | (a > hi) | (b < lo) | (b > hi)).any(axis=1))
    if len(crossing):
        t0[crossing], t1[crossing] = clip_segments(a[crossing], b[crossing], lo, hi)
    span = np.maximum(t1 - t0, 0.0)
    extra = np.ceil(length[long_seg] * span / max_step).astype(np.int64)
    counts = np.ones(n, np.int64)
    counts[long_seg] += extra
    source = np.repeat(np.arange(n, dtype=np.int64), counts)
    starts = np.cumsum(counts) - counts
    samples = uv[source].copy()
    # Sample k (1..extra) of a long segment sits at t0 + span * (k - 0.5) / extra.
    seg_of = np.repeat(np.arange(len(long_seg)), extra)
    k = np.arange(len(seg_of)) - np.repeat(np.cumsum(extra) - extra, extra) + 1
    where = np.repeat(starts[long_seg], extra) + k
    t = t0[seg_of] + span[seg_of] * (k - 0.5) / extra[seg_of]
    samples[where] = a[seg_of] + t[:, None] * (b[seg_of] - a[seg_of])
    return samples, source


def densified_chunks(
    uv: np.ndarray, same_next: np.ndarray, lo: float, hi: float, max_step: float = 1.0, max_samples: int = 1 << 20
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """densify_polylines in pieces of at most ~max_samples samples, in polyline order: what it
    would return, cut into consecutive runs of points (a piece's last point starts the next).

    A map's samples are bounded by its segments' lengths, not by the raster: 60,000 points
    zigzagging across a 400 px raster ask for 24 million samples (1.2 GB at once). Pieces keep
    memory bounded, and a caller that writes them in order writes what one call would.

    Yields:
      (samples float64 (m, 2), source int64 (m,) indices into uv) per piece.
    """
    n = len(uv)
    if n < 2:
        yield densify_polylines(uv, same_next, lo, hi, max_step)
        return
    d = uv[1:] - uv[:-1]
    # An upper bound on each segment's samples (unclipped length), and the points it starts.
    bound = np.ones(n, np.float64)
    bound[:-1] += np.where(
        same_next[:-1], np.ceil(np.minimum(np.hypot(d[:, 0], d[:, 1]), 4.0 * (hi - lo)) / max_step), 0.0
    )
    total = np.cumsum(bound)
    start = 0
    while start < n - 1:
        end = int(np.searchsorted(total, total[start] - bound[start] + max_samples, side="right")) - 1
        end = min(max(end, start + 1), n - 1)  # at least one segment: [start, end]
        samples, source = densify_polylines(uv[start : end + 1], same_next[start : end + 1], lo, hi, max_step)
        if start:  # its first point is the previous piece's last
            samples, source = samples[1:], source[1:]
        yield samples, source + start
        start = end


def points_to_flat(uv: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of points inside the raster.

    Args:
      uv: float64 (n, 2) points.
      size: raster height and width.

    Returns:
      (flat int64 (k,) indices floor(v) * size + floor(u); kept int64 (k,) indices into uv of
      the points inside, in input order). Non-finite points are outside.
    """
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    kept = np.flatnonzero(inside)
    flat = v[kept].astype(np.int64) * size + u[kept].astype(np.int64)  # >= 0, so trunc = floor
    return flat, kept


def _bbox_pixels(u0, u1, v0, v1, size):
    """Pixels of the axis-aligned boxes [u0, u1] x [v0, v1], clipped: (owner, rows, cols)."""
    c0 = np.clip(np.floor(u0), 0, size).astype(np.int64)
    c1 = np.clip(np.floor(u1), -1, size - 1).astype(np.int64)
    r0 = np.clip(np.floor(v0), 0, size).astype(np.int64)
    r1 = np.clip(np.floor(v1), -1, size - 1).astype(np.int64)
    nc = np.maximum(c1 - c0 + 1, 0)
    nr = np.maximum(r1 - r0 + 1, 0)
    counts = nc * nr
    owner = np.repeat(np.arange(len(counts), dtype=np.int64), counts)
    k = np.arange(len(owner), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    width = nc[owner]
    return owner, r0[owner] + k // np.maximum(width, 1), c0[owner] + k % np.maximum(width, 1)


def box_pixels(
    center: np.ndarray, half_length: np.ndarray, half_width: np.ndarray, angle: np.ndarray, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose centre lies inside oriented boxes, plus each box's centre pixel.

    Args:
      center: float64 (n, 2) box centres (u, v).
      half_length, half_width: float (n,) half sizes in pixels along and across the heading.
      angle: float (n,) heading, radians counter-clockwise from +x with y up.
      size: raster height and width.

    Returns:
      (owner int64 (k,) box index; flat int64 (k,) pixel indices), boxes in input order.
      Boxes with a non-finite centre, size or angle draw nothing.
    """
    center = np.asarray(center, np.float64).reshape(-1, 2)
    hl = np.abs(np.asarray(half_length, np.float64))
    hw = np.abs(np.asarray(half_width, np.float64))
    angle = np.asarray(angle, np.float64)
    ok = np.isfinite(center).all(1) & np.isfinite(hl) & np.isfinite(hw) & np.isfinite(angle)
    cu, cv = np.where(ok, center[:, 0], -1e9), np.where(ok, center[:, 1], -1e9)
    hl, hw, angle = np.where(ok, hl, 0), np.where(ok, hw, 0), np.where(ok, angle, 0)
    c, s = np.cos(angle), np.sin(angle)
    eu = np.abs(hl * c) + np.abs(hw * s)
    ev = np.abs(hl * s) + np.abs(hw * c)
    owner, rows, cols = _bbox_pixels(cu - eu, cu + eu, cv - ev, cv + ev, size)
    dx = cols + 0.5 - cu[owner]
    dy = cv[owner] - (rows + 0.5)
    co, so = c[owner], s[owner]
    inside = (np.abs(dx * co + dy * so) <= hl[owner]) & (np.abs(dy * co - dx * so) <= hw[owner])
    inside |= (rows == np.floor(cv[owner])) & (cols == np.floor(cu[owner]))
    return owner[inside], rows[inside] * size + cols[inside]


def disk_pixels(center: np.ndarray, radius: float, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixels whose centre lies within `radius` of each centre, plus each centre's pixel.

    Args:
      center: float64 (n, 2) disk centres (u, v).
      radius: radius in pixels.
      size: raster height and width.

    Returns:
      (owner int64 (k,); flat int64 (k,)), disks in input order; non-finite centres draw nothing.
    """
    center = np.asarray(center, np.float64).reshape(-1, 2)
    ok = np.isfinite(center).all(1)
    cu, cv = np.where(ok, center[:, 0], -1e9), np.where(ok, center[:, 1], -1e9)
    owner, rows, cols = _bbox_pixels(cu - radius, cu + radius, cv - radius, cv + radius, size)
    du = cols + 0.5 - cu[owner]
    dv = rows + 0.5 - cv[owner]
    inside = du * du + dv * dv <= radius * radius
    inside |= (rows == np.floor(cv[owner])) & (cols == np.floor(cu[owner]))
    return owner[inside], rows[inside] * size + cols[inside]


def disk_kernel(radius: float) -> np.ndarray:
    """uint8 (2k + 1, 2k + 1) structuring element: offsets (dr, dc) with dr^2 + dc^2 <= radius^2."""
    k = int(math.floor(max(radius, 0.0)))
    d = np.arange(-k, k + 1)
    return ((d[:, None] ** 2 + d[None, :] ** 2) <= radius * radius).astype(np.uint8)


def polygons_to_cv(polygons: list[np.ndarray], size: int) -> list[np.ndarray]:
    """OpenCV fixed-point vertex arrays of the polygons that touch the raster.

    Args:
      polygons: list of float64 (k, 2) vertex rings (u, v); rings with no vertex are skipped.
      size: raster height and width.

    Returns:
      list of int32 (k, 1, 2) arrays in CV_SHIFT fixed point, pixel centres at integers.
    """
    out = []
    for ring in polygons:
        if len(ring) == 0 or not np.isfinite(ring).all():
            continue
        lo, hi = ring.min(0), ring.max(0)
        if hi[0] < -1 or hi[1] < -1 or lo[0] > size + 1 or lo[1] > size + 1:
            continue
        fixed = np.rint((np.clip(ring, -_CV_LIMIT, _CV_LIMIT) - 0.5) * (1 << CV_SHIFT))
        out.append(fixed.astype(np.int32).reshape(-1, 1, 2))
    return out


def closed_rings(rings: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Polygon rings as closed polylines (first vertex repeated at the end), concatenated.

    Args:
      rings: list of float64 (k, 2) vertex rings (u, v); empty rings are skipped.

    Returns:
      (uv float64 (n, 2); same_next bool (n,)) in the form `densify_polylines` takes.
    """
    rings = [r for r in rings if len(r)]
    if not rings:
        return np.zeros((0, 2)), np.zeros(0, bool)
    uv = np.concatenate([np.concatenate([r, r[:1]]) for r in rings])
    same_next = np.ones(len(uv), bool)
    same_next[np.cumsum([len(r) + 1 for r in rings]) - 1] = False
    return uv, same_next


def fill_polygons(image: np.ndarray, polygons: list[np.ndarray], value: int = 1) -> None:
    """Fills `polygons_to_cv` rings into uint8 (H, W) `image` (one OpenCV call for all)."""
    if polygons:
        cv2.fillPoly(image, polygons, int(value), cv2.LINE_8, CV_SHIFT)
