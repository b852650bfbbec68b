"""`kraken submit`: a Waymo challenge submission (MotionChallengeSubmission protos, tar.gz) from predictions.

Examples (in the ETL environment, which has the official protos):
  kraken submit --predictions test.ktb --data womd/testing --kind motion --out kraken.tar.gz \
      --account-name me@example.com --method-name Kraken-NMS --authors "A. B" "C. D" \
      --affiliation "Lab" --gmp gmp.json
  kraken submit --predictions test_interactive.ktb --data womd/testing_interactive --kind interaction \
      --out kraken-joint.tar.gz --account-name ... --method-name ... --authors ... --affiliation ...

--data gives the test scenarios (their tracks_to_predict / objects_of_interest, and current
state for GMP and the joint collision boxes). Predictions that do not cover exactly the
agents the challenge asks for are refused (--select drops extra agents). The file is read
back and validated with the official protos before the command reports success.
"""

from __future__ import annotations

from kraken.errors import UserError

__all__ = ["add_parser", "run"]


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "submit", help="write a Waymo challenge submission (tar.gz)", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--predictions", required=True, metavar="FILE.ktb", help="prediction file (kraken predict)")
    parser.add_argument(
        "--data",
        required=True,
        nargs="+",
        metavar="DATA",
        help="the scenarios: TFRecord files/globs, *.zarr shards, or folders of them",
    )
    parser.add_argument("--kind", required=True, choices=("motion", "interaction"), help="which challenge")
    parser.add_argument("--out", required=True, metavar="FILE.tar.gz")
    parser.add_argument("--account-name", required=True, help="the registered email")
    parser.add_argument("--method-name", required=True, help="unique_method_name")
    parser.add_argument("--authors", required=True, nargs="+")
    parser.add_argument("--affiliation", required=True)
    parser.add_argument("--description", default="")
    parser.add_argument("--method-link", default="")
    parser.add_argument("--uses-lidar-data", action="store_true")
    parser.add_argument("--uses-camera-data", action="store_true")
    parser.add_argument("--uses-public-model-pretraining", action="store_true")
    parser.add_argument("--public-model-names", nargs="*", default=[])
    parser.add_argument(
        "--num-model-parameters",
        metavar="N",
        help="override meta.model.num_parameters of the prediction file (e.g. 23.4M)",
    )
    parser.add_argument(
        "--gmp",
        metavar="GMP.json",
        help="apply Greedy Mode Processing first (motion), 'default' for the built-in settings",
    )
    parser.add_argument("--joint-config", metavar="JOINT.json", help="JointConfig as JSON (interaction)")
    parser.add_argument("--select", action="store_true", help="drop predicted agents the challenge does not ask for")
    parser.add_argument(
        "--allow-missing-scenarios",
        action="store_true",
        help="accept scenarios of --data without predictions (not a valid full submission)",
    )
    parser.add_argument("--scenarios-per-shard", type=int, default=2000, metavar="N")
    parser.set_defaults(run=run)


def run(args) -> int:
    from kraken import submission
    from kraken.cli.scoring_files import load_gmp_config, load_ground_truth, load_joint_config
    from kraken.format.predictions import read_predictions
    from kraken.metrics.eval import apply_gmp
    from kraken.metrics.gmp import GmpConfig
    from kraken.metrics.joint import JointConfig, joint_predictions
    from kraken.submission.challenge import submission_protos

    submission_protos()  # fail early, before any work, outside the ETL environment
    predictions = read_predictions(args.predictions)
    num = args.num_model_parameters
    if num is None:
        n = predictions.model.get("num_parameters")
        if n is None:
            raise UserError(f"{args.predictions}: meta.model.num_parameters is missing; pass --num-model-parameters")
        num = submission.format_num_parameters(int(n))
    metadata = submission.SubmissionMetadata(
        account_name=args.account_name,
        unique_method_name=args.method_name,
        authors=tuple(args.authors),
        affiliation=args.affiliation,
        num_model_parameters=num,
        description=args.description,
        method_link=args.method_link,
        uses_lidar_data=args.uses_lidar_data,
        uses_camera_data=args.uses_camera_data,
        uses_public_model_pretraining=args.uses_public_model_pretraining,
        public_model_names=tuple(args.public_model_names),
    )
    ground_truth = load_ground_truth(args.data)
    expected = submission.expected_objects(ground_truth, args.kind)
    rows = submission.select_rows(
        predictions, expected, args.kind, select=args.select, allow_missing_scenarios=args.allow_missing_scenarios
    )
    if args.kind == "motion":
        traj = prob = None
        if args.gmp:
            gmp = GmpConfig() if args.gmp == "default" else load_gmp_config(args.gmp)
            traj, prob, _ = apply_gmp(predictions, ground_truth, gmp)
        shards = submission.build_submission(
            predictions, "motion", metadata, args.scenarios_per_shard, traj, prob, rows
        )
    else:
        joint = load_joint_config(args.joint_config) if args.joint_config else JointConfig()
        jp = joint_predictions(predictions, ground_truth, joint, require_pair=True)
        shards = submission.build_submission(jp, "interaction", metadata, args.scenarios_per_shard)
    names = submission.write_submission(args.out, shards)
    summary = submission.validate_submission(
        submission.read_submission(args.out), args.kind, expected, allow_missing_scenarios=args.allow_missing_scenarios
    )
    print(
        f"wrote {args.out}: {len(names)} shards, {summary['scenarios']} scenarios, {summary['objects']} "
        f"{'objects' if args.kind == 'motion' else 'pairs'}, {summary['trajectories']} "
        f"{'trajectories' if args.kind == 'motion' else 'joint modes'}, num_model_parameters "
        f"{summary['num_model_parameters']}; validated with the official protos"
    )
    return 0
