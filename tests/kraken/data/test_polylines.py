"""kraken.data.polylines: segments equal MTR's own cutting, per-agent polylines equal a plain
numpy reference and MTR's per-agent selection, and the datasets' `contents` option."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import sys
import types
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.train


# --- MTR's code as the oracle ---------------------------------------------------------------


def _rotate_points_along_z(points, angle):
    """What mtr.utils.common_utils.rotate_points_along_z does for (B, N, 2) points: each row's
    points rotated counter-clockwise by its angle (MTR multiplies by [[c, s], [-s, c]])."""
    import torch

    c, s = torch.cos(angle), torch.sin(angle)
    x, y = points[..., 0], points[..., 1]
    return torch.stack([x * c[:, None] - y * s[:, None], x * s[:, None] + y * c[:, None]], dim=-1)


@contextlib.contextmanager
def _stub_modules(stubs: dict):
    saved = {name: sys.modules.get(name) for name in stubs}
    sys.modules.update(stubs)
    try:
        yield
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def _load(name: str, path: Path, stubs: dict):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    with _stub_modules(stubs):
        spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def mtr(mtr_reference_path):
    """MTR's waymo_dataset.py, data_preprocess.py and waymo_types.py, run unmodified.

    Their imports that are not installed here are stand-ins, none of them used by the functions
    under test: mtr.datasets.dataset (DatasetTemplate, a base class), mtr.config (cfg),
    tensorflow, tqdm and waymo_open_dataset (file reading and protos). mtr.utils.common_utils
    holds rotate_points_along_z, written above, which create_map_data_for_center_objects calls.
    """
    reference = mtr_reference_path
    if not (reference / "waymo_dataset.py").is_file():
        pytest.skip(f"MTR's waymo_dataset.py not found in {reference} (KRAKEN_reference)")
    pytest.importorskip("torch")
    waymo_types = _load("waymo_types", reference / "waymo_types.py", {})
    protos = types.ModuleType("waymo_open_dataset.protos")
    protos.scenario_pb2 = types.ModuleType("waymo_open_dataset.protos.scenario_pb2")
    tqdm = types.ModuleType("tqdm")
    tqdm.tqdm = None
    preprocess = _load(
        "mtr_data_preprocess",
        reference / "data_preprocess.py",
        {
            "tensorflow": types.ModuleType("tensorflow"),
            "tqdm": tqdm,
            "waymo_open_dataset": types.ModuleType("waymo_open_dataset"),
            "waymo_open_dataset.protos": protos,
            "waymo_open_dataset.protos.scenario_pb2": protos.scenario_pb2,
            "waymo_types": waymo_types,
        },
    )
    dataset = types.ModuleType("mtr.datasets.dataset")
    dataset.DatasetTemplate = object
    utils = types.ModuleType("mtr.utils")
    utils.common_utils = types.SimpleNamespace(rotate_points_along_z=_rotate_points_along_z)
    config = types.ModuleType("mtr.config")
    config.cfg = None
    waymo_dataset = _load(
        "mtr_waymo_dataset",
        reference / "waymo_dataset.py",
        {
            "mtr": types.ModuleType("mtr"),
            "mtr.datasets": types.ModuleType("mtr.datasets"),
            "mtr.datasets.dataset": dataset,
            "mtr.utils": utils,
            "mtr.config": config,
        },
    )
    return types.SimpleNamespace(types=waymo_types, preprocess=preprocess, dataset=waymo_dataset.WaymoDataset)


def mtr_all_polylines(roadgraph, mtr) -> np.ndarray:
    """MTR's map_infos["all_polylines"] (num_points, 7) float32 for a roadgraph, built feature
    by feature as its decode_map_features_from_proto does, with its get_polyline_dir and its
    type tables. Driveways, which it predates, get PolylineType.DRIVEWAY (20)."""
    from kraken.scene import MapFeatureKind

    t = mtr.types
    rows = []
    for i in range(roadgraph.num_features):
        kind, code = int(roadgraph.kind[i]), int(roadgraph.type[i])
        xyz = roadgraph.points.row(i)
        if kind == MapFeatureKind.STOP_SIGN:
            rows.append(np.array([[*xyz[0], 0, 0, 0, t.polyline_type["TYPE_STOP_SIGN"]]]))
            continue
        if kind == MapFeatureKind.LANE:
            global_type = t.polyline_type[t.lane_type[code]]
        elif kind == MapFeatureKind.ROAD_LINE:
            global_type = t.polyline_type[t.road_line_type[code]]
        elif kind == MapFeatureKind.ROAD_EDGE:
            global_type = t.polyline_type[t.road_edge_type[code]]
        elif kind == MapFeatureKind.CROSSWALK:
            global_type = t.polyline_type["TYPE_CROSSWALK"]
        elif kind == MapFeatureKind.SPEED_BUMP:
            global_type = t.polyline_type["TYPE_SPEED_BUMP"]
        else:
            assert kind == MapFeatureKind.DRIVEWAY
            global_type = 20
        direction = mtr.preprocess.get_polyline_dir(xyz)
        rows.append(np.concatenate([xyz, direction, np.full((len(xyz), 1), global_type)], axis=-1))
    return np.concatenate(rows).astype(np.float32)


def padded_segments(segments, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Our segments in the form MTR's generate_batch_polylines_from_map returns: (S, n, 7)
    [x, y, z, direction, type] float32, zero-padded, and the (S, n) int32 mask."""
    out = np.zeros((segments.num_segments, n, 7), np.float32)
    mask = np.zeros((segments.num_segments, n), np.int32)
    for s in range(segments.num_segments):
        a, b = segments.offsets[s], segments.offsets[s + 1]
        out[s, : b - a] = np.concatenate([segments.points[a:b], segments.direction[a:b], segments.type[a:b, None]], -1)
        mask[s, : b - a] = 1
    return out, mask


