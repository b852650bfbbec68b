"""Tests for kraken.model.crop: the rotated patch puts raster features where the geometry says."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from kraken.model.crop import crop_patches, patch_scene_xy  # noqa: E402
from kraken.raster.config import RasterConfig, pixel_centers_xy, xy_to_uv  # noqa: E402

pytestmark = pytest.mark.train

S, RES, P = 64, 0.75, 16


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Reference sampler: image (H, W) at continuous pixel coords uv (..., 2), zero outside."""
    u, v = uv[..., 0] - 0.5, uv[..., 1] - 0.5  # pixel (r, c) has its centre at (c + .5, r + .5)
    j0, i0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - j0, v - i0
    out = np.zeros(u.shape)
    for di, dj, w in ((0, 0, (1 - fv) * (1 - fu)), (0, 1, (1 - fv) * fu), (1, 0, fv * (1 - fu)), (1, 1, fv * fu)):
        i, j = i0 + di, j0 + dj
        inside = (i >= 0) & (i < image.shape[0]) & (j >= 0) & (j < image.shape[1])
        out += np.where(inside, image[np.clip(i, 0, image.shape[0] - 1), np.clip(j, 0, image.shape[1] - 1)], 0) * w
    return out


def _patch_agent_xy(patch_size, patch_resolution, forward_m):
    """Agent-frame (x, y) of patch pixel centres, from the module docstring's formula."""
    i, j = np.meshgrid(np.arange(patch_size), np.arange(patch_size), indexing="ij")
    return np.stack(
        [(j + 0.5 - patch_size / 2) * patch_resolution + forward_m, (patch_size / 2 - i - 0.5) * patch_resolution],
        axis=-1,
    )


@pytest.mark.parametrize("heading_deg", [0, 90, 180, -90])
def test_known_pixel_lands_where_expected(heading_deg):
    # Agent on a pixel corner, patch at the raster's resolution: pixel centres coincide, so the
    # bilinear crop of a one-hot raster is one-hot, at a place we can say in words.
    heading = math.radians(heading_deg)
    x0, y0 = 3 * RES, -5 * RES
    ahead, left = 3.5 * RES, 1.5 * RES  # the feature: 2.6 m ahead of the agent, 1.1 m to its left
    fx = x0 + math.cos(heading) * ahead - math.sin(heading) * left
    fy = y0 + math.sin(heading) * ahead + math.cos(heading) * left
    # Its pixel, by the raster's own geometry: x = (col + 0.5 - S/2) res, y = (S/2 - row - 0.5) res.
    col, row = fx / RES - 0.5 + S / 2, S / 2 - fy / RES - 0.5
    assert abs(col - round(col)) < 1e-9 and abs(row - round(row)) < 1e-9
    raster = torch.zeros(1, 1, S, S)
    raster[0, 0, round(row), round(col)] = 1.0
    pose = torch.tensor([[[x0, y0, heading]]])
    patch = crop_patches(raster, pose, resolution=RES, patch_size=P, patch_resolution=RES, forward_m=0.0)[0, 0, 0]
    # Patch: heading along +column, left towards row 0; agent at the patch centre.
    i, j = P / 2 - left / RES - 0.5, ahead / RES + P / 2 - 0.5
    expected = torch.zeros(P, P)
    expected[round(i), round(j)] = 1.0
    torch.testing.assert_close(patch, expected, atol=1e-5, rtol=0)
    assert round(i) < P / 2 and round(j) > P / 2  # up-right of centre: ahead and to the left


@pytest.mark.parametrize("raster_angle", [0.0, 0.7])
def test_rotated_crop_matches_a_reference_sampler(raster_angle):
    # Arbitrary headings, off-grid poses, a coarser patch and a forward offset, against an
    # independent numpy sampler that locates points with kraken.raster.config.xy_to_uv.
    rng = np.random.default_rng(0)
    image = rng.normal(size=(2, 3, S, S)).astype(np.float32)
    pose = np.array([[[1.3, -2.1, 0.52], [-7.7, 4.4, -2.9]], [[0.0, 0.0, 1.0], [10.2, 9.9, 3.0]]])
    config = RasterConfig(size=S, resolution=RES)
    out = crop_patches(
        torch.from_numpy(image),
        torch.tensor(pose, dtype=torch.float32),
        resolution=RES,
        patch_size=P,
        patch_resolution=1.1,
        forward_m=2.5,
        raster_angle=raster_angle,
    ).numpy()
    local = _patch_agent_xy(P, 1.1, 2.5)
    for b in range(2):
        for a in range(2):
            x0, y0, h = pose[b, a]
            c, s = math.cos(h), math.sin(h)
            xy = np.stack([x0 + c * local[..., 0] - s * local[..., 1], y0 + s * local[..., 0] + c * local[..., 1]], -1)
            uv = xy_to_uv(xy, np.zeros(2), raster_angle, config)
            for ch in range(3):
                np.testing.assert_allclose(out[b, a, ch], _bilinear(image[b, ch], uv), atol=2e-4)


def test_patch_scene_xy_are_the_pixel_centres():
    # With heading 0 and the raster's resolution, the patch pixel centres are raster pixel centres.
    pose = torch.tensor([[6 * RES, -2 * RES, 0.0]])
    xy = patch_scene_xy(pose, P, RES, 0.0)[0].numpy()
    rows, cols = np.meshgrid(np.arange(P), np.arange(P), indexing="ij")
    expected = pixel_centers_xy(
        rows + S // 2 - P // 2 + 2, cols + S // 2 - P // 2 + 6, np.zeros(2), 0.0, RasterConfig(size=S, resolution=RES)
    )
    np.testing.assert_allclose(np.moveaxis(xy, 0, -1), expected, atol=1e-5)


def test_crop_is_differentiable_in_features_and_pose():
    features = torch.randn(1, 2, S, S, requires_grad=True)
    pose = torch.tensor([[[2.0, 1.0, 0.3], [-3.0, 4.0, 2.0]]], requires_grad=True)
    out = crop_patches(features, pose, resolution=RES, patch_size=8, patch_resolution=1.0, forward_m=1.0)
    assert out.shape == (1, 2, 2, 8, 8)
    out.square().sum().backward()
    assert torch.isfinite(features.grad).all() and features.grad.abs().sum() > 0
    assert torch.isfinite(pose.grad).all() and (pose.grad.abs() > 0).all()
