"""Scoring a prediction file against ground truth: loading, batching, the metrics table.

Ground truth comes from raw WOMD TFRecords (exact: every state, velocities included) or from
shards (Zarr stores or tars, read through kraken.format; a pipeline output's through its
manifest: the agents valid at the current step, the
current state and the future positions and headings; the future velocities, which only the
trajectory classification of mAP reads, are finite differences of the positions and the
boxes keep their current size). Both are converted to one `GroundTruth` per scenario in the
global frame; scoring happens in each scenario's scene frame (the prediction file's origin),
so float32 keeps millimetres.

Marginal (motion) scoring feeds one group per predicted agent (N = 1); joint (interaction)
scoring one group of the objects_of_interest pair (M = 1, N = 2), see kraken.metrics.joint.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
from typing import Iterable, Iterator

import numpy as np

from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig
from kraken.metrics.gmp import GmpConfig, greedy_mode_processing, op_points
from kraken.metrics.motion import MotionMetrics, MotionMetricsAccumulator
from kraken.scene.timeline import CURRENT_INDEX, FUTURE_STEPS, NUM_STEPS, STEP_SECONDS, STEPS_PER_SECOND

__all__ = ["GroundTruth", "ground_truth_from_scene", "ground_truth_from_sample", "load_ground_truth",
           "data_paths", "current_speed", "apply_gmp", "marginal_batches", "evaluate", "metrics_summary",
           "format_table", "synthetic_predictions"]

_TG = NUM_STEPS
_C = CURRENT_INDEX


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """One scenario's tracks in the op's layout, global frame.

    Attributes:
      scenario_id: the scenario.
      object_id: int64 (A,) track ids; object_type: int64 (A,).
      trajectory: float64 (A, 91, 7) [x, y, length, width, heading, vx, vy]; -1 where invalid.
      valid: bool (A, 91).
      tracks_to_predict: int64 track ids to predict (motion challenge).
      objects_of_interest: int64 track ids of the interacting pair (interaction challenge).
      exact: False when derived from a shard (approximate future velocities and sizes).
    """

    scenario_id: str
    object_id: np.ndarray
    object_type: np.ndarray
    trajectory: np.ndarray
    valid: np.ndarray
    tracks_to_predict: np.ndarray
    objects_of_interest: np.ndarray
    exact: bool = True

    def rows(self, ids) -> np.ndarray:
        """Rows of the track ids (-1 where absent)."""
        lookup = {int(v): i for i, v in enumerate(self.object_id)}
        return np.array([lookup.get(int(v), -1) for v in np.asarray(ids).reshape(-1)], np.int64).reshape(np.shape(ids))


def ground_truth_from_scene(scene) -> GroundTruth:
    """From a kraken.scene.Scene (raw records or kraken.synth); a testing scene's 11 steps are padded invalid."""
    t = scene.tracks
    n = min(t.x.shape[1], _TG)
    traj = np.full((len(t.id), _TG, 7), -1.0)
    valid = np.zeros((len(t.id), _TG), bool)
    fields = [t.x, t.y, t.length, t.width, t.heading, t.vx, t.vy]
    traj[:, :n] = np.stack([np.asarray(f, np.float64)[:, :n] for f in fields], axis=-1)
    valid[:, :n] = t.valid[:, :n]
    traj[~valid] = -1.0
    return GroundTruth(
        scenario_id=scene.scenario_id,
        object_id=t.id.astype(np.int64),
        object_type=t.object_type.astype(np.int64),
        trajectory=traj,
        valid=valid,
        tracks_to_predict=t.id[np.asarray(scene.tracks_to_predict, np.int64)].astype(np.int64),
        objects_of_interest=np.asarray(scene.objects_of_interest, np.int64),
    )


