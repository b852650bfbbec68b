"""MotionChallengeSubmission protos: build from prediction files, pack as tar.gz, read back, validate.

As the challenge submission proto asks (github.com/waymo-research/waymo-open-dataset:
waymo_open_dataset/protos/motion_submission.proto; docs/METRICS.md): each trajectory holds
exactly 16 points, the scene steps 15, 20, ..., 90 (0.5 s ... 8 s at 2 Hz), in the global frame; object ids are track ids;
at most 6 trajectories per object (motion) or joint modes per scenario (interaction, exactly
2 agents each, the objects_of_interest pair); confidences are not normalised per scene. Every
metadata field the proto marks required is set (num_model_parameters from the prediction
file's meta.model.num_parameters, as "200K" style strings).

The official protos (waymo_open_dataset.protos.motion_submission_pb2) exist only in the ETL
environment; they are imported inside the functions that need them.
"""

from __future__ import annotations

import dataclasses
import io
import os
import tarfile

import numpy as np

from kraken.errors import UserError
from kraken.scene.timeline import FUTURE_STEPS

__all__ = [
    "KINDS",
    "MAX_TRAJECTORIES",
    "SubmissionMetadata",
    "format_num_parameters",
    "expected_objects",
    "select_rows",
    "build_submission",
    "write_submission",
    "read_submission",
    "validate_submission",
    "submission_protos",
]

KINDS = ("motion", "interaction")
MAX_TRAJECTORIES = 6
_NUM_POINTS = 16
_RATIO = 5  # 10 Hz track steps per 2 Hz prediction step


def submission_protos():
    try:
        from waymo_open_dataset.protos import motion_submission_pb2
    except ImportError as err:
        raise NotImplementedError(
            f"the official Waymo protos are not importable here ({err}); run this in the ETL environment "
            "(.venv-etl/bin/python -m kraken ...)"
        ) from None
    return motion_submission_pb2


@dataclasses.dataclass(frozen=True)
class SubmissionMetadata:
    """The MotionChallengeSubmission header fields (required ones have no default)."""

    account_name: str
    unique_method_name: str
    authors: tuple[str, ...]
    affiliation: str
    num_model_parameters: str
    description: str = ""
    method_link: str = ""
    uses_lidar_data: bool = False
    uses_camera_data: bool = False
    uses_public_model_pretraining: bool = False
    public_model_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "authors", tuple(self.authors))
        object.__setattr__(self, "public_model_names", tuple(self.public_model_names))
        missing = [
            n
            for n in ("account_name", "unique_method_name", "affiliation", "num_model_parameters")
            if not str(getattr(self, n)).strip()
        ]
        if not self.authors or not all(a.strip() for a in self.authors):
            missing.append("authors")
        if missing:
            raise UserError(f"submission metadata: required fields are empty: {', '.join(missing)}")
        if self.uses_public_model_pretraining and not self.public_model_names:
            raise UserError("submission metadata: uses_public_model_pretraining needs public_model_names")


def format_num_parameters(n: int) -> str:
    """The challenge's parameter-count string: 950 -> "950", 200_000 -> "200K", 1_234_567 -> "1.23M"."""
    n = int(n)
    if n < 0:
        raise ValueError(f"num_parameters should be >= 0, got {n}")
    for div, suffix in ((10**12, "T"), (10**9, "B"), (10**6, "M"), (10**3, "K")):
        if n >= div:
            return f"{n / div:.3g}{suffix}"
    return str(n)


def expected_objects(ground_truth: dict, kind: str) -> dict[str, tuple[int, ...]]:
    """What the challenge wants per scenario: tracks_to_predict ids (motion) or the pair (interaction)."""
    if kind not in KINDS:
        raise ValueError(f"kind should be one of {KINDS}, got {kind!r}")
    out = {}
    for sid, gt in ground_truth.items():
        ids = gt.tracks_to_predict if kind == "motion" else gt.objects_of_interest
        out[sid] = tuple(sorted(int(v) for v in ids))
    return out


