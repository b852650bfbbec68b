"""Predictions of a trained Kraken model (or the constant-velocity baseline) over shards, as a
kraken.format.predictions file.

    from kraken.train.predict import load_predictor, predict_shards
    predictor = load_predictor("runs/cpu-small/best.pt")          # or constant_velocity_predictor()
    predictions, summary = predict_shards(predictor, "data/demo/val/manifest.json")
    write_predictions("val.ktb", predictions)

Per scenario, every tracks_to_predict agent (is_predict) gets K modes x T steps of x, y in the
scene frame, mode probabilities, and Sigma as (a, b, c) in the agent frame. Sigma, by the
model's covariance mode:
    trainable, trainable_min   the decoders' (a, b, c)
    constant                   the per-type constant of the config
    waymo                      the fixed Waymo-window covariance, oriented along each mode's own
                               direction of travel (the loss orients it along the ground truth,
                               which a prediction does not have)
The baseline's (a, b, c) are its isotropic std0 + std_rate * t.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch.utils.data import DataLoader

from kraken.data import ShardStream, collate
from kraken.format import RasterGeometry
from kraken.format.predictions import Predictions
from kraken.model import ConstantVelocity, ModelConfig
from kraken.model.covariance import constant_covariance, waymo_covariance
from kraken.scene.timeline import FUTURE_STEPS
from kraken.train.checkpoint import load_checkpoint
from kraken.train.config import config_from_dict, model_config_hash
from kraken.train.network import build_model, check_geometry, float_output, num_parameters
from kraken.train.validation import min_ade

__all__ = [
    "Predictor",
    "load_predictor",
    "constant_velocity_predictor",
    "predict_batches",
    "predict_shards",
    "BASELINES",
    "displacement_headings",
]

BASELINES = ("constant-velocity",)


@dataclasses.dataclass
class Predictor:
    """A module with Kraken's output interface and what the prediction file says about it.

    Attributes:
      module: Kraken or ConstantVelocity.
      name: the model name written to the file's meta.
      num_parameters: its parameter count.
      config_hash: kraken.train.config.model_config_hash of its ModelConfig ("" for baselines).
      model_config: the ModelConfig (None for baselines): decides how Sigma is filled in.
      extra: more meta (checkpoint path, step).
      geometry: the raster geometry the model was trained on; data of another is refused
        (None for baselines, which read no raster).
    """

    module: torch.nn.Module
    name: str
    num_parameters: int
    config_hash: str
    model_config: ModelConfig | None = None
    extra: dict = dataclasses.field(default_factory=dict)
    geometry: RasterGeometry | None = None

    def meta(self) -> dict:
        return {"name": self.name, "num_parameters": self.num_parameters, "config_hash": self.config_hash, **self.extra}


def load_predictor(checkpoint: str, device="cpu") -> Predictor:
    """The model of a training checkpoint (kraken.train.checkpoint), in eval mode.

    Raises:
      ValueError: not a checkpoint of this version, or one that records no raster geometry
        (it saw no data).
    """
    state = load_checkpoint(checkpoint, map_location=device)
    if state.get("raster_geometry") is None:
        raise ValueError(
            f"checkpoint {str(checkpoint)!r} records no raster geometry (it was written before its "
            "first batch): train it for at least one step"
        )
    geometry = RasterGeometry.from_meta(state["raster_geometry"], f"checkpoint {checkpoint}")
    config = config_from_dict(state["config"])
    module = build_model(config.model, config.data.raster_pool)
    module.load_state_dict(state["model"])
    module.to(device).eval()
    return Predictor(
        module,
        state.get("model_name", "kraken"),
        num_parameters(module),
        model_config_hash(config.model),
        config.model,
        {"checkpoint": str(checkpoint), "step": int(state["step"])},
        geometry,
    )


def constant_velocity_predictor(future_steps: int = FUTURE_STEPS, power: float = 1.5) -> Predictor:
    """kraken.model.ConstantVelocity (six speed factors, every tracks_to_predict agent)."""
    module = ConstantVelocity(future_steps=future_steps, decode_agents="predict", power=power).eval()
    return Predictor(module, "constant-velocity", 0, "")


def displacement_headings(modes_xy: torch.Tensor, min_step_m: float = 1e-2) -> torch.Tensor:
    """Direction of travel of each mode at each step, agent frame: (..., T, 2) -> (..., T).

    The heading of the step's displacement from the previous point (the agent at the origin
    before step 1); where a step moves less than min_step_m the previous heading is kept
    (0, straight ahead, before the first real move). For the covariance of a mode's steps; GMP
    orients its windows by kraken.metrics.gmp.mode_headings (per point, the agent's own heading
    while a mode stands still).
    """
    prev = torch.cat([torch.zeros_like(modes_xy[..., :1, :]), modes_xy[..., :-1, :]], dim=-2)
    d = modes_xy - prev
    moving = torch.linalg.vector_norm(d, dim=-1) >= min_step_m
    angle = torch.where(moving, torch.atan2(d[..., 1], d[..., 0]), 0.0)
    # Forward-fill over steps that do not move: index of the last moving step so far.
    t = torch.arange(angle.shape[-1], device=angle.device).expand_as(angle)
    last = torch.cummax(torch.where(moving, t, -1), dim=-1).values
    filled = torch.gather(angle, -1, last.clamp(min=0))
    return torch.where(last >= 0, filled, 0.0)


def _sigma(predictor: Predictor, out, batch) -> torch.Tensor:
    """(B, A, K, T, 3) a, b, c."""
    b_, a_, k, t = out.modes_xy.shape[:4]
    cfg = predictor.model_config
    if cfg is None or cfg.loss.covariance.predicted:
        a, b, c = out.a, out.b, out.c
    elif cfg.loss.covariance.mode == "constant":
        a, b, c = constant_covariance(cfg.loss.covariance, cfg.loss.power, batch.type, out.modes_xy.dtype)
    else:
        heading = displacement_headings(out.modes_xy).reshape(b_, a_ * k, t)
        speed = torch.linalg.vector_norm(batch.current[..., 3:5], dim=-1).to(out.modes_xy.dtype)
        a, b, c = waymo_covariance(
            cfg.loss.covariance,
            cfg.loss.power,
            heading,
            speed.repeat_interleave(k, dim=1),
            batch.type.repeat_interleave(k, dim=1),
        )
        a, b, c = (v.reshape(b_, a_, k, t) for v in (a, b, c))
    shape = (b_, a_, k, t)
    return torch.stack([v.expand(shape) for v in (a, b, c)], dim=-1)


@torch.no_grad()
def predict_batches(
    predictor: Predictor, batches, device="cpu", split: str = "validation", max_scenes: int = 0
) -> tuple[Predictions, dict]:
    """Runs the predictor over scene-view batches.

    Args:
      predictor: what predicts.
      batches: iterable of kraken.data Batch (scene view: each scenario once).
      device: where the module runs.
      split: written to the file's meta.
      max_scenes: stop after this many scenarios (0: all).

    Returns:
      (Predictions, summary) where summary is {"scenarios", "agents", "min_ade" (plain minADE
      over the valid future steps of the predicted agents, m; NaN without ground truth),
      "scored_agents"}.

    Raises:
      ValueError: a scenario seen twice (agent-view batches), or a batch of another raster
        geometry than the model was trained on.
    """
    module = predictor.module.to(device).eval()
    rows = {
        name: []
        for name in ("scenario_index", "object_id", "object_type", "trajectory", "probability", "sigma", "heading")
    }
    scenario_ids, origins, index_of = [], [], {}
    ade_sum, scored = 0.0, 0
    for batch in batches:
        if predictor.geometry is not None:
            check_geometry(predictor.geometry, batch.geometry, f"scenario {batch.scenario_id[0]}")
        batch = batch.to(device)
        out = float_output(module(batch))
        keep = batch.is_predict.bool() & batch.agent_mask.bool() & out.decoded
        if batch.future_valid is not None:
            s, n = min_ade(out, batch, keep)
            ade_sum, scored = ade_sum + float(s), scored + int(n)
        scene_xy = out.to_scene(batch.current.float())
        sigma = _sigma(predictor, out, batch)
        prob = out.scores()
        for i, sid in enumerate(batch.scenario_id):
            if sid in index_of:
                raise ValueError(f"batches should hold each scenario once (scene view), got {sid!r} twice")
            index_of[sid] = len(scenario_ids)
            scenario_ids.append(sid)
            origins.append(batch.origin[i].cpu().numpy())
            m = keep[i]
            count = int(m.sum())
            rows["scenario_index"].append(np.full(count, index_of[sid], np.int32))
            rows["object_id"].append(batch.id[i][m].cpu().numpy().astype(np.int32))
            rows["object_type"].append(batch.type[i][m].cpu().numpy().astype(np.int8))
            rows["trajectory"].append(scene_xy[i][m].cpu().numpy().astype(np.float32))
            rows["probability"].append(prob[i][m].cpu().numpy().astype(np.float32))
            rows["sigma"].append(sigma[i][m].cpu().numpy().astype(np.float32))
            rows["heading"].append(batch.current[i, :, 2][m].cpu().numpy().astype(np.float32))
        if max_scenes and len(scenario_ids) >= max_scenes:
            break
    if not scenario_ids:
        raise ValueError("batches should hold at least one scenario, got none")
    arrays = {k: np.concatenate(v) for k, v in rows.items()}
    predictions = Predictions(
        scenario_ids=tuple(scenario_ids),
        origin=np.stack(origins).astype(np.float64),
        split=split,
        model=predictor.meta(),
        **arrays,
    )
    summary = {
        "scenarios": len(scenario_ids),
        "agents": int(len(arrays["object_id"])),
        "min_ade": ade_sum / scored if scored else math.nan,
        "scored_agents": scored,
    }
    return predictions, summary


def predict_shards(
    predictor: Predictor,
    data,
    batch_size: int = 8,
    num_workers: int = 0,
    device="cpu",
    split: str = "validation",
    max_scenes: int = 0,
) -> tuple[Predictions, dict]:
    """predict_batches over shards (a manifest.json, a brace pattern or tar paths), in shard order."""
    ds = ShardStream(
        data, view="scene", shuffle_shards=False, shuffle_buffer=0, rank=0, world_size=1, contents=("rasters",)
    )  # the model reads no vector map
    loader = DataLoader(ds, batch_size=batch_size, num_workers=num_workers, collate_fn=collate)
    return predict_batches(predictor, loader, device, split, max_scenes)