# --- samples -------------------------------------------------------------------------------


def _vector_config():
    from kraken.features import ContentsConfig, FeaturizeConfig

    return FeaturizeConfig(contents=ContentsConfig(rasters=False))


@pytest.fixture(scope="module")
def womd_sample(womd_fixture_path):
    from kraken.features import sample_from_scene
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    record = next(read_records(str(womd_fixture_path))).data
    return sample_from_scene(scene_from_scenario_bytes(record), _vector_config())


@pytest.fixture(scope="module")
def synthetic_samples():
    """Three generated scenes of different sizes and the hand-built one with every map kind."""
    from kraken.features import sample_from_scene
    from kraken.synth import generate_scene
    from tests.helpers import make_scene

    scenes = [generate_scene(seed, "training", 0, i) for seed, i in ((0, 0), (1, 3), (2, 5))] + [make_scene()]
    return [sample_from_scene(scene, _vector_config()) for scene in scenes]


# --- segments ------------------------------------------------------------------------------

CONFIGS = [(20, 1.0, 1), (7, 0.5, 1), (20, 1.0, 3)]  # (points, break distance, point interval)


@pytest.mark.parametrize("points, break_distance, interval", CONFIGS)
def test_segments_equal_mtr_on_the_womd_record(womd_sample, mtr, points, break_distance, interval):
    from kraken.data.polylines import SegmentConfig, segments_from_roadgraph

    config = SegmentConfig(points=points, break_distance=break_distance, point_interval=interval)
    segments = segments_from_roadgraph(womd_sample.roadgraph, config)
    want, want_mask = mtr.dataset.generate_batch_polylines_from_map(
        mtr_all_polylines(womd_sample.roadgraph, mtr),
        point_sampled_interval=interval,
        vector_break_dist_thresh=break_distance,
        num_points_each_polyline=points,
    )
    got, got_mask = padded_segments(segments, points)
    np.testing.assert_array_equal(got, want.numpy())
    np.testing.assert_array_equal(got_mask, want_mask.numpy())
    if config == SegmentConfig():
        # The record has runs that cross from one feature into the next: the reason MTR's
        # single sequence is kept rather than cutting feature by feature.
        crossing = [
            s
            for s in range(segments.num_segments)
            if len(set(segments.feature[segments.offsets[s] : segments.offsets[s + 1]])) > 1
        ]
        assert len(crossing) >= 5


