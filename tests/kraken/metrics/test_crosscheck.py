"""kraken.metrics.motion_metrics against the spec's test vectors and, in the ETL env, the official op.

The vectors are those of the official repo's unit tests (github.com/waymo-research/
waymo-open-dataset, waymo_open_dataset/metrics/ops/motion_metrics_ops_test.py) and extra
ones the op produced, on the tiny config. Tests marked `etl` run both implementations on
the same inputs and require every output cell to agree within 1e-6.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from kraken.metrics import CHALLENGE_CONFIG, MeasurementStep, MotionMetricsConfig, config_to_text, motion_metrics
from kraken.metrics.synthetic import perturbed_predictions, random_batch, stack_batch

TOL = 1e-6
TINY = MotionMetricsConfig(
    track_steps_per_second=10,
    prediction_steps_per_second=10,
    track_history_samples=0,
    track_future_samples=4,
    speed_scale_lower=1.0,
    speed_scale_upper=1.0,
    step_configurations=(MeasurementStep(3, 1.0, 2.0),),
    max_predictions=6,
)
VELOCITY_SCALED = MotionMetricsConfig(
    track_steps_per_second=10,
    prediction_steps_per_second=10,
    track_history_samples=0,
    track_future_samples=4,
    speed_lower_bound=1.0,
    speed_upper_bound=3.0,
    speed_scale_lower=0.5,
    speed_scale_upper=1.0,
    step_configurations=(MeasurementStep(3, 1.0, 2.0),),
    max_predictions=6,
)
ID1_FUTURE = [(4, 4), (6, 6), (8, 8), (10, 10)]
ID2_FUTURE = [(-2, 0), (-3, 0), (-4, 0), (-5, 0)]


def tiny_gt(v2=(-10.0, 0.0)):
    """The repo tests' scenario: two vehicles, 5 valid states, 1 x 1 boxes (ids 1, 2)."""
    gt = np.zeros((1, 2, 5, 7), np.float32)
    for t in range(5):
        gt[0, 0, t] = [2 + 2 * t, 2 + 2 * t, 1, 1, 0.78539816, 20, 20]
        gt[0, 1, t] = [-1 - t, 0, 1, 1, 3.14159, v2[0], v2[1]]
    return gt


def joint_inputs(modes, scores, indices=(0, 1), gt=None):
    """Op inputs for one joint group: `modes` is a list of (id1 points, id2 points) per mode."""
    traj = np.array([[m[0], m[1]] for m in modes], np.float32)[None, None]  # [1, 1, K, 2, 4, 2]
    if list(indices) == [1, 0]:
        traj = traj[:, :, :, ::-1]
    return dict(
        prediction_trajectory=traj,
        prediction_score=np.array([[scores]], np.float32),
        ground_truth_trajectory=tiny_gt() if gt is None else gt,
        ground_truth_is_valid=np.ones((1, 2, 5), bool),
        prediction_ground_truth_indices=np.array([[indices]], np.int64),
        prediction_ground_truth_indices_mask=np.ones((1, 1, 2), bool),
        object_type=np.array([[1, 1]], np.int64),
        object_id=np.array([[1, 2]], np.int64),
    )


def marginal_inputs(modes1, scores1, modes2, scores2):
    traj = np.array([[[m] for m in modes1], [[m] for m in modes2]], np.float32)[None]  # [1, 2, K, 1, 4, 2]
    return dict(
        prediction_trajectory=traj,
        prediction_score=np.array([[scores1, scores2]], np.float32),
        ground_truth_trajectory=tiny_gt(),
        ground_truth_is_valid=np.ones((1, 2, 5), bool),
        prediction_ground_truth_indices=np.array([[[0], [1]]], np.int64),
        prediction_ground_truth_indices_mask=np.ones((1, 2, 1), bool),
        object_type=np.array([[1, 1]], np.int64),
        object_id=np.array([[1, 2]], np.int64),
    )


def last(points, xy):
    return [*points[:-1], xy]


FAR = [(30, 30), (31, 31), (32, 32), (33, 33)]
MODE1 = ([(4, 0), (6, 0), (8, 0), (10, 0)], [(0, 2), (0, 3), (0, 4), (0, 5)])
MODE2 = ([(14, 0), (16, 0), (18, 0), (20, 0)], [(0, 22), (0, 23), (0, 24), (0, 25)])