def select_rows(
    predictions,
    expected: dict[str, tuple[int, ...]],
    kind: str,
    select: bool = False,
    allow_missing_scenarios: bool = False,
) -> np.ndarray:
    """Rows of `predictions` that the submission holds; refuses a mismatch with the challenge's agents.

    Args:
      select: drop predicted agents the challenge does not ask for instead of refusing.
      allow_missing_scenarios: accept scenarios of the data that have no predictions.

    Raises:
      ValueError: naming the first scenarios whose predicted agents are not exactly the
        tracks_to_predict (motion) or the interacting pair (interaction).
    """
    want = "tracks_to_predict" if kind == "motion" else "objects_of_interest pair"
    problems, keep = [], []
    predicted = set(predictions.scenario_ids[i] for i in np.unique(predictions.scenario_index))
    for s, sid in enumerate(predictions.scenario_ids):
        rows = np.flatnonzero(predictions.scenario_index == s)
        if len(rows) == 0:
            continue
        if sid not in expected:
            problems.append(f"{sid}: not in --data")
            continue
        ids = [int(v) for v in predictions.object_id[rows]]
        exp = set(expected[sid])
        if kind == "interaction" and len(exp) != 2:
            problems.append(f"{sid}: objects_of_interest should be 2 agents, the data has {sorted(exp)}")
            continue
        missing, extra = sorted(exp - set(ids)), sorted(set(ids) - exp)
        if len(set(ids)) != len(ids):
            problems.append(f"{sid}: agents predicted twice")
        if missing or (extra and not select):
            problems.append(
                f"{sid}: predicted {sorted(ids)}, {want} {sorted(exp)}"
                + (f" (missing {missing})" if missing else "")
                + (f" (extra {extra})" if extra else "")
            )
        keep.extend(r for r, i in zip(rows, ids) if i in exp)
    unpredicted = sorted(set(expected) - predicted)
    if unpredicted and not allow_missing_scenarios:
        problems.append(
            f"{len(unpredicted)} scenarios of --data have no predictions (first: {unpredicted[:3]}); "
            "pass --allow-missing-scenarios to submit anyway"
        )
    if problems:
        more = f" ... and {len(problems) - 5} more" if len(problems) > 5 else ""
        hint = " (pass --select to drop extra agents)" if any("extra" in p for p in problems) else ""
        raise UserError(f"predictions do not cover exactly the {want}{hint}: " + "; ".join(problems[:5]) + more)
    return np.array(sorted(keep), np.int64)


def _points(traj: np.ndarray) -> np.ndarray:
    """(..., 80, 2) every track step after the current one -> (..., 16, 2) steps 15, 20, ..., 90."""
    if traj.shape[-2] == _NUM_POINTS:
        return traj
    if traj.shape[-2] != FUTURE_STEPS:
        raise ValueError(f"trajectories should have {FUTURE_STEPS} (10 Hz) or 16 (2 Hz) points, got {traj.shape[-2]}")
    return traj[..., _RATIO - 1 :: _RATIO, :]


def _set_trajectory(msg, xy: np.ndarray) -> None:
    msg.center_x.extend(xy[:, 0].astype(np.float32).tolist())
    msg.center_y.extend(xy[:, 1].astype(np.float32).tolist())