@pytest.mark.parametrize("points, break_distance, interval", CONFIGS)
def test_segments_equal_mtr_on_synthetic_scenes(synthetic_samples, mtr, points, break_distance, interval):
    from kraken.data.polylines import SegmentConfig, segments_from_roadgraph

    config = SegmentConfig(points=points, break_distance=break_distance, point_interval=interval)
    for sample in synthetic_samples:
        segments = segments_from_roadgraph(sample.roadgraph, config)
        want, want_mask = mtr.dataset.generate_batch_polylines_from_map(
            mtr_all_polylines(sample.roadgraph, mtr),
            point_sampled_interval=interval,
            vector_break_dist_thresh=break_distance,
            num_points_each_polyline=points,
        )
        got, got_mask = padded_segments(segments, points)
        np.testing.assert_array_equal(got, want.numpy(), err_msg=sample.scenario_id)
        np.testing.assert_array_equal(got_mask, want_mask.numpy(), err_msg=sample.scenario_id)


def test_segment_fields_follow_the_roadgraph(synthetic_samples):
    from kraken.data.polylines import PolylineType, segments_from_roadgraph
    from kraken.scene import MapFeatureKind, Ragged

    sample = synthetic_samples[-1]  # every kind, one feature each
    rg = sample.roadgraph
    segments = segments_from_roadgraph(rg)
    feature_of_point = np.repeat(np.arange(rg.num_features), rg.points.lengths)
    np.testing.assert_array_equal(segments.feature, feature_of_point)
    driveway = int(np.flatnonzero(rg.kind == MapFeatureKind.DRIVEWAY)[0])
    assert set(segments.type[segments.feature == driveway]) == {PolylineType.DRIVEWAY}
    lengths = np.diff(segments.offsets)
    assert lengths.min() >= 1 and lengths.max() <= 20
    # A segment that follows another continues its points without a break.
    for s in np.flatnonzero(segments.follows):
        step = segments.points[segments.offsets[s], :2] - segments.points[segments.offsets[s] - 1, :2]
        assert np.hypot(*step) <= 1.0 and lengths[s - 1] == 20
    # Features without points give no segment.
    no_points = Ragged(np.zeros(rg.num_features + 1, np.int64), np.zeros((0, 3)))
    assert segments_from_roadgraph(dataclasses.replace(rg, points=no_points)).num_segments == 0


@pytest.mark.parametrize("points, break_distance, interval", CONFIGS + [(5, 0.3, 2)])
def test_segments_cut_on_the_device_equal_the_numpy_cut(
    womd_sample, synthetic_samples, points, break_distance, interval
):
    """Batch.segments() (torch, over the batch's distinct maps) against segments_from_roadgraph
    per scene, field by field and bit for bit; rows of one scene share its map, and a scene
    whose features have no points gives no segment."""
    from kraken.data import Item, collate
    from kraken.data.polylines import SegmentConfig, segments_from_roadgraph
    from kraken.scene import Ragged

    last = synthetic_samples[-1]
    no_points = dataclasses.replace(
        last,
        roadgraph=dataclasses.replace(
            last.roadgraph, points=Ragged(np.zeros(last.roadgraph.num_features + 1, np.int64), np.zeros((0, 3)))
        ),
    )
    samples = [womd_sample, *synthetic_samples, no_points]
    rows = [samples[i] for i in (0, 1, 1, 2, 4, 3, 0, 5)]  # repeats share a map; row 6 repeats row 0
    config = SegmentConfig(points=points, break_distance=break_distance, point_interval=interval)
    batch = collate([Item(s) for s in rows], segments=config)
    cut = batch.segments()
    assert len(cut) == len(samples) and cut.map_of_row.tolist() == [0, 1, 1, 2, 3, 4, 0, 5]
    point_base = 0
    for d, sample in enumerate(samples[i] for i in (0, 1, 2, 4, 3, 5)):  # in order of first appearance
        want = segments_from_roadgraph(sample.roadgraph, config)
        a, b = int(cut.offsets[d]), int(cut.offsets[d + 1])
        assert b - a == want.num_segments, sample.scenario_id
        start = cut.start[a:b].numpy()
        np.testing.assert_array_equal(start - point_base, want.offsets[:-1], err_msg=sample.scenario_id)
        np.testing.assert_array_equal(cut.length[a:b].numpy(), np.diff(want.offsets))
        np.testing.assert_array_equal(cut.map[a:b].numpy(), d)
        p = slice(point_base, point_base + len(want.points))
        for name in ("points", "direction", "type", "feature"):
            np.testing.assert_array_equal(
                getattr(cut, name)[p].numpy(), getattr(want, name), err_msg=f"{sample.scenario_id} {name}"
            )
        ids = np.arange(a, b)
        np.testing.assert_array_equal(cut.previous[a:b].numpy(), np.where(want.follows, ids - 1, -1))
        follows_next = np.append(want.follows[1:], False)
        np.testing.assert_array_equal(cut.next[a:b].numpy(), np.where(follows_next, ids + 1, -1))
        point_base += len(want.points)
    assert point_base == len(cut.points)


