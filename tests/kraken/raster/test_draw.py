"""Drawing primitives on pixel coordinates (kraken/raster/draw.py)."""

import math

import cv2
import numpy as np
import pytest

from kraken.raster import draw


def _same_next(n_per_line):
    ids = np.repeat(np.arange(len(n_per_line)), n_per_line)
    same = np.zeros(len(ids), bool)
    same[:-1] = ids[1:] == ids[:-1]
    return same


def test_tangents_follow_segments_with_y_up():
    # A polyline going right then up (v decreasing), and a lone point.
    uv = np.array([[0, 0], [1, 0], [1, -1], [5, 5]], np.float64)
    t = draw.polyline_tangents(uv, _same_next([3, 1]))
    assert np.allclose(t, [0, math.pi / 2, math.pi / 2, 0])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_densified_sparse_polylines_are_8_connected_and_on_the_line(seed):
    rng = np.random.default_rng(seed)
    size = 64
    uv = rng.uniform(-20, size + 20, (6, 2))  # some vertices outside: clipped on the way
    samples, source = draw.densify_polylines(uv, _same_next([6]), -1.0, size + 1.0)
    assert np.array_equal(samples[np.searchsorted(source, np.arange(6))], uv)  # every point kept
    steps = np.abs(np.diff(samples, axis=0))
    box = ((samples > -1) & (samples < size + 1)).all(1)
    assert steps[box[:-1] & box[1:]].max() <= 1.0 + 1e-9
    flat, _ = draw.points_to_flat(samples, size)
    image = np.zeros((size, size), np.uint8)
    image.reshape(-1)[flat] = 1
    # Ground truth: the pixels a very fine sampling of the same polyline visits.
    t = np.linspace(0, 1, 20_000)[:, None]
    fine = np.concatenate([a + t * (b - a) for a, b in zip(uv[:-1], uv[1:])])
    truth = np.zeros_like(image)
    truth.reshape(-1)[draw.points_to_flat(fine, size)[0]] = 1
    assert not (image & ~truth.astype(bool)).any()  # no pixel off the line
    if truth.any():
        n, _ = cv2.connectedComponents(image, connectivity=8)
        n_truth, _ = cv2.connectedComponents(truth, connectivity=8)
        assert n == n_truth  # no gaps: as many pieces as the true line has inside the raster


def test_far_segments_cost_nothing_and_draw_nothing():
    uv = np.array([[1e9, 1e9], [2e9, -1e9]], np.float64)
    samples, _ = draw.densify_polylines(uv, _same_next([2]), -1.0, 101.0)
    assert len(samples) == 2 and len(draw.points_to_flat(samples, 100)[0]) == 0


def test_clip_segments():
    a = np.array([[-10, 5], [2, 2], [-5, -5], [5, -3]], np.float64)
    b = np.array([[20, 5], [3, 3], [-1, -8], [5, 30]], np.float64)
    t0, t1 = draw.clip_segments(a, b, 0.0, 10.0)
    assert np.allclose([t0[0], t1[0]], [1 / 3, 2 / 3])
    assert (t0[1], t1[1]) == (0.0, 1.0)
    assert t0[2] > t1[2]  # misses the square
    assert np.allclose([t0[3], t1[3]], [3 / 33, 13 / 33])


def test_points_outside_and_non_finite_are_dropped():
    uv = np.array([[0, 0], [9.999, 9.999], [10, 5], [-0.001, 5], [np.nan, 1], [3.7, 2.2]])
    flat, kept = draw.points_to_flat(uv, 10)
    assert kept.tolist() == [0, 1, 5] and flat.tolist() == [0, 99, 23]


@pytest.mark.parametrize("angle_deg", [0, 17, 45, 90, 133, -60])
def test_box_pixels_are_exactly_the_centres_inside(angle_deg):
    size = 80
    center = np.array([[40.3, 39.6]])
    hl, hw, a = 12.0, 4.5, math.radians(angle_deg)
    owner, flat = draw.box_pixels(center, [hl], [hw], [a], size)
    assert (owner == 0).all()
    rows, cols = np.divmod(np.arange(size * size), size)
    dx, dy = cols + 0.5 - center[0, 0], center[0, 1] - (rows + 0.5)
    inside = (np.abs(dx * math.cos(a) + dy * math.sin(a)) <= hl) & (np.abs(-dx * math.sin(a) + dy * math.cos(a)) <= hw)
    assert sorted(flat.tolist()) == np.flatnonzero(inside).tolist()
    assert abs(len(flat) - 4 * hl * hw) <= 0.06 * 4 * hl * hw