def ground_truth_from_sample(sample) -> GroundTruth:
    """From a kraken.format.sample.Sample (a shard): current step and future only (history invalid)."""
    origin = np.asarray(sample.meta["origin"], np.float64)
    cur = np.asarray(sample.current, np.float64)  # x, y, heading, vx, vy, length, width, height (scene frame)
    A = len(sample.id)
    traj = np.full((A, _TG, 7), -1.0)
    valid = np.zeros((A, _TG), bool)
    traj[:, _C] = np.stack([cur[:, 0] + origin[0], cur[:, 1] + origin[1], cur[:, 5], cur[:, 6], cur[:, 2], cur[:, 3],
                            cur[:, 4]], axis=-1)
    valid[:, _C] = True
    if sample.future is not None:
        fut = np.asarray(sample.future, np.float64)
        fv = np.asarray(sample.future_valid, bool)
        F = min(fut.shape[1], _TG - _C - 1)
        xy = np.concatenate([cur[:, None, :2], fut[:, :F, :2]], axis=1)  # [A, F+1, 2]
        ok = np.concatenate([np.ones((A, 1), bool), fv[:, :F]], axis=1)
        # Velocities by differences with the previous step where both are observed, else the next.
        back = np.diff(xy, axis=1) * STEPS_PER_SECOND  # step k+1 minus step k
        vel = np.zeros((A, F, 2))
        has_back = ok[:, :-1] & ok[:, 1:]
        vel[has_back] = back[has_back]
        nxt = np.zeros_like(has_back)
        nxt[:, :-1] = ok[:, 1:-1] & ok[:, 2:] & ~has_back[:, :-1]
        vel[:, :-1][nxt[:, :-1]] = back[:, 1:][nxt[:, :-1]]
        block = np.concatenate([xy[:, 1:] + origin, np.repeat(cur[:, None, 5:7], F, axis=1), fut[:, :F, 2:3], vel],
                               axis=-1)
        traj[:, _C + 1 : _C + 1 + F] = block
        valid[:, _C + 1 : _C + 1 + F] = fv[:, :F]
        traj[~valid] = -1.0
    ids = np.asarray(sample.id, np.int64)
    return GroundTruth(
        scenario_id=sample.scenario_id,
        object_id=ids,
        object_type=np.asarray(sample.type, np.int64),
        trajectory=traj,
        valid=valid,
        tracks_to_predict=ids[np.asarray(sample.is_predict, bool)],
        objects_of_interest=ids[np.asarray(sample.is_interest, bool)],
        exact=False,
    )


def data_paths(spec: str | Iterable[str]) -> list[str]:
    """Expands --data: TFRecord files or globs, `*.zarr` or `*.tar` shards, a pipeline output
    (its manifest.json or folder: the stores it lists, else its tars), or folders holding
    TFRecords or stores (recursively)."""
    from kraken.format.manifest import MANIFEST, decode_manifest, shard_paths

    specs = [spec] if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for s in specs:
        matches = sorted(glob.glob(s)) or [s]
        for m in matches:
            manifest = os.path.join(m, MANIFEST) if os.path.isdir(m) else m
            if os.path.basename(manifest) == MANIFEST and os.path.isfile(manifest):
                with open(manifest, "rb") as f:
                    listed = decode_manifest(f.read(), manifest)
                out += [os.path.join(os.path.dirname(manifest), rel)
                        for rel, _ in shard_paths(listed, "zarr") or shard_paths(listed, "wds")]
                continue
            if m.rstrip("/").endswith(".zarr") or not os.path.isdir(m):
                if not os.path.exists(m):
                    raise FileNotFoundError(f"--data: no such file or folder: {m}")
                out.append(m.rstrip("/"))
                continue
            found = []
            for root, dirs, files in os.walk(m):
                for d in sorted(dirs):
                    if d.endswith(".zarr"):
                        found.append(os.path.join(root, d))
                dirs[:] = [d for d in sorted(dirs) if not d.endswith(".zarr")]
                found += [os.path.join(root, f) for f in sorted(files) if ".tfrecord" in f]
            if not found:
                raise FileNotFoundError(f"--data: no *.zarr shard or *.tfrecord* file under {m}")
            out += found
    return out