def build_submission(
    predictions,
    kind: str,
    metadata: SubmissionMetadata,
    scenarios_per_shard: int = 2000,
    trajectory=None,
    probability=None,
    rows=None,
):
    """MotionChallengeSubmission protos, one per shard of scenarios.

    Args:
      predictions: for "motion" a kraken.format.predictions.Predictions (trajectory and
        probability may be replaced, e.g. after GMP; rows: the agents to submit, from
        select_rows); for "interaction" a kraken.metrics.joint.JointPredictions.
      scenarios_per_shard: scenario predictions per proto.

    Returns:
      list of motion_submission_pb2.MotionChallengeSubmission.
    """
    pb = submission_protos()
    if kind not in KINDS:
        raise ValueError(f"kind should be one of {KINDS}, got {kind!r}")
    scenarios = []
    if kind == "motion":
        traj = predictions.trajectory if trajectory is None else trajectory
        prob = predictions.probability if probability is None else probability
        rows = np.arange(predictions.num_agents) if rows is None else np.asarray(rows)
        pts = (
            _points(np.asarray(traj, np.float64)[rows])
            + predictions.origin[predictions.scenario_index[rows]][:, None, None]
        )
        by_scenario: dict[int, list[int]] = {}
        for n, r in enumerate(rows):
            by_scenario.setdefault(int(predictions.scenario_index[r]), []).append(n)
        for s in sorted(by_scenario):
            sp = pb.ChallengeScenarioPredictions(scenario_id=predictions.scenario_ids[s])
            for n in by_scenario[s]:
                r = rows[n]
                obj = sp.single_predictions.predictions.add(object_id=int(predictions.object_id[r]))
                order = np.argsort(-np.asarray(prob[r], np.float64), kind="stable")[:MAX_TRAJECTORIES]
                for k in order:
                    st = obj.trajectories.add(confidence=float(prob[r][k]))
                    _set_trajectory(st.trajectory, pts[n, k])
            scenarios.append(sp)
    else:
        jp = predictions
        pts = _points(np.asarray(jp.trajectory, np.float64))  # [Q, J, 2, 16, 2]
        for q in np.argsort(jp.scenario_index, kind="stable"):
            origin = jp.origin[jp.scenario_index[q]]
            sp = pb.ChallengeScenarioPredictions(scenario_id=jp.scenario_ids[jp.scenario_index[q]])
            order = np.argsort(-jp.probability[q].astype(np.float64), kind="stable")[:MAX_TRAJECTORIES]
            for j in order:
                sj = sp.joint_prediction.joint_trajectories.add(confidence=float(jp.probability[q, j]))
                for a in range(2):
                    ot = sj.trajectories.add(object_id=int(jp.object_id[q, a]))
                    _set_trajectory(ot.trajectory, pts[q, j, a] + origin)
            scenarios.append(sp)
    shards = []
    for lo in range(0, max(len(scenarios), 1), scenarios_per_shard):
        sub = pb.MotionChallengeSubmission(
            account_name=metadata.account_name,
            unique_method_name=metadata.unique_method_name,
            authors=list(metadata.authors),
            affiliation=metadata.affiliation,
            description=metadata.description,
            method_link=metadata.method_link,
            submission_type=(
                pb.MotionChallengeSubmission.MOTION_PREDICTION
                if kind == "motion"
                else pb.MotionChallengeSubmission.INTERACTION_PREDICTION
            ),
            uses_lidar_data=metadata.uses_lidar_data,
            uses_camera_data=metadata.uses_camera_data,
            uses_public_model_pretraining=metadata.uses_public_model_pretraining,
            public_model_names=list(metadata.public_model_names),
            num_model_parameters=metadata.num_model_parameters,
        )
        sub.scenario_predictions.extend(scenarios[lo : lo + scenarios_per_shard])
        shards.append(sub)
    return shards


def _member_name(kind: str, i: int, n: int) -> str:
    return f"{kind}_submission.binproto-{i:05d}-of-{n:05d}"


def write_submission(path: str, shards) -> list[str]:
    """Packs serialized shards as a tar.gz (written to a temporary name, then renamed); returns the member names."""
    kind = "motion"
    if shards and shards[0].submission_type == 2:
        kind = "interaction"
    names = [_member_name(kind, i, len(shards)) for i in range(len(shards))]
    tmp = f"{path}.tmp-{os.getpid()}"
    with tarfile.open(tmp, "w:gz") as tar:
        for name, shard in zip(names, shards):
            data = shard.SerializeToString()
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mode = 0o644
            tar.addfile(info, io.BytesIO(data))
    os.replace(tmp, path)
    return names


def read_submission(path: str):
    """The MotionChallengeSubmission protos of a tar.gz written by write_submission (member order)."""
    pb = submission_protos()
    out = []
    with tarfile.open(path, "r:gz") as tar:
        for member in sorted((m for m in tar.getmembers() if m.isfile()), key=lambda m: m.name):
            msg = pb.MotionChallengeSubmission()
            msg.ParseFromString(tar.extractfile(member).read())
            out.append(msg)
    if not out:
        raise ValueError(f"{path}: no submission protos inside")
    return out


