"""`kraken` error reporting: the user's mistakes give one line and exit 2; a bug keeps its traceback."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from kraken.cli import main
from kraken.cli.scoring_files import load_gmp_config, load_joint_config
from kraken.errors import FormatError, RecordError, UserError


def _kraken(*args, cwd=None, code=None):
    cmd = [sys.executable, "-c", code, *args] if code else [sys.executable, "-m", "kraken", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=cwd)


def _one_error_line(stderr: str, command: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith(f"kraken {command}: error: ") and "Traceback" not in stderr
    return lines[0]


@pytest.mark.parametrize(
    "args, command, names",
    [
        (
            ["synth", "--out", "{tmp}/s", "--files", "1", "--scenes-per-file", "1", "--seed", "0", "--workers", "0"],
            "synth",
            "workers should be >= 1, got 0",
        ),  # the writer's argument checks: UserError
        (
            ["inspect", "render-raw", "{tmp}/x.tfrecord", "--record", "-1", "-o", "{tmp}/x.png"],
            "inspect",
            "--record should be >= 0, got -1",
        ),
        # a check in the CLI module: UserError
        (["eval", "--predictions", "{tmp}/missing.ktb", "--data", "{tmp}"], "eval", "missing.ktb"),  # FileNotFoundError
        (["inspect", "ls", "{tmp}"], "inspect", "manifest.json"),  # not a pipeline output: UserError
    ],
)
def test_a_user_error_is_one_line_and_exit_2(tmp_path, capsys, args, command, names):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    code = main(argv)
    line = _one_error_line(capsys.readouterr().err, command)
    assert code == 2 and names in line


def test_a_bad_gmp_config_file_is_named(tmp_path):
    bad = tmp_path / "gmp.json"
    bad.write_text("{not json")
    with pytest.raises(UserError, match="gmp.json"):
        load_gmp_config(str(bad))
    bad.write_text(json.dumps({"vehicle": {"criterion": "endpoint", "threshold": 1.0, "colour": "red"}}))
    with pytest.raises(UserError, match=r"gmp.json: GMP config vehicle: unknown keys \['colour'\]"):
        load_gmp_config(str(bad))


def test_a_bad_joint_config_file_is_named(tmp_path):
    bad = tmp_path / "joint.json"
    bad.write_text(json.dumps({"num_modes": 0}))
    with pytest.raises(UserError, match="joint.json: every and num_modes should be >= 1"):
        load_joint_config(str(bad))
    bad.write_text(json.dumps({"collision": "teleport"}))
    with pytest.raises(UserError, match="joint.json: 'teleport' is not a valid CollisionCriterion"):
        load_joint_config(str(bad))


def test_a_record_error_is_reported_in_one_line_naming_file_record_and_kind(tmp_path):
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(b"\x05\x00\x00")  # shorter than a record's length field
    done = _kraken("inspect", "raw", str(bad))
    (line,) = done.stdout.splitlines()
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert f"{bad}: record 0: " in line and line.endswith("[truncated]")


def test_only_our_errors_are_shortened():
    from kraken.errors import USER_ERRORS

    for err in (RecordError("truncated", "short", path="f"), FormatError("x"), UserError("y"), FileNotFoundError("z")):
        assert isinstance(err, USER_ERRORS)
    for err in (ValueError("a bug"), KeyError("k"), TypeError("t")):
        assert not isinstance(err, USER_ERRORS)


def test_an_unexpected_value_error_keeps_its_traceback(tmp_path, monkeypatch):
    import kraken.synth.writer

    def broken(*args, **kwargs):
        raise ValueError("an internal invariant broke")

    monkeypatch.setattr(kraken.synth.writer, "write_files", broken)
    with pytest.raises(ValueError, match="an internal invariant broke"):
        main(["synth", "--out", str(tmp_path / "s"), "--files", "1", "--scenes-per-file", "1", "--seed", "0"])


def test_a_bug_shows_its_traceback_from_the_command_line(tmp_path):
    code = (
        "import sys, numpy as np, kraken.synth.writer as w\n"
        "def broken(*a, **k):\n"
        "    np.zeros(3).reshape(2, 2)  # a real ValueError from numpy, deep inside\n"
        "w.write_files = broken\n"
        "from kraken.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    done = _kraken(
        "synth", "--out", str(tmp_path / "s"), "--files", "1", "--scenes-per-file", "1", "--seed", "0", code=code
    )
    assert done.returncode == 1
    assert "Traceback (most recent call last)" in done.stderr and "cannot reshape array" in done.stderr
    assert "kraken synth: error:" not in done.stderr


@pytest.mark.train
def test_a_bad_training_config_is_one_line_naming_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('max_steps = 5\n[data]\ntrain = "x.tar"\n[optim]\nlr = -1.0\n')
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
    line = _one_error_line(capsys.readouterr().err, "train")
    assert f"{bad}: " in line and "lr" in line
    bad.write_text("max_steps = \n")
    assert main(["train", "--config", str(bad), "--out", str(tmp_path / "run")]) == 2
    assert f"{bad}: " in _one_error_line(capsys.readouterr().err, "train")