def _min_ade_batch_of_two():
    a = joint_inputs([MODE1, MODE2], [0.5, 0.5])
    b = joint_inputs([(MODE1[0], [(0, 2), (0, 3), (0, 5), (0, 5)]), MODE2], [0.5, 0.5])
    return {k: np.concatenate([a[k], b[k]]) for k in a}


def _scaled(case: str, speed: float):
    gt = tiny_gt(v2=(speed, 0.0))
    id2 = last(ID2_FUTURE, (-5, 0.75)) if case == "lateral" else last(ID2_FUTURE, (-6.5, 0))
    return joint_inputs([(ID1_FUTURE, id2)], [0.5], gt=gt)


# (name, config, inputs, expected {output: value}); values from the official op's tests (module docstring).
SPEC_CASES = [
    (
        "NoMisses",
        TINY,
        joint_inputs([(ID1_FUTURE, ID2_FUTURE)], [0.5]),
        dict(min_ade=0, min_fde=0, miss_rate=0, mean_average_precision=1, overlap_rate=0),
    ),
    (
        "NoMisses2",
        TINY,
        joint_inputs([(ID1_FUTURE, ID2_FUTURE)], [0.5], indices=(1, 0)),
        dict(min_ade=0, min_fde=0, miss_rate=0, mean_average_precision=1),
    ),
    (
        "Lateral_2",
        TINY,
        joint_inputs([(ID1_FUTURE, [(x, 1.01) for x, _ in ID2_FUTURE])], [0.5]),
        dict(min_ade=0.505, min_fde=0.505, miss_rate=1, mean_average_precision=0),
    ),
    (
        "Lateral_1",
        TINY,
        joint_inputs([(last(ID1_FUTURE, (9.292, 10.708)), ID2_FUTURE)], [0.5]),
        dict(min_ade=0.12516, min_fde=0.50063, miss_rate=1, mean_average_precision=0),
    ),
    (
        "NoMissLateral_2",
        TINY,
        joint_inputs([(last(ID1_FUTURE, (9.294, 10.706)), ID2_FUTURE), (ID1_FUTURE, ID2_FUTURE)], [0.8, 0.5]),
        dict(min_ade=0, min_fde=0, miss_rate=0, mean_average_precision=1),
    ),
    (
        "Longitudinal_2",
        TINY,
        joint_inputs([(ID1_FUTURE, last(ID2_FUTURE, (-7.01, 0)))], [0.5]),
        dict(min_ade=0.25125, min_fde=1.005, miss_rate=1, mean_average_precision=0),
    ),
    (
        "Longitudinal_1",
        TINY,
        joint_inputs([(last(ID1_FUTURE, (11.415, 11.415)), ID2_FUTURE)], [0.5]),
        dict(min_ade=0.25014, min_fde=1.00056, miss_rate=1, mean_average_precision=0),
    ),
    (
        "NoMissLongitudinal_1",
        TINY,
        joint_inputs([(last(ID1_FUTURE, (11.414, 11.414)), ID2_FUTURE)], [0.5]),
        dict(min_ade=0.24996, min_fde=0.99985, miss_rate=0, mean_average_precision=1),
    ),
    *[
        (
            f"VelocityScaling_{case}_{speed}",
            VELOCITY_SCALED,
            _scaled(case, speed),
            dict(miss_rate=float(speed < 2), mean_average_precision=float(speed > 2)),
        )
        for case in ("lateral", "longitudinal")
        for speed in (10.0, 2.001, 0.0, 1.999)
    ],
    (
        "TwoJointPredictionsNoMiss",
        TINY,
        joint_inputs([(ID1_FUTURE, last(ID2_FUTURE, (-7.01, 0))), (ID1_FUTURE, ID2_FUTURE)], [0.8, 0.5]),
        dict(miss_rate=0, mean_average_precision=0.5),
    ),
    (
        "TwoJointPredictionsMiss",
        TINY,
        joint_inputs(
            [(ID1_FUTURE, last(ID2_FUTURE, (-7.01, 0))), (last(ID1_FUTURE, (14, 14)), ID2_FUTURE)], [0.8, 0.5]
        ),
        dict(miss_rate=1, mean_average_precision=0, min_ade=0.25125, min_fde=1.005),
    ),
    (
        "ComputeMinADE",
        TINY,
        joint_inputs([MODE1, MODE2], [0.5, 0.5]),
        dict(min_ade=5.97487, min_fde=8.53553, miss_rate=1, mean_average_precision=0, overlap_rate=0),
    ),
    ("ComputeMinADE_batch2", TINY, _min_ade_batch_of_two(), dict(min_ade=6.021516, min_fde=8.53553)),
    (
        "Overlap_along_id2_path",
        TINY,
        joint_inputs([(ID2_FUTURE, ID2_FUTURE)], [0.5]),
        dict(overlap_rate=1, min_ade=6.30971, min_fde=9.01388, miss_rate=1),
    ),
    (
        "Overlap_partial_first_step",
        TINY,
        joint_inputs([([(-1.5, 0), *ID1_FUTURE[1:]], ID2_FUTURE)], [0.5]),
        dict(overlap_rate=1),
    ),
    (
        "NoOverlap_near_miss",
        TINY,
        joint_inputs([([(-2, 1.1), (-2, 1.2), *ID1_FUTURE[2:]], ID2_FUTURE)], [0.5]),
        dict(overlap_rate=0),
    ),
    (
        "Overlap_unchosen_mode",
        TINY,
        joint_inputs([(ID1_FUTURE, ID2_FUTURE), (ID2_FUTURE, ID2_FUTURE)], [0.9, 0.1]),
        dict(overlap_rate=0),
    ),
    (
        "Overlap_chosen_mode",
        TINY,
        joint_inputs([(ID1_FUTURE, ID2_FUTURE), (ID2_FUTURE, ID2_FUTURE)], [0.1, 0.9]),
        dict(overlap_rate=1, mean_average_precision=0.5),
    ),
    (
        "Marginal_duplicate_match",
        TINY,
        marginal_inputs([ID1_FUTURE, ID1_FUTURE], [0.9, 0.8], [ID2_FUTURE, FAR], [0.7, 0.6]),
        dict(mean_average_precision=0.83333, soft_mean_average_precision=1.0),
    ),
    (
        "Marginal_duplicate_last",
        TINY,
        marginal_inputs([last(ID1_FUTURE, (10, 9)), ID1_FUTURE], [0.9, 0.2], [FAR, ID2_FUTURE], [0.7, 0.6]),
        dict(mean_average_precision=0.83333, soft_mean_average_precision=0.83333),
    ),
]


