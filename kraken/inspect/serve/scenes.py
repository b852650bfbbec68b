"""What the scene page shows, as JSON-ready dicts and PNG bytes: raster layers, agents with
their history and future trails, the vector map, predicted modes with per-agent metrics, and
the raw record's 91 steps.

Geometry is `kraken.inspect.draw`'s: everything is sent in raster pixels (u right, v down,
0..S), so the browser draws vectors over the layer images without knowing the frames. Layer
colours are `kraken.raster.render`'s, one channel per transparent PNG, stacked in its order.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import math
import os
import threading

import cv2
import numpy as np

from kraken.errors import FormatError, RecordError, ShardError, UserError
from kraken.inspect.draw import (
    AGENT_COLORS,
    MAP_LAYERS,
    MODE_COLORS,
    SIGNAL_COLORS,
    VECTOR_COLORS,
    agent_box,
    history_in_scene,
    prediction_rows,
    sample_raster,
    scene_to_pixel,
    vector_map_in_pixels,
)
from kraken.inspect.output import Output
from kraken.inspect.reports import TYPE_NAMES
from kraken.raster import render as render_raster
from kraken.raster.render import COLORS, LAYER_ORDER

__all__ = ["SceneSource", "LAYER_ORDER", "DEFAULT_LAYERS", "vector_map_json"]

DEFAULT_LAYERS = MAP_LAYERS
# A swatch per layer for the toggles (the colour its pixels get; code channels get a ramp's middle).
LAYER_SWATCH = {
    **{k: v for k, v in COLORS.items()},
    "lane_available": COLORS["unavailable"],
    "lane_speed_limit": (120, 200, 60),
    "lane_direction": (255, 120, 0),
}
METRIC_STEPS = {"3 s": 5, "5 s": 9, "8 s": 15}  # name -> measurement step of the challenge config


def _round(a, nd=2):
    return np.round(np.asarray(a, np.float64), nd).tolist()


def _hex(rgb) -> str:
    r, g, b = rgb
    return f"#{r:02x}{g:02x}{b:02x}"


def vector_map_json(sample, px, size: int) -> dict | None:
    """The sample's vector map in raster pixels, the features that reach the raster: features
    (id, kind, type, closed, points [[u, v], ...]) bottom first, and the current step's
    signals (lane, state, color, point [u, v]); None for a sample without a vector map."""
    if not sample.has_vectors:
        return None
    features, signals = vector_map_in_pixels(sample, px, size)
    return {
        "features": [{**f, "points": _round(f["points"])} for f in features],
        "signals": [{**s, "point": _round(s["point"])} for s in signals],
    }


def _png(rgba: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", np.ascontiguousarray(rgba[:, :, [2, 1, 0, 3]]))
    if not ok:
        raise ValueError("OpenCV could not encode a PNG")
    return data.tobytes()


@dataclasses.dataclass(frozen=True)
class PredictionFile:
    """One --predictions file, read once: its Predictions and a label."""

    path: str
    label: str
    predictions: object  # kraken.format.predictions.Predictions
    index: dict  # scenario id -> position in predictions.scenario_ids


def load_prediction_file(path: str) -> PredictionFile:
    from kraken.format.predictions import read_predictions

    preds = read_predictions(path)
    name = (preds.model or {}).get("name") or os.path.basename(path)
    return PredictionFile(
        path=path, label=str(name), predictions=preds, index={sid: i for i, sid in enumerate(preds.scenario_ids)}
    )


def raw_files(patterns: list[str]) -> dict[str, str]:
    """--raw globs -> {path as given and its absolute path and base name: path}.

    Raises:
      ValueError: a pattern matches no file.
    """
    out: dict[str, str] = {}
    for pattern in patterns:
        matches = sorted(p for p in glob.glob(pattern) if os.path.isfile(p))
        if not matches:
            raise UserError(f"--raw should match TFRecord files, got {pattern!r}: no file matches")
        for path in matches:
            for name in (path, os.path.abspath(path), os.path.basename(path)):
                out.setdefault(name, path)
    return out


class SceneSource:
    """Samples of an output by scenario id (a few kept decoded), and everything drawn from them.

    Args:
      out: the output.
      shard_of: scenario id -> shard name (the catalog's).
      predictions: PredictionFiles, in the order given.
      raw: raw_files() of --raw, or {}.
    """

    CACHE = 8

    def __init__(self, out: Output, shard_of, predictions=(), raw=None):
        self.out = out
        self.shard_of = shard_of
        self.predictions = list(predictions)
        self.raw = raw or {}
        self._shards = {s.get("name"): s for s in out.shards}
        self._samples: collections.OrderedDict = collections.OrderedDict()
        self._stores: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()

    # -- samples -----------------------------------------------------------------------------

    def sample(self, scenario_id: str):
        """The decoded Sample. Raises KeyError for an unknown id, ShardError for an unreadable shard."""
        with self._lock:
            if scenario_id in self._samples:
                self._samples.move_to_end(scenario_id)
                return self._samples[scenario_id]
            shard = self._shards[self.shard_of(scenario_id)]
            sample = self._read(shard, scenario_id)
            self._samples[scenario_id] = sample
            while len(self._samples) > self.CACHE:
                self._samples.popitem(last=False)
            return sample

    def _read(self, shard: dict, scenario_id: str):
        name = shard.get("name")
        zarr_path = self.out.zarr_path(shard)
        tar_path = self.out.tar_path(shard)
        # Zarr when there is one (random access: one raster chunk); the tar otherwise.
        path = zarr_path if zarr_path and os.path.isdir(zarr_path) else tar_path
        if path is None:
            raise ShardError(f"shard {name}", "missing", "the manifest lists neither a .tar nor a .zarr file")
        try:
            if path == zarr_path:
                from kraken.format.zarr_store import ZarrShard

                store = self._stores.get(name)
                if store is None:
                    store = self._stores[name] = ZarrShard(zarr_path)
                    while len(self._stores) > self.CACHE:
                        self._stores.popitem(last=False)
                return store[store.index_of(scenario_id)]
            from kraken.format import decode_members

            members = self.out.members(shard, scenario_id)
            return decode_members(members, where=f"{name}/{scenario_id}")
        except FileNotFoundError:
            raise ShardError(f"shard {name}/{os.path.basename(path)}", "missing", "no such file") from None
        except (FormatError, RecordError, OSError, KeyError, ValueError) as err:
            raise ShardError(
                f"shard {name}/{os.path.basename(path)}", "unreadable", str(err), key=scenario_id
            ) from None

    # -- layers ------------------------------------------------------------------------------

    def layer_png(self, scenario_id: str, channel: str) -> bytes:
        """One channel painted in `inspect render`'s colours on a transparent background."""
        rgb = render_raster(sample_raster(self.sample(scenario_id)), [channel])
        alpha = np.where(rgb.any(axis=-1), 255, 0).astype(np.uint8)
        return _png(np.concatenate([rgb, alpha[..., None]], axis=-1))

    # -- the scene ---------------------------------------------------------------------------

    def scene(self, scenario_id: str) -> dict:
        """Agents with their trails, the vector map, predictions and metrics in raster pixels, for
        the scene page."""
        sample = self.sample(scenario_id)
        angle = float(sample.meta["raster_angle"])
        size, resolution = sample.raster_size, sample.geometry.resolution

        def px(xy):
            return scene_to_pixel(xy, angle, resolution, size)

        agents = []
        for i in range(sample.num_agents):
            x, y, heading, vx, vy, length, width, _ = (float(v) for v in sample.current[i])
            corners = px(agent_box(sample.current[i]))
            centre = px(sample.current[i, :2])
            front = (corners[0] + corners[1]) / 2
            agent = {
                "index": i,
                "track_index": int(sample.track_index[i]),
                "id": int(sample.id[i]),
                "type": TYPE_NAMES.get(int(sample.type[i]), str(int(sample.type[i]))),
                "x": round(x, 2),
                "y": round(y, 2),
                "heading": round(heading, 3),
                "speed": round(math.hypot(vx, vy), 2),
                "vx": round(vx, 2),
                "vy": round(vy, 2),
                "length": round(length, 2),
                "width": round(width, 2),
                "sdc": bool(sample.is_sdc[i]),
                "predict": bool(sample.is_predict[i]),
                "difficulty": int(sample.difficulty[i]),
                "interest": bool(sample.is_interest[i]),
                "history_valid": int(sample.history_valid[i].sum()),
                "box": _round(corners),
                "centre": _round(centre),
                "front": _round(front),
                "history": _round(px(history_in_scene(sample, i))),
            }
            if sample.has_future:
                agent["future_valid"] = int(sample.future_valid[i].sum())
                agent["future"] = _round(px(sample.future[i, sample.future_valid[i], :2]))
            agents.append(agent)
        shard = self.shard_of(scenario_id)
        return {
            "scenario_id": sample.scenario_id,
            "shard": shard,
            "meta": sample.meta,
            "size": size,
            "resolution": resolution,
            "north_up": abs(angle) < 1e-9,
            "layers": [
                {"name": n, "default": n in DEFAULT_LAYERS, "swatch": _hex(LAYER_SWATCH.get(n, (200, 200, 200)))}
                for n in LAYER_ORDER
            ],
            "agents": agents,
            "vector_map": vector_map_json(sample, px, size),
            "vector_colors": {k: _hex(c) for k, c in VECTOR_COLORS.items()},
            "signal_colors": {k: _hex(c) for k, c in SIGNAL_COLORS.items()},
            "predictions": [self._predictions(f, sample, px) for f in self.predictions],
            "mode_colors": [_hex(c) for c in MODE_COLORS],
            "agent_colors": {TYPE_NAMES[k]: _hex(c) for k, c in AGENT_COLORS.items()},
            "raw": self.raw_source(sample) is not None,
        }

    def _predictions(self, pf: PredictionFile, sample, px) -> dict:
        preds = pf.predictions
        rows = prediction_rows(preds, sample)
        out = {"label": pf.label, "file": os.path.basename(pf.path), "agents": []}
        if rows is None:
            out["note"] = f"no predictions for {sample.scenario_id} in {os.path.basename(pf.path)}"
            return out
        si = pf.index[sample.scenario_id]
        shift = preds.origin[si] - np.asarray(sample.meta["origin"], np.float64)
        metrics = self._metrics(preds, rows, sample) if sample.has_future else {}
        for r in rows:
            trajectory = preds.trajectory[r].astype(np.float64) + shift  # (K, T, 2) scene frame
            order = np.argsort(-preds.probability[r], kind="stable")
            out["agents"].append(
                {
                    "id": int(preds.object_id[r]),
                    "modes": [
                        {
                            "rank": rank,
                            "probability": round(float(preds.probability[r, k]), 4),
                            "points": _round(px(trajectory[k])),
                        }
                        for rank, k in enumerate(order)
                    ],
                    "metrics": metrics.get(int(preds.object_id[r])),
                }
            )
        return out

    def _metrics(self, preds, rows, sample) -> dict:
        """Per predicted agent: minADE, minFDE and miss at 3/5/8 s, by the official definitions
        (kraken.metrics: the same scoring as `kraken eval`, one agent at a time)."""
        from kraken.metrics.eval import score_predictions
        from kraken.metrics.ground_truth import ground_truth_from_sample

        gt = {sample.scenario_id: ground_truth_from_sample(sample)}
        si = int(preds.scenario_index[rows[0]])
        out = {}
        for r in rows:
            one = dataclasses.replace(
                preds,
                scenario_ids=(sample.scenario_id,),
                scenario_index=np.zeros(1, np.int32),
                object_id=preds.object_id[r : r + 1],
                object_type=preds.object_type[r : r + 1],
                origin=preds.origin[si : si + 1],
                trajectory=preds.trajectory[r : r + 1],
                probability=preds.probability[r : r + 1],
                sigma=preds.sigma[r : r + 1],
                heading=preds.heading[r : r + 1],
            )
            result = score_predictions(one, gt, all_agents=True)
            cells = {}
            for label, step in METRIC_STEPS.items():
                for i, name in enumerate(result.names):
                    if name.endswith(f"_{step}") and result.valid[i] and result.num_objects[i]:
                        cells[label] = {
                            "min_ade": round(float(result.min_ade[i]), 3),
                            "min_fde": round(float(result.min_fde[i]), 3),
                            "miss": bool(result.miss_rate[i] > 0.5),
                        }
            out[int(preds.object_id[r])] = cells or None
        return out

    # -- the raw record ----------------------------------------------------------------------

    def raw_source(self, sample) -> str | None:
        """The --raw file holding this sample's source record, or None."""
        source = str(sample.meta.get("source", ""))
        for name in (source, os.path.abspath(source), os.path.basename(source)):
            if name in self.raw:
                return self.raw[name]
        return None

    def raw_steps(self, scenario_id: str) -> dict:
        """Every track of the source record at every step, in raster pixels.

        Raises:
          KeyError: --raw has no file for this scene. ValueError: the record is not there or
          holds another scenario.
        """
        from kraken.womd.records import scene_from_record
        from kraken.womd.tfrecord import read_records

        sample = self.sample(scenario_id)
        path = self.raw_source(sample)
        if path is None:
            raise KeyError(f"no --raw file holds the source of {scenario_id} ({sample.meta.get('source')})")
        record = int(sample.meta.get("record", -1))
        for rec in read_records(path):
            if rec.index == record:
                # The sample says which WOMD format its source is (Scenario or tf.Example).
                scene = scene_from_record(
                    rec.data, sample.meta.get("input_format", "scenario"), path=path, record=rec.index
                )
                break
        else:
            raise ValueError(f"{path}: has no record {record} (the source of {scenario_id})")
        if scene.scenario_id != scenario_id:
            raise ValueError(f"{path}: record {record} is scenario {scene.scenario_id}, not {scenario_id}")
        t = scene.tracks
        origin = np.asarray(sample.meta["origin"], np.float64)
        angle = float(sample.meta["raster_angle"])
        size, resolution = sample.raster_size, sample.geometry.resolution
        uv = scene_to_pixel(np.stack([t.x - origin[0], t.y - origin[1]], -1), angle, resolution, size)
        tracks = []
        for j in range(t.num_tracks):
            valid = t.valid[j]
            tracks.append(
                {
                    "id": int(t.id[j]),
                    "type": TYPE_NAMES.get(int(t.object_type[j]), "other"),
                    "u": [round(float(v), 2) if ok else None for v, ok in zip(uv[j, :, 0], valid)],
                    "v": [round(float(v), 2) if ok else None for v, ok in zip(uv[j, :, 1], valid)],
                    # heading in the picture: the raster's rotation taken off (v points down)
                    "a": [round(float(h) - angle, 3) if ok else None for h, ok in zip(t.heading[j], valid)],
                    "l": [round(float(v) / resolution, 2) for v in t.length[j]],
                    "w": [round(float(v) / resolution, 2) for v in t.width[j]],
                }
            )
        return {
            "scenario_id": scenario_id,
            "source": path,
            "record": record,
            "steps": int(t.num_steps),
            "current": int(scene.current_time_index),
            "tracks": tracks,
        }
