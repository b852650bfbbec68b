"""Model inputs from a batch: raster codes to float feature maps (on the batch's device), agent selection."""

from __future__ import annotations

import torch

from kraken.raster.channels import (
    CHANNELS,
    DIRECTION_NONE,
    DIRECTION_STEP_RAD,
    NUM_MAP_CHANNELS,
    NUM_VELOCITY_CHANNELS,
    SPEED_BIKE_LANE,
    SPEED_NONE,
    VELOCITY_UNIT_MPS,
    channel_index,
)

__all__ = [
    "RASTER_FEATURES",
    "NUM_RASTER_FEATURES",
    "raster_features",
    "batch_raster_features",
    "select_agents",
    "encoded_agents",
    "MPH_TO_MPS",
    "SPEED_SCALE_MPS",
]

MPH_TO_MPS = 0.44704
# Speed limits are divided by this (about 45 mph, the largest WOMD limit seen), so they are O(1).
SPEED_SCALE_MPS = 20.0

# The map channels that are 0 / 1 masks, in channel order.
_BINARY = tuple(c.name for c in CHANNELS if c.array == "map" and c.encoding == "binary")
_SPEED = channel_index("lane_speed_limit").slot
_DIRECTION = channel_index("lane_direction").slot

# The float feature maps, in order.
RASTER_FEATURES: tuple[str, ...] = (
    *_BINARY,
    "speed_limit",  # vehicle-lane limit in m/s / SPEED_SCALE_MPS, 0 elsewhere
    "bike_lane",  # 1 on bike lanes
    "direction_cos",  # cos / sin of the lane direction, 0 where no lane
    "direction_sin",
    "vehicle_vx",
    "vehicle_vy",
    "pedestrian_vx",
    "pedestrian_vy",
    "cyclist_vx",
    "cyclist_vy",  # m/s
)
NUM_RASTER_FEATURES = len(RASTER_FEATURES)


def raster_features(
    raster_map: torch.Tensor, raster_velocity: torch.Tensor, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Float features of a batch of rasters (see RASTER_FEATURES).

    Convert on the accelerator: moving the uint8/int16 codes there is 2-4x cheaper than
    moving floats.

    Args:
      raster_map: uint8 (B, 11, S, S) channels 0-10 (`kraken.raster.channels`).
      raster_velocity: int16 (B, 6, S, S) channels 11-16 in 0.01 m/s.
      dtype: the float dtype of the result.

    Returns:
      dtype (B, NUM_RASTER_FEATURES, S, S): binary channels 0/1, the speed limit scaled, the
      direction as cos/sin, velocities in m/s.

    Raises:
      ValueError: wrong dtypes or shapes.
    """
    if raster_map.dtype != torch.uint8 or raster_map.dim() != 4 or raster_map.shape[1] != NUM_MAP_CHANNELS:
        raise ValueError(
            f"raster_map should be uint8 (B, {NUM_MAP_CHANNELS}, S, S), got "
            f"{raster_map.dtype} {tuple(raster_map.shape)}"
        )
    if (
        raster_velocity.dtype != torch.int16
        or raster_velocity.dim() != 4
        or raster_velocity.shape[1] != NUM_VELOCITY_CHANNELS
        or raster_velocity.shape[2:] != raster_map.shape[2:]
        or raster_velocity.shape[0] != raster_map.shape[0]
    ):
        raise ValueError(
            f"raster_velocity should be int16 (B, {NUM_VELOCITY_CHANNELS}, S, S) matching raster_map "
            f"{tuple(raster_map.shape)}, got {raster_velocity.dtype} {tuple(raster_velocity.shape)}"
        )
    binary_slots = [channel_index(name).slot for name in _BINARY]
    binary = (raster_map[:, binary_slots] != 0).to(dtype)
    speed = raster_map[:, _SPEED].to(torch.int32)
    vehicle_lane = (speed != SPEED_NONE) & (speed != SPEED_BIKE_LANE)
    limit = torch.where(vehicle_lane, (speed - 1).to(dtype) * (MPH_TO_MPS / SPEED_SCALE_MPS), 0.0).to(dtype)
    bike = (speed == SPEED_BIKE_LANE).to(dtype)
    code = raster_map[:, _DIRECTION].to(torch.int32)
    has_lane = code != DIRECTION_NONE
    angle = (code - 1).to(torch.float32) * DIRECTION_STEP_RAD
    cos = torch.where(has_lane, torch.cos(angle), 0.0).to(dtype)
    sin = torch.where(has_lane, torch.sin(angle), 0.0).to(dtype)
    velocity = raster_velocity.to(dtype) * VELOCITY_UNIT_MPS
    return torch.cat([binary, limit[:, None], bike[:, None], cos[:, None], sin[:, None], velocity], dim=1)


def batch_raster_features(batch, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """raster_features of a batch, on its device: the model's input step.

    A batch whose rasters travel sparse (kraken.data.Batch.raster) is expanded here, where it
    is used, on the GPU on a GPU; on the CPU into reused buffers, which live only until the
    features are made (the dense codes are dropped on return).
    """
    raster_map, raster_velocity = (
        batch.rasters(reuse=True) if hasattr(batch, "rasters") else (batch.raster_map, batch.raster_velocity)
    )
    return raster_features(raster_map, raster_velocity, dtype=dtype)


def select_agents(batch, which: str) -> torch.Tensor:
    """Which agents of a batch get decoded / scored.

    Args:
      batch: anything with `agent_mask`, `is_predict`, `is_interest` bool (B, A) and `target`
        int64 (B,) (the `kraken.data` Batch).
      which: "predict" (is_predict: WOMD's tracks_to_predict, the paper's "interesting"
        objects), "interest" (is_interest: objects_of_interest) or "all" (every real agent).

    Returns:
      bool (B, A), always within agent_mask. A row whose `target` is >= 0 (an agent-centric
      sample) selects only that agent, unless `which` is "all": otherwise a scene's agents
      would be counted once for every sample cut from it.

    Raises:
      ValueError: unknown `which`.
    """
    mask = batch.agent_mask.bool()
    if which == "all":
        return mask
    if which == "predict":
        chosen = batch.is_predict.bool()
    elif which == "interest":
        chosen = batch.is_interest.bool()
    else:
        raise ValueError(f"which should be one of 'predict', 'interest', 'all', got {which!r}")
    target = getattr(batch, "target", None)
    if target is not None:
        target = torch.as_tensor(target, device=mask.device)
        slots = torch.arange(mask.shape[1], device=mask.device)
        single = slots[None, :] == target[:, None]
        chosen = torch.where((target >= 0)[:, None], single, chosen)
    return chosen & mask


def encoded_agents(batch, which: str) -> torch.Tensor:
    """Which agents of a batch are encoded (patch + history) and attended by the Actor Transformer.

    Args:
      batch: anything with `agent_mask`, `is_predict`, `is_interest`, `is_sdc` bool (B, A).
      which: "interesting" (tracks_to_predict, objects_of_interest and the SDC: the paper's
        choice) or "all" (every real agent).

    Returns:
      bool (B, A), always within agent_mask. Agent-centric samples (`target` >= 0) encode the
      same set as their scene: the target is a tracks_to_predict agent, so it is always in it.

    Raises:
      ValueError: unknown `which`.
    """
    mask = batch.agent_mask.bool()
    if which == "all":
        return mask
    if which != "interesting":
        raise ValueError(f"which should be one of 'interesting', 'all', got {which!r}")
    return mask & (batch.is_predict.bool() | batch.is_interest.bool() | batch.is_sdc.bool())
