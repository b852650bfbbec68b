"""Waymo challenge submissions: MotionChallengeSubmission protos from prediction files (tar.gz)."""

from kraken.submission.challenge import (
    KINDS,
    MAX_TRAJECTORIES,
    SubmissionMetadata,
    build_submission,
    expected_objects,
    format_num_parameters,
    read_submission,
    select_rows,
    validate_submission,
    write_submission,
)

__all__ = [
    "KINDS",
    "MAX_TRAJECTORIES",
    "SubmissionMetadata",
    "build_submission",
    "expected_objects",
    "format_num_parameters",
    "read_submission",
    "select_rows",
    "validate_submission",
    "write_submission",
]