def test_tiny_box_still_marks_its_centre_pixel_and_outside_boxes_draw_nothing():
    owner, flat = draw.box_pixels(np.array([[5.9, 3.1], [-30, 5], [5, 1e12]]), [0.1] * 3, [0.1] * 3, [0.3] * 3, 10)
    assert owner.tolist() == [0] and flat.tolist() == [35]


def test_box_partly_outside_is_clipped():
    owner, flat = draw.box_pixels(np.array([[0.0, 0.0]]), [4.0], [4.0], [0.0], 10)
    assert sorted(flat.tolist()) == [r * 10 + c for r in range(4) for c in range(4)]


def test_disk_pixels():
    _, flat = draw.disk_pixels(np.array([[10.5, 10.5]]), 2.0, 21)
    assert len(flat) == 13  # integer offsets with dr^2 + dc^2 <= 4
    _, flat0 = draw.disk_pixels(np.array([[3.2, 4.9]]), 0.0, 21)
    assert flat0.tolist() == [4 * 21 + 3]


def test_disk_kernel():
    assert draw.disk_kernel(0).tolist() == [[1]]
    assert draw.disk_kernel(1.0).tolist() == [[0, 1, 0], [1, 1, 1], [0, 1, 0]]
    assert draw.disk_kernel(2.4).sum() == 21


def test_closed_rings():
    uv, same_next = draw.closed_rings([np.array([[0.0, 0], [4, 0], [4, 3]]), np.zeros((0, 2)), np.array([[9.0, 9]])])
    assert uv.tolist() == [[0, 0], [4, 0], [4, 3], [0, 0], [9, 9], [9, 9]]
    assert same_next.tolist() == [True, True, True, False, True, False]
    assert draw.closed_rings([])[0].shape == (0, 2)


def test_polygon_fill_uses_pixel_centres():
    square = [np.array([[2.5, 2.5], [7.5, 2.5], [7.5, 7.5], [2.5, 7.5]])]  # centres of pixels 2..7
    rings = draw.polygons_to_cv(square + [np.array([[500.0, 500], [600, 500], [600, 600]])], 10)
    assert len(rings) == 1 and rings[0].dtype == np.int32
    filled = np.zeros((10, 10), np.uint8)
    draw.fill_polygons(filled, rings, 1)
    assert filled.sum() == 36 and filled[2:8, 2:8].all()
    draw.fill_polygons(filled, [])  # no polygons: no call, no error


@pytest.mark.parametrize("seed", range(3))
def test_densified_chunks_are_one_densify_call_cut_into_pieces(seed):
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-150, 250, (400, 2))
    same_next = rng.random(400) < 0.9
    same_next[-1] = False
    whole, whole_source = draw.densify_polylines(uv, same_next, -1.0, 101.0)
    pieces = list(draw.densified_chunks(uv, same_next, -1.0, 101.0, max_samples=500))
    assert len(pieces) > 5
    assert np.array_equal(np.concatenate([p[0] for p in pieces]), whole)
    assert np.array_equal(np.concatenate([p[1] for p in pieces]), whole_source)


def test_a_lane_zigzagging_across_the_raster_draws_in_bounded_memory():
    """20,000 points, each segment across the whole raster: 8 million samples; drawn in pieces
    (at most ~1M samples at a time), not all at once (~400 MB)."""
    import dataclasses
    import tracemalloc

    from kraken.raster import raster_from_scene
    from kraken.scene import Ragged
    from tests.helpers import make_scene

    scene = make_scene()
    rg = scene.roadgraph
    lane = int(np.flatnonzero(rg.kind == 3)[0])
    centre = scene.tracks.xy[scene.sdc_track_index, scene.current_time_index]
    zigzag = np.zeros((20_000, 3))
    zigzag[:, 0] = centre[0] + np.where(np.arange(20_000) % 2, 140.0, -140.0)
    zigzag[:, 1] = centre[1] + np.linspace(-140, 140, 20_000)
    rows = [zigzag if i == lane else rg.points.row(i) for i in range(rg.num_features)]
    big = dataclasses.replace(scene, roadgraph=dataclasses.replace(rg, points=Ragged.from_rows(rows, np.float64, (3,))))
    tracemalloc.start()
    try:
        raster = raster_from_scene(big)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert raster.map[0].mean() > 0.5  # the lane covers most of the raster
    assert peak < 200 * 2**20, f"peak {peak / 2**20:.0f} MiB"