@pytest.mark.parametrize("name,config,inputs,expected", SPEC_CASES, ids=[c[0] for c in SPEC_CASES])
def test_spec_vectors(name, config, inputs, expected):
    result = motion_metrics(config=config, **inputs)
    for output, value in expected.items():
        # Cell 0 is TYPE_VEHICLE at the one measurement step; the spec values have 5 digits.
        assert getattr(result, output)[0] == pytest.approx(value, abs=2e-5), output
    assert result.valid.tolist() == [True, False, False]
    for output in result.ALL_OUTPUTS:
        assert getattr(result, output)[1:].tolist() == [-1.0, -1.0]


# --- the official op (ETL environment only) -------------------------------------------------


@pytest.fixture(scope="module")
def official():
    """Calls py_metrics_ops.motion_metrics with a MotionMetricsConfig; returns the 5 outputs."""
    os.environ["CUDA_VISIBLE_DEVICES"] = ""  # TensorFlow must not map a GPU (see the Makefile)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from google.protobuf import text_format
    from waymo_open_dataset.metrics.ops import py_metrics_ops
    from waymo_open_dataset.protos import motion_metrics_pb2

    def run(config: MotionMetricsConfig, inputs: dict) -> list[np.ndarray]:
        proto = text_format.Parse(config_to_text(config), motion_metrics_pb2.MotionMetricsConfig())
        out = py_metrics_ops.motion_metrics(config=proto.SerializeToString(), **inputs)
        return [np.asarray(o) for o in out]

    return run


def assert_same(official_out: list[np.ndarray], ours, what: str) -> float:
    worst = 0.0
    for name, ref, mine in zip(ours.OP_OUTPUTS, official_out, ours):
        assert ref.shape == mine.shape and mine.dtype == np.float32, (what, name)
        diff = float(np.max(np.abs(ref - mine)))
        assert diff <= TOL, f"{what}: {name} differs by {diff}: official {ref}, ours {mine}"
        worst = max(worst, diff)
    return worst


@pytest.mark.etl
@pytest.mark.parametrize("name,config,inputs,expected", SPEC_CASES, ids=[c[0] for c in SPEC_CASES])
def test_official_op_on_spec_vectors(official, name, config, inputs, expected):
    assert_same(official(config, inputs), motion_metrics(config=config, **inputs), name)


