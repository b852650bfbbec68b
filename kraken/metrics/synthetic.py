"""Synthetic metric inputs: op-shaped noisy predictions and random batches (cross-checks), and
constant-velocity Predictions files of kraken.synth scenes (GMP, calibration and submission tests)."""

from __future__ import annotations

import numpy as np

from kraken.geometry import wrap_angle
from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig
from kraken.scene.codes import ObjectType

__all__ = [
    "op_ground_truth_from_scene",
    "constant_velocity_predictions",
    "perturbed_predictions",
    "random_batch",
    "stack_batch",
    "synthetic_predictions",
]


def op_ground_truth_from_scene(scene) -> dict[str, np.ndarray]:
    """The op's ground-truth arguments for one `kraken.scene.Scene` (batch axis not added).

    Returns:
      dict with ground_truth_trajectory float32 [A, TG, 7] ([x, y, length, width, heading, vx,
      vy]), ground_truth_is_valid bool [A, TG], object_type int64 [A], object_id int64 [A].
    """
    t = scene.tracks
    gt = np.stack([t.x, t.y, t.length, t.width, t.heading, t.vx, t.vy], axis=-1).astype(np.float32)
    return {
        "ground_truth_trajectory": gt,
        "ground_truth_is_valid": t.valid.astype(bool),
        "object_type": t.object_type.astype(np.int64),
        "object_id": t.id.astype(np.int64),
    }


def _marginal_groups(scene, max_groups: int) -> tuple[np.ndarray, np.ndarray]:
    ttp = np.asarray(scene.tracks_to_predict, np.int64)
    idx = np.zeros((max_groups, 1), np.int64)
    mask = np.zeros((max_groups, 1), bool)
    idx[: len(ttp), 0] = ttp[:max_groups]
    mask[: len(ttp), 0] = True
    return idx, mask


def constant_velocity_predictions(
    scene,
    rng: np.random.Generator,
    num_modes: int = 6,
    noise: float = 1.0,
    max_groups: int = 8,
    config: MotionMetricsConfig = CHALLENGE_CONFIG,
) -> dict:
    """Marginal op inputs for `scene`: constant-velocity extrapolation of each tracks_to_predict
    agent plus growing Gaussian noise per mode, with random confidences.

    Returns:
      dict of all the op's arguments for one scenario (no batch axis): prediction_trajectory
      [M, K, 1, P, 2], prediction_score [M, K], indices/mask [M, 1] and the ground truth.
    """
    gt = op_ground_truth_from_scene(scene)
    c, P = config.current_step, config.num_prediction_steps
    idx, mask = _marginal_groups(scene, max_groups)
    state = gt["ground_truth_trajectory"][idx[:, 0], c].astype(np.float64)  # [M, 7]
    t = (np.arange(P) + 1) / config.prediction_steps_per_second
    base = state[:, None, :2] + t[None, :, None] * state[:, None, 5:7]  # [M, P, 2]
    spread = noise * np.sqrt(t)[None, None, :, None] * rng.standard_normal((max_groups, num_modes, P, 2))
    traj = base[:, None] + np.cumsum(spread, axis=2) / np.sqrt(np.arange(1, P + 1))[None, None, :, None]
    scores = rng.random((max_groups, num_modes)).astype(np.float32)
    return {
        "prediction_trajectory": traj[:, :, None].astype(np.float32),
        "prediction_score": scores,
        "prediction_ground_truth_indices": idx,
        "prediction_ground_truth_indices_mask": mask,
        **gt,
    }


def perturbed_predictions(
    scene,
    rng: np.random.Generator,
    num_modes: int = 6,
    max_groups: int = 8,
    config: MotionMetricsConfig = CHALLENGE_CONFIG,
) -> dict:
    """Marginal op inputs whose modes are the ground-truth future plus noise of 0.05 to 5 m, so that
    hits, misses and near-threshold cases all occur. Same layout as constant_velocity_predictions."""
    gt = op_ground_truth_from_scene(scene)
    P = config.num_prediction_steps
    idx, mask = _marginal_groups(scene, max_groups)
    steps = config.track_step(np.arange(P))
    future = gt["ground_truth_trajectory"][idx[:, 0]][:, steps, :2].astype(np.float64)  # [M, P, 2]
    sigma = np.exp(rng.uniform(np.log(0.05), np.log(5.0), (max_groups, num_modes, 1, 1)))
    traj = future[:, None] + sigma * rng.standard_normal((max_groups, num_modes, P, 2))
    scores = rng.choice(np.float32([0.1, 0.2, 0.5, 0.7, 0.9]), (max_groups, num_modes))
    return {
        "prediction_trajectory": traj[:, :, None].astype(np.float32),
        "prediction_score": scores,
        "prediction_ground_truth_indices": idx,
        "prediction_ground_truth_indices_mask": mask,
        **gt,
    }