def _iter_ground_truth(path: str) -> Iterator[tuple[str, GroundTruth | None]]:
    if path.endswith(".zarr"):
        from kraken.format.zarr_store import ZarrShard

        shard = ZarrShard(path)
        for i in range(len(shard)):
            yield shard.scenario_ids[i], (lambda i=i: ground_truth_from_sample(shard[i]))
    elif path.endswith(".tar"):
        from kraken.format import decode_members
        from kraken.format.tar import read_tar_file, tar_samples

        for key, members in tar_samples(read_tar_file(path)):
            yield key, (lambda m=members, k=key: ground_truth_from_sample(decode_members(m, where=f"{path}:{k}")))
    else:
        from kraken.womd.records import peek_scenario_id, resolve_format, scene_from_record
        from kraken.womd.tfrecord import read_records

        fmt = resolve_format("auto", path)  # Scenario or tf.Example, as the file's first record
        for record in read_records(path):
            sid = peek_scenario_id(record.data)
            yield sid, (lambda data=record.data, i=record.index: ground_truth_from_scene(
                scene_from_record(data, fmt, path=path, record=i, auto=True)))


def load_ground_truth(data, scenario_ids: Iterable[str] | None = None) -> dict[str, GroundTruth]:
    """Ground truth of the scenarios in `data` (see data_paths), only those in `scenario_ids` when given.

    Raises:
      ValueError: a requested scenario is not in the data.
    """
    wanted = None if scenario_ids is None else set(scenario_ids)
    out: dict[str, GroundTruth] = {}
    for path in data_paths(data):
        for sid, make in _iter_ground_truth(path):
            if (wanted is None or sid in wanted) and sid not in out:
                out[sid] = make()
    if wanted is not None and wanted - set(out):
        missing = sorted(wanted - set(out))
        raise ValueError(f"{len(missing)} predicted scenarios are not in --data (first: {missing[:3]})")
    return out


def current_speed(gt: GroundTruth, object_ids) -> np.ndarray:
    """Current speed (m/s) of the given track ids (0 where unknown); GMP's speed scale reads it."""
    rows = gt.rows(object_ids)
    v = gt.trajectory[np.maximum(rows, 0), _C, 5:7]
    return np.where((rows >= 0) & gt.valid[np.maximum(rows, 0), _C], np.hypot(v[..., 0], v[..., 1]), 0.0)


def apply_gmp(predictions, ground_truth: dict[str, GroundTruth], config: GmpConfig):
    """Greedy Mode Processing of a whole Predictions object.

    Eliminated modes keep a copy of their agent's most probable survivor with probability 0
    (a duplicate at the lowest score leaves every metric unchanged), so K stays fixed.

    Returns:
      (trajectory float32 (P, K, T, 2), probability float32 (P, K), alive bool (P, K)).
    """
    speed = np.zeros(predictions.num_agents)
    for s, sid in enumerate(predictions.scenario_ids):
        rows = np.flatnonzero(predictions.scenario_index == s)
        if len(rows) and sid in ground_truth:
            speed[rows] = current_speed(ground_truth[sid], predictions.object_id[rows])
    traj, prob, alive = greedy_mode_processing(predictions.trajectory, predictions.probability, speed,
                                               predictions.object_type, config, heading=predictions.heading)
    best = np.argmax(np.where(alive, prob, -1.0), axis=1)
    fill = traj[np.arange(len(best)), best]
    traj = np.where(alive[:, :, None, None], traj, fill[:, None])
    return traj.astype(np.float32), prob.astype(np.float32), alive


