"""Suite-wide pytest setup: environment checks for the `etl`/`train` markers, shared fixtures.

The suite runs twice (see the Makefile): in .venv-etl with `-m "not train"` and in .venv-train
with `-m "not etl"`. Tests with neither marker run in both on purpose. The checks here make a
broken environment fail loudly instead of skipping quietly.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent

# Licensed inputs some tests check against, never committed: one real WOMD scenario (a
# one-record Scenario TFRecord) and MTR's reference code (github.com/sshaoshuai/MTR, the folder
# of its data_preprocess.py). Set KRAKEN_WOMD_RECORD / KRAKEN_MTR_REFERENCE to where they are;
# the defaults (a shared/ folder beside the repository) are written here and in the Makefile's
# WOMD_FIXTURE only, and every other test takes the paths from here. Tests skip when absent.
WOMD_FIXTURE = Path(
    os.environ.get("KRAKEN_WOMD_RECORD") or REPO_ROOT.parent / "shared" / "womd" / "motion_data_one_scenario.tfrecord"
).absolute()
MTR_REFERENCE = Path(
    os.environ.get("KRAKEN_MTR_REFERENCE") or REPO_ROOT.parent / "shared" / "reference" / "mtr"
).absolute()


def _importable(name: str) -> bool:
    # find_spec locates a top-level module without importing it (TensorFlow takes seconds).
    return importlib.util.find_spec(name) is not None


# The ETL environment is the one with the official Waymo package; there TensorFlow and Beam
# must be present too, or the environment is broken.
ETL_MODULES = ("waymo_open_dataset", "tensorflow", "apache_beam")
IN_ETL_ENV = _importable("waymo_open_dataset")
HAVE_TORCH = _importable("torch")


def pytest_report_header(config: pytest.Config) -> list[str]:
    import numpy

    env = "etl" if IN_ETL_ENV else ("train" if HAVE_TORCH else "neither etl nor train")
    return [f"kraken env: {env} ({sys.prefix}), numpy {numpy.__version__}"]


# Folders whose modules import one environment's frameworks at the top: Beam pipelines (ETL
# only) and the torch model (train only). The other environment does not collect them at all;
# the one they belong to does, and fails loudly if its framework is missing.
ETL_ONLY_DIRS = (REPO_ROOT / "tests" / "pipelines",)
TRAIN_ONLY_DIRS = (REPO_ROOT / "tests" / "kraken" / "model",)


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    foreign = TRAIN_ONLY_DIRS if IN_ETL_ENV else ETL_ONLY_DIRS
    if any(d in (collection_path, *collection_path.parents) for d in foreign):
        return True
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # `train` tests never run in the ETL environment: torch cannot be installed beside
    # waymo-open-dataset's pins. `-m "not train"` deselects them already; this keeps a bare
    # `pytest` in .venv-etl from running them, and reports them as deselected, not skipped.
    if not IN_ETL_ENV:
        return
    kept = [item for item in items if item.get_closest_marker("train") is None]
    if len(kept) != len(items):
        config.hook.pytest_deselected(items=[i for i in items if i.get_closest_marker("train")])
        items[:] = kept


def pytest_runtest_setup(item: pytest.Item) -> None:
    # A test that needs an environment and runs without it fails: a silent skip would hide a
    # broken or half-installed environment.
    if item.get_closest_marker("etl") is not None:
        missing = [name for name in ETL_MODULES if not _importable(name)]
        if missing:
            pytest.fail(
                f"{item.nodeid} is marked `etl` but {', '.join(missing)} cannot be imported in "
                f"{sys.prefix}; run it in .venv-etl (`make test`), or rebuild that environment "
                "(`make distclean setup`)",
                pytrace=False,
            )
    if item.get_closest_marker("train") is not None and not HAVE_TORCH:
        pytest.fail(
            f"{item.nodeid} is marked `train` but torch cannot be imported in {sys.prefix}; "
            "run it in .venv-train (`make test`), or rebuild that environment "
            "(`make distclean setup`)",
            pytrace=False,
        )


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding pyproject.toml)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def womd_fixture_path() -> Path:
    """Path to the one real WOMD scenario TFRecord (KRAKEN_WOMD_RECORD, see WOMD_FIXTURE).

    Skips the test when the file is absent: it is licensed and never committed, so a clone
    without it still passes. The synthetic generator is the primary test input.
    """
    if not WOMD_FIXTURE.is_file():
        pytest.skip(
            f"real WOMD record not found at {WOMD_FIXTURE} (licensed, never committed; "
            "set KRAKEN_WOMD_RECORD to a one-scenario Scenario TFRecord)"
        )
    return WOMD_FIXTURE


@pytest.fixture(scope="session")
def mtr_reference_path() -> Path:
    """MTR's reference code, the folder of its data_preprocess.py (KRAKEN_MTR_REFERENCE); skips
    the test when it is absent."""
    if not (MTR_REFERENCE / "data_preprocess.py").is_file():
        pytest.skip(
            f"MTR's reference preprocessing not found in {MTR_REFERENCE} (not committed; set "
            "KRAKEN_MTR_REFERENCE to the folder of MTR's mtr/datasets/waymo/data_preprocess.py)"
        )
    return MTR_REFERENCE