def stack_batch(examples: list[dict]) -> dict[str, np.ndarray]:
    """Stacks per-scenario op inputs into a batch, padding agents (invalid, type -1) and groups (unmasked)."""
    A = max(e["ground_truth_trajectory"].shape[0] for e in examples)
    M = max(e["prediction_score"].shape[0] for e in examples)
    out: dict[str, list] = {k: [] for k in examples[0]}
    for e in examples:
        a, m = A - e["ground_truth_trajectory"].shape[0], M - e["prediction_score"].shape[0]
        for k, v in e.items():
            if k in ("ground_truth_trajectory", "ground_truth_is_valid", "object_type", "object_id"):
                fill = -1 if k in ("ground_truth_trajectory", "object_type", "object_id") else False
                v = np.concatenate([v, np.full((a,) + v.shape[1:], fill, v.dtype)]) if a else v
            elif k != "scenario_id":
                v = np.concatenate([v, np.zeros((m,) + v.shape[1:], v.dtype)]) if m else v
            out[k].append(v)
    return {k: np.stack(v) for k, v in out.items()}


def random_batch(
    rng: np.random.Generator,
    batch_size: int = 4,
    num_agents: int = 8,
    num_modes: int = 6,
    joint: bool = False,
    invalid_p: float = 0.1,
    config: MotionMetricsConfig = CHALLENGE_CONFIG,
) -> dict:
    """A random batch in the op's layout that exercises every branch of the metrics.

    Agents drive in a 30 m square so that boxes overlap sometimes; steps are invalid with
    probability `invalid_p` (placeholders -1, as in WOMD); modes are the ground truth plus
    noise of 0.05 to 8 m; scores are drawn from a few values, so ties occur. Marginal batches
    have N = 1 and up to num_agents groups (some unused), joint batches M = 1, N = 2. Every
    predicted agent has at least one valid step.

    Returns:
      dict of the op's arguments (object_id included; scenario_id left to the default).
    """
    B, A, K = batch_size, num_agents, num_modes
    TG, P = config.num_track_steps, config.num_prediction_steps
    dt = 1.0 / config.track_steps_per_second
    heading0 = rng.uniform(-np.pi, np.pi, (B, A, 1))
    turn = rng.normal(0, 0.03, (B, A, TG)) * rng.integers(0, 2, (B, A, 1))
    heading = heading0 + np.cumsum(turn, axis=-1)
    speed = rng.choice([0.0, 0.5, 1.5, 4.0, 8.0, 12.0], (B, A, 1)) * rng.uniform(0.8, 1.2, (B, A, TG))
    vx, vy = speed * np.cos(heading), speed * np.sin(heading)
    x = rng.uniform(-15, 15, (B, A, 1)) + np.cumsum(vx * dt, axis=-1)
    y = rng.uniform(-15, 15, (B, A, 1)) + np.cumsum(vy * dt, axis=-1)
    length = np.broadcast_to(rng.uniform(0.5, 5.0, (B, A, 1)), (B, A, TG))
    width = np.broadcast_to(rng.uniform(0.5, 2.5, (B, A, 1)), (B, A, TG))
    wrapped = wrap_angle(heading)
    gt = np.stack([x, y, length, width, wrapped, vx, vy], axis=-1).astype(np.float32)
    valid = rng.random((B, A, TG)) > invalid_p
    valid[rng.random((B, A)) < 0.1] = False  # some agents not present at all
    gt[~valid] = -1.0
    vehicle, pedestrian, cyclist, other = (
        ObjectType.VEHICLE,
        ObjectType.PEDESTRIAN,
        ObjectType.CYCLIST,
        ObjectType.OTHER,
    )
    object_type = rng.choice([vehicle, vehicle, pedestrian, cyclist, other], (B, A)).astype(np.int64)
    object_type[~valid.any(-1)] = -1
    object_id = rng.permutation(1000)[: B * A].reshape(B, A).astype(np.int64)

    present = valid.any(-1)
    if joint:
        M, N = 1, 2
        idx = np.zeros((B, 1, 2), np.int64)
        mask = np.zeros((B, 1, 2), bool)
        for b in range(B):
            cand = np.flatnonzero(present[b])
            if len(cand) >= 2:
                idx[b, 0] = rng.choice(cand, 2, replace=False)
                mask[b, 0] = True
    else:
        M, N = A, 1
        idx = np.zeros((B, A, 1), np.int64)
        mask = np.zeros((B, A, 1), bool)
        for b in range(B):
            cand = rng.permutation(np.flatnonzero(present[b]))[: rng.integers(1, 9)]
            idx[b, : len(cand), 0] = cand
            mask[b, : len(cand), 0] = True
    steps = config.track_step(np.arange(P))
    future = gt[np.arange(B)[:, None, None], idx][:, :, :, steps, :2].astype(np.float64)  # [B, M, N, P, 2]
    sigma = np.exp(rng.uniform(np.log(0.05), np.log(8.0), (B, M, K, 1, 1, 1)))
    pred = future[:, :, None] + sigma * rng.standard_normal((B, M, K, N, P, 2))
    # Invalid GT holds -1 placeholders; predict something plausible there instead.
    pred = np.where(np.isfinite(pred), pred, 0.0)
    scores = rng.choice(np.float32([0.1, 0.25, 0.5, 0.75, 1.0]), (B, M, K))
    return {
        "prediction_trajectory": pred.astype(np.float32),
        "prediction_score": scores,
        "ground_truth_trajectory": gt,
        "ground_truth_is_valid": valid,
        "prediction_ground_truth_indices": idx,
        "prediction_ground_truth_indices_mask": mask,
        "object_type": object_type,
        "object_id": object_id,
    }