# --- per-agent polylines -------------------------------------------------------------------


def reference_polylines(segments, current: np.ndarray, agent: int, k: int, offset=(30.0, 0.0)) -> dict:
    """One agent's k nearest segments in its frame, written out plainly in float64."""
    x, y, heading = (float(v) for v in current[agent, :3])
    c, s = np.cos(heading), np.sin(heading)
    ahead = np.array([x + offset[0] * c - offset[1] * s, y + offset[0] * s + offset[1] * c])
    bounds = list(zip(segments.offsets[:-1], segments.offsets[1:]))
    centers = np.array([segments.points[a:b, :2].astype(np.float64).mean(axis=0) for a, b in bounds])
    nearest = np.argsort(np.linalg.norm(centers - ahead, axis=1), kind="stable")[:k]
    n = int(np.diff(segments.offsets).max())
    out = {
        "points": np.zeros((k, n, 3)),
        "direction": np.zeros((k, n, 3)),
        "type": np.zeros((k, n), np.int8),
        "feature": np.full((k, n), -1, np.int32),
        "valid": np.zeros((k, n), bool),
        "mask": np.zeros(k, bool),
        "center": np.zeros((k, 3)),
        "segment_local": np.full(k, -1),
        "previous": np.full(k, -1),
        "next": np.full(k, -1),
    }
    slot = {int(seg): j for j, seg in enumerate(nearest)}
    for j, seg in enumerate(nearest):
        a, b = bounds[seg]
        p = segments.points[a:b].astype(np.float64)
        d = segments.direction[a:b].astype(np.float64)
        local = np.stack([c * (p[:, 0] - x) + s * (p[:, 1] - y), c * (p[:, 1] - y) - s * (p[:, 0] - x), p[:, 2]], 1)
        out["points"][j, : b - a] = local
        out["direction"][j, : b - a] = np.stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0], d[:, 2]], 1)
        out["type"][j, : b - a] = segments.type[a:b]
        out["feature"][j, : b - a] = segments.feature[a:b]
        out["valid"][j, : b - a] = True
        out["mask"][j] = True
        out["center"][j] = local.mean(axis=0)
        out["segment_local"][j] = seg
        if segments.follows[seg]:
            out["previous"][j] = slot.get(int(seg) - 1, -1)
        if seg + 1 < segments.num_segments and segments.follows[seg + 1]:
            out["next"][j] = slot.get(int(seg) + 1, -1)
    return out


def _check_against_reference(batch, lines, samples, k):
    from kraken.data.polylines import segments_from_roadgraph

    cut = batch.segments()
    offsets, map_of_row = cut.offsets.numpy(), cut.map_of_row.numpy()
    n = cut.points_per_segment
    for m, (row, agent) in enumerate(lines.agent.tolist()):
        segments = segments_from_roadgraph(samples[row].roadgraph)
        want = reference_polylines(segments, samples[row].current, agent, k)
        where = f"{samples[row].scenario_id} agent {agent}"
        w = want["points"].shape[1]
        np.testing.assert_array_equal(lines.mask[m].numpy(), want["mask"], err_msg=where)
        np.testing.assert_array_equal(lines.valid[m, :, :w].numpy(), want["valid"], err_msg=where)
        assert not lines.valid[m, :, w:].any()
        np.testing.assert_allclose(lines.points[m, :, :w].numpy(), want["points"], atol=2e-4, err_msg=where)
        np.testing.assert_allclose(lines.direction[m, :, :w].numpy(), want["direction"], atol=1e-5, err_msg=where)
        np.testing.assert_allclose(lines.center[m].numpy(), want["center"], atol=2e-4, err_msg=where)
        np.testing.assert_array_equal(lines.type[m, :, :w].numpy(), want["type"], err_msg=where)
        np.testing.assert_array_equal(lines.feature[m, :, :w].numpy(), want["feature"], err_msg=where)
        segment = np.where(want["mask"], want["segment_local"] + offsets[map_of_row[row]], -1)
        np.testing.assert_array_equal(lines.segment[m].numpy(), segment, err_msg=where)
        np.testing.assert_array_equal(lines.previous[m].numpy(), want["previous"], err_msg=where)
        np.testing.assert_array_equal(lines.next[m].numpy(), want["next"], err_msg=where)
        assert lines.points.shape[2] == n