def _gt_arrays(gt: GroundTruth, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    traj = gt.trajectory.copy()
    traj[..., :2] -= origin
    traj[~gt.valid] = -1.0
    return traj.astype(np.float32), gt.valid


def marginal_batches(predictions, ground_truth: dict[str, GroundTruth], trajectory=None, probability=None,
                     all_agents: bool = False, batch_scenarios: int = 64,
                     config: MotionMetricsConfig = CHALLENGE_CONFIG) -> Iterator[dict]:
    """The op's arguments, batch by batch, for marginal scoring of a prediction file.

    Args:
      predictions: kraken.format.predictions.Predictions.
      ground_truth: by scenario id (load_ground_truth).
      trajectory, probability: replacements for the file's (e.g. after GMP), same shapes.
      all_agents: score every predicted agent with ground truth, not only tracks_to_predict.

    Raises:
      ValueError: a tracks_to_predict agent without predictions, or a predicted scenario
        without ground truth.
    """
    trajectory = predictions.trajectory if trajectory is None else trajectory
    probability = predictions.probability if probability is None else probability
    points = op_points(np.asarray(trajectory), config)  # [P, K, 16, 2]
    groups = []
    for s, sid in enumerate(predictions.scenario_ids):
        rows = np.flatnonzero(predictions.scenario_index == s)
        if len(rows) == 0:  # listed without predictions (e.g. a subset): not scored
            continue
        if sid not in ground_truth:
            raise ValueError(f"scenario {sid} has predictions but no ground truth in --data")
        gt = ground_truth[sid]
        ids = predictions.object_id[rows]
        if not all_agents:
            missing = sorted(set(gt.tracks_to_predict.tolist()) - set(ids.tolist()))
            if missing:
                raise ValueError(f"scenario {sid}: tracks_to_predict {missing} have no predictions "
                                 f"(predicted: {sorted(ids.tolist())})")
            keep = np.isin(ids, gt.tracks_to_predict)
        else:
            keep = gt.rows(ids) >= 0
        groups.append((sid, gt, rows[keep]))
    for lo in range(0, len(groups), batch_scenarios):
        chunk = groups[lo : lo + batch_scenarios]
        B = len(chunk)
        A = max(len(g[1].object_id) for g in chunk)
        M = max(1, max(len(g[2]) for g in chunk))
        K = points.shape[1]
        out = {
            "prediction_trajectory": np.zeros((B, M, K, 1, points.shape[2], 2), np.float32),
            "prediction_score": np.zeros((B, M, K), np.float32),
            "ground_truth_trajectory": np.full((B, A, _TG, 7), -1.0, np.float32),
            "ground_truth_is_valid": np.zeros((B, A, _TG), bool),
            "prediction_ground_truth_indices": np.zeros((B, M, 1), np.int64),
            "prediction_ground_truth_indices_mask": np.zeros((B, M, 1), bool),
            "object_type": np.full((B, A), -1, np.int64),
            "object_id": np.full((B, A), -1, np.int64),
            "scenario_id": np.array([g[0] for g in chunk]),
        }
        for b, (sid, gt, rows) in enumerate(chunk):
            origin = predictions.origin[predictions.scenario_index[rows[0]]] if len(rows) else 0.0
            a = len(gt.object_id)
            out["ground_truth_trajectory"][b, :a], out["ground_truth_is_valid"][b, :a] = _gt_arrays(gt, origin)
            out["object_type"][b, :a] = gt.object_type
            out["object_id"][b, :a] = gt.object_id
            out["object_id"][b, a:] = -1 - np.arange(A - a)  # unique ids for the padding
            m = len(rows)
            out["prediction_trajectory"][b, :m, :, 0] = points[rows]
            out["prediction_score"][b, :m] = probability[rows]
            out["prediction_ground_truth_indices"][b, :m, 0] = gt.rows(predictions.object_id[rows])
            out["prediction_ground_truth_indices_mask"][b, :m, 0] = True
        yield out


def evaluate(predictions, ground_truth: dict[str, GroundTruth], gmp: GmpConfig | None = None, joint=None,
             all_agents: bool = False, config: MotionMetricsConfig = CHALLENGE_CONFIG,
             batch_scenarios: int = 64) -> MotionMetrics:
    """Metrics of a prediction file, optionally after GMP (marginal) or as pairwise joint predictions.

    Args:
      joint: None for marginal scoring, or a kraken.metrics.joint.JointConfig to score the
        objects_of_interest pairs built from the marginal predictions (scenarios without a
        pair are skipped).
    """
    acc = MotionMetricsAccumulator(config)
    if joint is not None:
        from kraken.metrics.joint import joint_batches, joint_predictions

        jp = joint_predictions(predictions, ground_truth, joint)
        for batch in joint_batches(jp, ground_truth, config=config, batch_scenarios=batch_scenarios):
            acc.update(**batch)
        return acc.result()
    traj = prob = None
    if gmp is not None:
        traj, prob, _ = apply_gmp(predictions, ground_truth, gmp)
    for batch in marginal_batches(predictions, ground_truth, traj, prob, all_agents, batch_scenarios, config):
        acc.update(**batch)
    return acc.result()


_METRICS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision",
            "soft_mean_average_precision")