def synthetic_predictions(
    scenes,
    seed: int = 0,
    num_modes: int = 6,
    speed_sigma: float = 0.12,
    yaw_rate_sigma: float = 0.08,
    noise: float = 0.3,
    duplicate_p: float = 0.5,
    agents: str = "predict",
):
    """Constant-velocity-plus-noise multimodal predictions of kraken.synth scenes, as a Predictions file.

    Each mode k drives at speed * (1 + speed_sigma * z_k) with yaw rate yaw_rate_sigma * w_k
    (rad/s) from the agent's current state, plus a smooth random-walk noise (noise m at 8 s).
    With probability duplicate_p a mode copies an earlier one with a 5 % perturbation, so
    near-duplicates occur as in a real model's output. Probabilities: a softmax favouring
    small perturbations, then renormalised.

    Args:
      scenes: kraken.scene.Scene objects (with futures for scoring).
      agents: "predict" (tracks_to_predict), "interest" (objects_of_interest too) or "all"
        (every agent valid at the current step).
    """
    from kraken.format.predictions import Predictions

    rng = np.random.default_rng(seed)
    T, dt = 80, 0.1
    t = (np.arange(T) + 1) * dt
    rows = {k: [] for k in ("scenario_index", "object_id", "object_type", "trajectory", "probability", "heading")}
    origins, ids = [], []
    for s, scene in enumerate(scenes):
        tr = scene.tracks
        c = scene.current_time_index
        sdc = scene.sdc_track_index
        origin = np.array([tr.x[sdc, c], tr.y[sdc, c]], np.float64)
        origins.append(origin)
        ids.append(scene.scenario_id)
        if agents == "all":
            sel = np.flatnonzero(tr.valid[:, c])
        else:
            sel = set(np.asarray(scene.tracks_to_predict).tolist())
            if agents == "interest":
                sel |= set(np.flatnonzero(np.isin(tr.id, scene.objects_of_interest)).tolist())
            sel = np.array(sorted(i for i in sel if tr.valid[i, c]), np.int64)
        for i in sel:
            x0, y0 = tr.x[i, c] - origin[0], tr.y[i, c] - origin[1]
            h0 = float(tr.heading[i, c])
            v0 = float(np.hypot(tr.vx[i, c], tr.vy[i, c]))
            z = rng.standard_normal(num_modes)
            w = rng.standard_normal(num_modes)
            for k in range(1, num_modes):
                if rng.random() < duplicate_p:
                    j = rng.integers(0, k)
                    z[k], w[k] = z[j] * 1.05 + 0.05 * rng.standard_normal(), w[j] * 1.05 + 0.05 * rng.standard_normal()
            speed = np.maximum(v0 * (1 + speed_sigma * z), 0.0)
            yaw = h0 + (yaw_rate_sigma * w)[:, None] * t[None]  # [K, T]
            step = speed[:, None, None] * dt * np.stack([np.cos(yaw), np.sin(yaw)], -1)  # [K, T, 2]
            walk = np.cumsum(rng.standard_normal((num_modes, T, 2)), axis=1) * noise / np.sqrt(T)
            traj = np.array([x0, y0]) + np.cumsum(step, axis=1) + walk
            logits = -0.5 * (z**2 + w**2) + 0.5 * rng.standard_normal(num_modes)
            p = np.exp(logits - logits.max())
            rows["scenario_index"].append(s)
            rows["object_id"].append(int(tr.id[i]))
            rows["object_type"].append(int(tr.object_type[i]))
            rows["trajectory"].append(traj)
            rows["probability"].append(p / p.sum())
            rows["heading"].append(h0)
    P = len(rows["object_id"])
    prob = np.asarray(rows["probability"], np.float32).reshape(P, num_modes)
    prob /= prob.sum(1, keepdims=True)
    return Predictions(
        scenario_ids=tuple(ids),
        scenario_index=np.asarray(rows["scenario_index"], np.int32),
        object_id=np.asarray(rows["object_id"], np.int32),
        object_type=np.asarray(rows["object_type"], np.int8),
        origin=np.asarray(origins, np.float64).reshape(len(ids), 2),
        trajectory=np.asarray(rows["trajectory"], np.float32).reshape(P, num_modes, T, 2),
        probability=prob,
        sigma=np.zeros((P, num_modes, T, 3), np.float32),
        heading=np.asarray(rows["heading"], np.float32),
        split="validation",
        model={"name": "constant-velocity-synthetic", "num_parameters": 0, "config_hash": ""},
    )