def _batch(samples, **collate_args):
    from kraken.data import Item, collate
    from kraken.data.polylines import SegmentConfig

    return collate([Item(s) for s in samples], segments=SegmentConfig(), **collate_args)


@pytest.mark.parametrize("k", [768, 64])
def test_polylines_equal_the_numpy_reference_on_the_womd_record(womd_sample, k):
    batch = _batch([womd_sample])
    lines = batch.polylines(k=k, agents="all")
    assert lines.points.shape == (womd_sample.num_agents, k, 20, 3) and lines.mask.all()
    _check_against_reference(batch, lines, [womd_sample], k)


@pytest.mark.parametrize("k", [200, 16])
def test_polylines_equal_the_numpy_reference_on_synthetic_scenes(synthetic_samples, k):
    batch = _batch(synthetic_samples)
    lines = batch.polylines(k=k, agents="all")
    assert len(lines.agent) == sum(s.num_agents for s in synthetic_samples)
    if k == 200:  # the hand-built scene has fewer segments: padded, mask False
        assert not lines.mask[lines.agent[:, 0] == 3].all()
    _check_against_reference(batch, lines, synthetic_samples, k)


def test_polylines_equal_mtr_create_map_data_for_center_objects(womd_sample, mtr):
    import torch

    from kraken.data.polylines import SegmentConfig

    batch = _batch([womd_sample])
    lines = batch.polylines(k=768, agents="predict")
    assert batch.segments().offsets[-1] > 768  # MTR's top-k path: more segments than it keeps
    # MTR's center_objects: x, y, z, length, width, height, heading, vx, vy, valid. z = 0: a
    # Sample has no agent z, and ours leaves z in the scene frame.
    pose = batch.current[lines.agent[:, 0], lines.agent[:, 1]].numpy()
    center_objects = np.zeros((len(pose), 10), np.float32)
    center_objects[:, [0, 1, 6, 7, 8, 3, 4, 5]] = pose
    center_objects[:, 9] = 1
    config = types.SimpleNamespace(get=lambda key, default=None: default, NUM_OF_SRC_POLYLINES=768)
    this = types.SimpleNamespace(
        dataset_cfg=config, generate_batch_polylines_from_map=mtr.dataset.generate_batch_polylines_from_map
    )
    want, want_mask, want_center = mtr.dataset.create_map_data_for_center_objects(
        this, center_objects, {"all_polylines": mtr_all_polylines(womd_sample.roadgraph, mtr)}, (30.0, 0)
    )
    assert SegmentConfig() == SegmentConfig(points=20, break_distance=1.0, point_interval=1)
    np.testing.assert_array_equal(lines.valid.numpy(), want_mask.astype(bool))
    np.testing.assert_allclose(lines.features().numpy(), want, atol=2e-4)
    np.testing.assert_allclose(lines.center.numpy(), want_center, atol=2e-4)
    assert lines.features().dtype == torch.float32


def test_agents_choice(synthetic_samples):
    import torch

    from kraken.data import Item, collate
    from kraken.data.polylines import SegmentConfig

    batch = _batch(synthetic_samples)
    predict = batch.polylines(k=8, agents="predict")
    assert predict.agent.tolist() == torch.nonzero(batch.is_predict).tolist()
    only_first = torch.zeros_like(batch.agent_mask)
    only_first[:, 0] = True
    first = batch.polylines(k=8, agents=only_first)
    assert first.agent.tolist() == [[b, 0] for b in range(len(batch))]
    everyone = batch.polylines(k=8, agents="all")
    rows = {tuple(r) for r in everyone.agent.tolist()}
    j = everyone.agent.tolist().index([1, 0])
    assert torch.equal(first.points[1], everyone.points[j]) and len(rows) == int(batch.agent_mask.sum())
    # Agent mode: a scene's items share one Sample, cut once; "target" picks each row's agent.
    sample = synthetic_samples[0]
    targets = [int(t) for t in np.flatnonzero(sample.is_predict)]
    agent_batch = collate([Item(sample, t) for t in targets], segments=SegmentConfig())
    lines = agent_batch.polylines(k=8, agents="target")
    assert lines.agent.tolist() == [[i, t] for i, t in enumerate(targets)]
    none = batch.polylines(k=8, agents=torch.zeros_like(batch.agent_mask))
    assert none.points.shape == (0, 8, 20, 3) and none.features().shape == (0, 8, 20, 9)
    with pytest.raises(ValueError, match="agents should be"):
        batch.polylines(agents="everyone")
    with pytest.raises(ValueError, match="k should be"):
        batch.polylines(k=0)


