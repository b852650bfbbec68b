"""The web app's static assets ship as package data: a built wheel holds every file of static/."""

from __future__ import annotations

import subprocess
import sys
import zipfile

from tests.kraken.inspect.serve.conftest import REPO_ROOT


def test_a_wheel_ships_every_static_asset(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(REPO_ROOT),
            "--no-deps",
            "--no-build-isolation",
            "--quiet",
            "-w",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    (wheel,) = tmp_path.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    static = REPO_ROOT / "kraken" / "inspect" / "serve" / "static"
    assets = {f"kraken/inspect/serve/static/{p.name}" for p in static.iterdir() if p.is_file()}
    assert assets and assets <= names, sorted(assets - names)
