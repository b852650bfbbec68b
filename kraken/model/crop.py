"""Rotated per-agent patches cut from scene-raster feature maps (affine_grid + grid_sample).

Geometry (the raster's, `kraken.raster.config`): pixel (row, col) of an S x S raster of
resolution `res` has its centre at raster-frame x = (col + 0.5 - S/2) * res,
y = (S/2 - row - 0.5) * res; +y is up, i.e. towards row 0. The raster frame is the scene frame
rotated by `raster_angle` (0 unless the raster was rotated to the SDC's heading).

A patch is P x P pixels of `patch_resolution` metres in the agent's frame (+x along its
heading, +y to its left), drawn the raster's way: patch pixel (i, j) shows agent-frame
x = (j + 0.5 - P/2) * pr + forward_m, y = (P/2 - i - 0.5) * pr. So the agent's heading points
along +column and its left is towards row 0, and the patch centre lies `forward_m` ahead of
it. Values are bilinear samples (grid_sample, align_corners=False, whose normalised
coordinate -1..1 spans the outer pixel edges: exactly the geometry above), zero outside the
raster; the crop is differentiable in the features and in the poses.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["patch_to_scene_affine", "patch_grid", "patch_scene_xy", "crop_patches"]


def patch_to_scene_affine(
    pose: torch.Tensor, patch_size: int, patch_resolution: float, forward_m: float
) -> torch.Tensor:
    """The affine map from normalised patch coordinates to scene-frame metres.

    Args:
      pose: float (N, 3) the agents' scene-frame x, y (m) and heading (rad).
      patch_size, patch_resolution, forward_m: the patch (see the module docstring).

    Returns:
      float (N, 2, 3) theta with (X, Y) = theta @ (xn, yn, 1), where xn, yn in (-1, 1) are
      affine_grid's normalised column and row coordinates of the patch.
    """
    x0, y0, heading = pose.unbind(-1)
    c, s = torch.cos(heading), torch.sin(heading)
    half = patch_size * patch_resolution / 2.0
    # agent frame: xa = half * xn + forward_m, ya = -half * yn (row 0 is the left edge).
    row_x = torch.stack([c * half, s * half, x0 + c * forward_m], dim=-1)
    row_y = torch.stack([s * half, -c * half, y0 + s * forward_m], dim=-1)
    return torch.stack([row_x, row_y], dim=-2)


def patch_grid(
    pose: torch.Tensor,
    *,
    raster_size: int,
    resolution: float,
    patch_size: int,
    patch_resolution: float,
    forward_m: float,
    raster_angle: torch.Tensor | float = 0.0,
) -> torch.Tensor:
    """grid_sample coordinates of every patch pixel in the raster.

    Args:
      pose: float (N, 3) scene-frame x, y, heading of each agent.
      raster_size, resolution: the raster (S, metres per pixel).
      patch_size, patch_resolution, forward_m: the patch.
      raster_angle: float or (N,) rotation of each agent's raster frame from the scene frame.

    Returns:
      float (N, P, P, 2) normalised (x = column, y = row) raster coordinates.
    """
    theta = patch_to_scene_affine(pose, patch_size, patch_resolution, forward_m)
    angle = torch.as_tensor(raster_angle, dtype=pose.dtype, device=pose.device).expand(pose.shape[0])
    ca, sa = torch.cos(angle), torch.sin(angle)
    h = raster_size * resolution / 2.0
    # Scene -> raster frame is a rotation by -angle; raster (x, y) -> normalised
    # (x / h, -y / h) because rows grow downwards.
    to_grid = torch.stack([torch.stack([ca, sa], -1) / h, torch.stack([sa, -ca], -1) / h], dim=-2)
    theta = to_grid @ theta
    return F.affine_grid(theta, [pose.shape[0], 1, patch_size, patch_size], align_corners=False)


def patch_scene_xy(pose: torch.Tensor, patch_size: int, patch_resolution: float, forward_m: float) -> torch.Tensor:
    """Scene-frame (x, y) of every patch pixel centre, as two channels.

    Args:
      pose: float (N, 3) scene-frame x, y, heading.
      patch_size, patch_resolution, forward_m: the patch.

    Returns:
      float (N, 2, P, P) metres.
    """
    theta = patch_to_scene_affine(pose, patch_size, patch_resolution, forward_m)
    xy = F.affine_grid(theta, [pose.shape[0], 1, patch_size, patch_size], align_corners=False)
    return xy.permute(0, 3, 1, 2)


def crop_patches(
    features: torch.Tensor,
    pose: torch.Tensor,
    *,
    resolution: float,
    patch_size: int,
    patch_resolution: float,
    forward_m: float,
    raster_angle: torch.Tensor | float = 0.0,
) -> torch.Tensor:
    """Rotated patches around every agent slot of every scene, in one grid_sample per batch.

    Args:
      features: float (B, C, S, S) per-scene feature maps on the raster's pixel grid.
      pose: float (B, A, 3) scene-frame x, y, heading of each agent slot. Give padded slots a
        finite pose (e.g. zeros): their patches are computed and must be discarded.
      resolution: raster metres per pixel.
      patch_size, patch_resolution, forward_m: the patch.
      raster_angle: float or (B,) rotation of each scene's raster frame.

    Returns:
      float (B, A, C, P, P).
    """
    b, c, s, s2 = features.shape
    if s != s2:
        raise ValueError(f"features should be square (B, C, S, S), got {tuple(features.shape)}")
    if pose.dim() != 3 or pose.shape[0] != b or pose.shape[2] != 3:
        raise ValueError(f"pose should be (B={b}, A, 3), got {tuple(pose.shape)}")
    a, p = pose.shape[1], patch_size
    angle = torch.as_tensor(raster_angle, dtype=pose.dtype, device=pose.device).expand(b)
    grid = patch_grid(
        pose.reshape(b * a, 3),
        raster_size=s,
        resolution=resolution,
        patch_size=p,
        patch_resolution=patch_resolution,
        forward_m=forward_m,
        raster_angle=angle.repeat_interleave(a),
    )
    # Stack each scene's agents into one tall grid, so grid_sample reads the (B, C, S, S)
    # features once instead of copying them per agent (64 agents x 64 channels x 400^2 floats
    # would be 2.6 GB).
    grid = grid.reshape(b, a * p, p, 2).to(features.dtype)
    out = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.reshape(b, c, a, p, p).permute(0, 2, 1, 3, 4)