def test_features_are_mtr_layout(synthetic_samples):
    lines = _batch(synthetic_samples[:1]).polylines(k=32, agents="all")
    f = lines.features()
    assert f.shape == (*lines.valid.shape, 9)
    assert (f[~lines.valid] == 0).all()
    np.testing.assert_array_equal(f[..., 6].numpy(), lines.type.float().numpy())
    # The previous point: a segment's first point its own, then the point before.
    first_xy = lines.points[..., 0, :2] * lines.valid[..., 0, None]
    np.testing.assert_array_equal(f[..., 0, 7:9].numpy(), first_xy.numpy())
    both = lines.valid[..., 1:]
    np.testing.assert_array_equal(f[..., 1:, 7:9][both].numpy(), lines.points[..., :-1, :2][both].numpy())


def test_batch_without_segments_or_rasters_says_so(synthetic_samples):
    from kraken.data import Item, collate
    from kraken.errors import UserError

    batch = collate([Item(s) for s in synthetic_samples[:2]])
    assert batch.map_points is None and batch.raster is None and batch.raster_map is None
    assert batch.raster_size == synthetic_samples[0].geometry.size
    with pytest.raises(UserError, match="no segments"):
        batch.polylines()
    with pytest.raises(UserError, match="no rasters"):
        batch.rasters()


def test_segments_travel_with_the_batch(synthetic_samples):
    import torch

    batch = _batch(synthetic_samples[:2])
    moved = batch.to("cpu")
    assert moved.map_points.map_features.device.type == "cpu"
    assert batch.nbytes > collate_nbytes_without_segments(synthetic_samples[:2])
    if torch.cuda.is_available():
        pinned = batch.pin_memory()
        assert pinned.map_points.point_step_cm.is_pinned()


def collate_nbytes_without_segments(samples) -> int:
    from kraken.data import Item, collate

    return collate([Item(s) for s in samples]).nbytes


@pytest.mark.skipif(
    not importlib.util.find_spec("torch") or not __import__("torch").cuda.is_available(), reason="no CUDA device"
)
def test_polylines_on_the_device_equal_the_cpu(synthetic_samples):
    import torch

    batch = _batch(synthetic_samples)
    on_cpu = batch.polylines(k=64, agents="all")
    on_gpu = batch.pin_memory().to("cuda", non_blocking=True).polylines(k=64, agents="all")
    assert on_gpu.points.device.type == "cuda" and on_gpu.mask.device.type == "cuda"
    for name in ("agent", "mask", "valid", "type", "feature", "segment", "previous", "next"):
        assert torch.equal(getattr(on_gpu, name).cpu(), getattr(on_cpu, name)), name
    for name in ("points", "direction", "center"):
        torch.testing.assert_close(getattr(on_gpu, name).cpu(), getattr(on_cpu, name), atol=1e-4, rtol=0)


# --- reading only what a view needs --------------------------------------------------------


def test_decode_members_leaves_out_what_contents_does_not_ask_for(samples):
    from kraken.errors import FormatError
    from kraken.format import decode_members, encode_members

    members = encode_members(samples[0])
    vectors = decode_members({**members, "raster.ktb": b"not a bundle"}, contents=("vectors",))
    assert vectors.meta["contents"] == ["vectors"] and vectors.roadgraph is not None
    assert vectors.raster_map is None and vectors.sparse_raster is None
    rasters = decode_members({**members, "map.ktb": b"not a bundle"}, contents=("rasters",), sparse=True)
    assert rasters.meta["contents"] == ["rasters"] and rasters.roadgraph is None and rasters.sparse_raster is not None
    assert samples[0].meta["contents"] == ["rasters", "vectors"]  # the input's meta is not changed
    with pytest.raises(FormatError, match="raster.ktb"):
        decode_members({**members, "raster.ktb": b"not a bundle"})
    only_vectors = decode_members(members, contents=("vectors",))
    with pytest.raises(FormatError, match="none of"):
        decode_members(encode_members(only_vectors), contents=("rasters",))