_SHORT = {"min_ade": "minADE", "min_fde": "minFDE", "miss_rate": "MissRate", "overlap_rate": "OverlapRate",
          "mean_average_precision": "mAP", "soft_mean_average_precision": "softmAP"}


def metrics_summary(metrics: MotionMetrics, config: MotionMetricsConfig = CHALLENGE_CONFIG) -> dict:
    """The cells plus averages: per type over steps, per step over types, and overall (seen cells only).

    Returns:
      {"cells": {"TYPE_VEHICLE_5": {...}, ...}, "by_type": {"TYPE_VEHICLE": {...}}, "by_step":
      {"5": {...}}, "average": {...}} with the six metrics and num_objects (objects scored: a
      type's count is its largest over the steps); averages are plain means over the seen
      cells, as the leaderboard averages.
    """
    cells = metrics.as_dict()
    for i, name in enumerate(metrics.names):
        cells[name]["num_objects"] = int(metrics.num_objects[i])
    steps = [str(s) for s in config.measurement_steps]

    types = sorted({n.rsplit("_", 1)[0] for n in metrics.names}, key=lambda t: metrics.names.index(f"{t}_{steps[0]}"))
    objects = {t: max(cells[f"{t}_{s}"]["num_objects"] for s in steps) for t in types}

    def mean(names, num_objects):
        seen = [cells[n] for n in names if cells[n]["valid"]]
        if not seen:
            return None
        row = {k: float(np.mean([c[k] for c in seen])) for k in _METRICS}
        row["num_objects"] = int(num_objects)
        return row

    by_type = {t: mean([f"{t}_{s}" for s in steps], objects[t]) for t in types}
    by_step = {s: mean([f"{t}_{s}" for t in types], sum(cells[f"{t}_{s}"]["num_objects"] for t in types))
               for s in steps}
    return {"cells": cells, "by_type": {k: v for k, v in by_type.items() if v},
            "by_step": {k: v for k, v in by_step.items() if v},
            "average": mean(list(metrics.names), sum(objects.values()))}


def format_table(summary: dict, config: MotionMetricsConfig = CHALLENGE_CONFIG) -> str:
    """A fixed-width text table of metrics_summary: one row per seen cell, then the averages."""
    head = f"{'cell':<22}" + "".join(f"{_SHORT[k]:>12}" for k in _METRICS) + f"{'objects':>9}"
    lines = [head, "-" * len(head)]

    def row(label, values):
        return f"{label:<22}" + "".join(f"{values[k]:>12.4f}" for k in _METRICS) + f"{values['num_objects']:>9d}"

    for name, values in summary["cells"].items():
        if values["valid"]:
            s = int(name.rsplit("_", 1)[1])
            lines.append(row(f"{name} ({config.seconds(s):g}s)", values))
    lines.append("-" * len(head))
    for t, values in summary["by_type"].items():
        lines.append(row(f"{t} (avg)", values))
    for s, values in summary["by_step"].items():
        lines.append(row(f"step {s} ({config.seconds(int(s)):g}s, avg)", values))
    if summary["average"]:
        lines.append(row("AVERAGE", summary["average"]))
    return "\n".join(lines)


def write_json(path: str, data: dict) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=False)
        f.write("\n")
    os.replace(tmp, path)


def synthetic_predictions(scenes, seed: int = 0, num_modes: int = 6, speed_sigma: float = 0.12,
                          yaw_rate_sigma: float = 0.08, noise: float = 0.3, duplicate_p: float = 0.5,
                          agents: str = "predict"):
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
    T, dt = FUTURE_STEPS, STEP_SECONDS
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
            logits = -0.5 * (z ** 2 + w ** 2) + 0.5 * rng.standard_normal(num_modes)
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