@pytest.mark.etl
@pytest.mark.parametrize("joint", [False, True], ids=["marginal", "joint"])
@pytest.mark.parametrize("num_modes", [1, 2, 3, 6, 8])
def test_official_op_on_random_batches(official, joint, num_modes):
    for seed in range(6):
        rng = np.random.default_rng([num_modes, int(joint), seed])
        inputs = random_batch(
            rng,
            batch_size=int(rng.integers(1, 8)),
            num_agents=int(rng.integers(2, 14)),
            num_modes=num_modes,
            joint=joint,
            invalid_p=float(rng.choice([0.0, 0.1, 0.4])),
        )
        assert_same(official(CHALLENGE_CONFIG, inputs), motion_metrics(**inputs), f"seed {seed}")


@pytest.mark.etl
def test_official_op_on_quirks(official):
    """Inputs the op accepts without aborting: an index at an agent with no valid step (it
    falls back to track 0), one object twice in a joint group, negative and zero-sum scores,
    and batch entries sharing a scenario id (merged into one scenario)."""
    rng = np.random.default_rng(7)
    for seed in range(8):
        inputs = random_batch(rng, batch_size=3, num_agents=6, num_modes=6, joint=seed % 2 == 1)
        inputs["ground_truth_is_valid"][0, 5] = False
        inputs["ground_truth_trajectory"][0, 5] = -1
        used = np.flatnonzero(inputs["prediction_ground_truth_indices_mask"][0].any(-1))
        inputs["prediction_ground_truth_indices"][0, used[0], 0] = 5
        inputs["prediction_ground_truth_indices_mask"][0, used[0], 0] = True
        assert_same(official(CHALLENGE_CONFIG, inputs), motion_metrics(**inputs), f"lost agent, seed {seed}")
    inputs = random_batch(rng, batch_size=2, num_agents=6, num_modes=6, joint=True)
    inputs["prediction_ground_truth_indices_mask"][:] = True
    inputs["prediction_ground_truth_indices"][0, 0] = [1, 1]
    inputs["ground_truth_is_valid"][0, 1] = True
    assert_same(official(CHALLENGE_CONFIG, inputs), motion_metrics(**inputs), "duplicate object")
    inputs = random_batch(rng, batch_size=4, num_agents=6, num_modes=6)
    inputs["prediction_score"][0] = 0.0
    inputs["prediction_score"][1, :, ::2] = -0.1
    assert_same(official(CHALLENGE_CONFIG, inputs), motion_metrics(**inputs), "zero and negative scores")
    inputs = random_batch(rng, batch_size=4, num_agents=6, num_modes=6)
    inputs["scenario_id"] = np.array([b"a", b"b", b"a", b"c"])
    assert_same(official(CHALLENGE_CONFIG, inputs), motion_metrics(**inputs), "shared scenario ids")


@pytest.mark.etl
def test_official_op_on_real_scenario(official, womd_fixture_path):
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    scenes = [scene_from_scenario_bytes(r.data) for r in read_records(str(womd_fixture_path))]
    assert scenes and len(scenes[0].tracks_to_predict) > 0
    for seed in range(4):
        rng = np.random.default_rng(seed)
        batch = stack_batch([perturbed_predictions(s, rng, num_modes=6) for s in scenes])
        result = motion_metrics(**batch)
        assert result.valid.any()
        assert_same(official(CHALLENGE_CONFIG, batch), result, f"fixture, seed {seed}")
    # Joint form on the same scenario: the first two tracks_to_predict as one pair.
    scene = scenes[0]
    marginal = perturbed_predictions(scene, np.random.default_rng(9), num_modes=6)
    joint = dict(marginal)
    joint["prediction_trajectory"] = marginal["prediction_trajectory"][:2, :, 0].transpose(1, 0, 2, 3)[None]
    joint["prediction_score"] = marginal["prediction_score"][:1]
    joint["prediction_ground_truth_indices"] = marginal["prediction_ground_truth_indices"][:2, 0][None]
    joint["prediction_ground_truth_indices_mask"] = marginal["prediction_ground_truth_indices_mask"][:2, 0][None]
    joint = {k: v[None] for k, v in joint.items()}  # add the batch axis
    assert joint["prediction_trajectory"].shape == (1, 1, 6, 2, 16, 2)
    assert_same(official(CHALLENGE_CONFIG, joint), motion_metrics(**joint), "fixture, joint")