@pytest.mark.parametrize("contents", [("vectors",), ("rasters",), None])
def test_stream_and_zarr_read_only_the_contents_asked_for(tar_paths, shard_dir, contents):
    from kraken.data import ShardStream, ZarrScenes

    for ds in (
        ShardStream(tar_paths, contents=contents, shuffle_buffer=0),
        ZarrScenes(shard_dir / "manifest.json", contents=contents),
    ):
        sample = next(iter(ds)).sample if isinstance(ds, ShardStream) else ds[0].sample
        assert sample.meta["contents"] == list(contents or ("rasters", "vectors"))
        assert (sample.roadgraph is not None) == (contents != ("rasters",))
        assert (sample.sparse_raster is not None) == (contents != ("vectors",))
    with pytest.raises(ValueError, match="contents should be"):
        ShardStream(tar_paths, contents=("lanes",))


def test_a_loader_over_the_vector_view(tar_paths, samples):
    import functools

    from torch.utils.data import DataLoader

    from kraken.data import ShardStream, collate
    from kraken.data.polylines import SegmentConfig

    ds = ShardStream(tar_paths, view="scene", contents=("vectors",), shuffle_buffer=0)
    loader = DataLoader(
        ds, batch_size=4, num_workers=2, collate_fn=functools.partial(collate, segments=SegmentConfig())
    )
    seen = 0
    for batch in loader:
        assert batch.raster is None and batch.map_points is not None
        lines = batch.polylines(k=32)
        assert lines.points.shape[1:] == (32, 20, 3) and len(lines.agent) == int(batch.is_predict.sum())
        seen += len(batch)
    assert seen == len(samples)
    raster_only = ShardStream(tar_paths, contents=("rasters",), shuffle_buffer=0)
    with pytest.raises(ValueError, match="vector map"):
        collate([next(iter(raster_only))], segments=SegmentConfig())


@pytest.mark.parametrize("view", ["scene", "agent"])
def test_the_points_form_of_the_map_gives_the_same_batches(tar_paths, shard_dir, view):
    """vectors="points" (only the map's points, counts, kinds and types decoded) against the
    full RoadGraph: the same MapPoints, the same map points in the batch, the same segments,
    from the tars and from the Zarr stores."""
    import torch

    from kraken.data import ShardStream, ZarrScenes, collate
    from kraken.data.polylines import SegmentConfig
    from kraken.format.vector_map import MapPoints

    def batches(ds):
        items = list(ds) if isinstance(ds, ShardStream) else [ds[i] for i in range(len(ds))]
        return items, collate(items[:6], segments=SegmentConfig())

    for make in (
        lambda vectors: ShardStream(tar_paths, view=view, contents=("vectors",), vectors=vectors, shuffle_buffer=0),
        lambda vectors: ZarrScenes(shard_dir / "manifest.json", view=view, contents=("vectors",), vectors=vectors),
    ):
        full_items, full = batches(make("full"))
        point_items, points = batches(make("points"))
        for a, b in zip(full_items, point_items):
            assert b.sample.roadgraph is None and b.sample.signals is None
            want = MapPoints.from_roadgraph(a.sample.roadgraph)
            for name in ("point_step_cm", "point_jump_cm", "point_count", "kind", "type"):
                got = getattr(b.sample.map_points, name)
                assert got.dtype == getattr(want, name).dtype
                np.testing.assert_array_equal(got, getattr(want, name), err_msg=name)
        for name in ("point_step_cm", "point_jump_cm", "feature_points", "feature_type", "map_features", "map_of_row"):
            assert torch.equal(getattr(points.map_points, name), getattr(full.map_points, name)), name
        cut, want_cut = points.segments(), full.segments()
        for name in ("points", "direction", "type", "feature", "start", "length", "map", "previous", "next"):
            assert torch.equal(getattr(cut, name), getattr(want_cut, name)), name
    with pytest.raises(ValueError, match="vectors should be"):
        ShardStream(tar_paths, vectors="lanes")