def validate_submission(
    shards, kind: str, expected: dict[str, tuple[int, ...]] | None = None, allow_missing_scenarios: bool = False
) -> dict:
    """Checks parsed shards against the challenge's rules (and, given `expected`, the data's agents).

    Returns:
      {"shards", "scenarios", "objects", "trajectories", "submission_type", "num_model_parameters"}.

    Raises:
      ValueError: listing the first problems found.
    """
    pb = submission_protos()
    want_type = (
        pb.MotionChallengeSubmission.MOTION_PREDICTION
        if kind == "motion"
        else pb.MotionChallengeSubmission.INTERACTION_PREDICTION
    )
    problems: list[str] = []
    seen: set[str] = set()
    objects = trajectories = 0
    head = None
    for n, sub in enumerate(shards):
        meta = (
            sub.account_name,
            sub.unique_method_name,
            tuple(sub.authors),
            sub.affiliation,
            sub.num_model_parameters,
            sub.submission_type,
        )
        if head is None:
            head = meta
        elif meta != head:
            problems.append(f"shard {n}: metadata differs from shard 0")
        for field in ("account_name", "unique_method_name", "affiliation", "num_model_parameters"):
            if not getattr(sub, field):
                problems.append(f"shard {n}: {field} is empty")
        if not sub.authors:
            problems.append(f"shard {n}: authors is empty")
        for field in ("uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining"):
            if not sub.HasField(field):
                problems.append(f"shard {n}: {field} is not set")
        if sub.submission_type != want_type:
            problems.append(f"shard {n}: submission_type {sub.submission_type}, expected {want_type} ({kind})")
        for sp in sub.scenario_predictions:
            sid = sp.scenario_id
            if sid in seen:
                problems.append(f"{sid}: in the submission twice")
            seen.add(sid)
            which = sp.WhichOneof("prediction_set")
            ids: list[int] = []
            if kind == "motion":
                if which != "single_predictions":
                    problems.append(f"{sid}: prediction_set is {which}, expected single_predictions")
                    continue
                for obj in sp.single_predictions.predictions:
                    ids.append(obj.object_id)
                    objects += 1
                    if not 1 <= len(obj.trajectories) <= MAX_TRAJECTORIES:
                        problems.append(f"{sid}/{obj.object_id}: {len(obj.trajectories)} trajectories")
                    for st in obj.trajectories:
                        trajectories += 1
                        _check_points(st.trajectory, f"{sid}/{obj.object_id}", problems)
            else:
                if which != "joint_prediction":
                    problems.append(f"{sid}: prediction_set is {which}, expected joint_prediction")
                    continue
                modes = sp.joint_prediction.joint_trajectories
                objects += 1
                if not 1 <= len(modes) <= MAX_TRAJECTORIES:
                    problems.append(f"{sid}: {len(modes)} joint modes")
                pairs = set()
                for sj in modes:
                    trajectories += 1
                    if len(sj.trajectories) != 2:
                        problems.append(f"{sid}: a joint mode with {len(sj.trajectories)} agents, not 2")
                    pair = tuple(sorted(t.object_id for t in sj.trajectories))
                    pairs.add(pair)
                    if len(set(pair)) != len(pair):
                        problems.append(f"{sid}: a joint mode names one agent twice")
                    for ot in sj.trajectories:
                        _check_points(ot.trajectory, f"{sid}/{ot.object_id}", problems)
                if len(pairs) > 1:
                    problems.append(f"{sid}: joint modes cover different pairs {sorted(pairs)}")
                ids = list(next(iter(pairs))) if pairs else []
            if len(set(ids)) != len(ids):
                problems.append(f"{sid}: an object predicted twice")
            if expected is not None:
                if sid not in expected:
                    problems.append(f"{sid}: not a scenario of the data")
                elif tuple(sorted(ids)) != tuple(expected[sid]):
                    problems.append(f"{sid}: objects {sorted(ids)}, expected {list(expected[sid])}")
    if expected is not None and not allow_missing_scenarios:
        missing = sorted(set(expected) - seen)
        if missing:
            problems.append(f"{len(missing)} scenarios missing (first: {missing[:3]})")
    if problems:
        more = f" ... and {len(problems) - 8} more" if len(problems) > 8 else ""
        raise ValueError("invalid submission: " + "; ".join(problems[:8]) + more)
    return {
        "shards": len(shards),
        "scenarios": len(seen),
        "objects": objects,
        "trajectories": trajectories,
        "submission_type": kind,
        "num_model_parameters": head[4] if head else "",
    }


def _check_points(traj, where: str, problems: list[str]) -> None:
    if len(traj.center_x) != _NUM_POINTS or len(traj.center_y) != _NUM_POINTS:
        problems.append(f"{where}: {len(traj.center_x)}/{len(traj.center_y)} points, not {_NUM_POINTS}")
    elif not (np.all(np.isfinite(traj.center_x)) and np.all(np.isfinite(traj.center_y))):
        problems.append(f"{where}: non-finite points")
