"""`kraken inspect` ls / show / validate / stats and the serve app on an s3:// output: the
reports of the same output on local disk, and a damaged copy flagged."""

from __future__ import annotations

import json

import pytest

from tests.cloud.conftest import copy_output

pytestmark = [pytest.mark.etl, pytest.mark.slow]


@pytest.fixture
def endpoint(s3_server, monkeypatch):
    """`kraken inspect` reads through fsspec (s3fs), which takes the endpoint from the environment."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.endpoint)


def _inspect(capsys, *args) -> tuple[int, dict]:
    from kraken.cli import main

    capsys.readouterr()
    rc = main(["inspect", *map(str, args), "--json"])
    out = capsys.readouterr()
    return rc, (json.loads(out.out) if out.out.strip() else {"stderr": out.err})


def _same_but_where(remote: dict, local: dict, output: str, folder) -> None:
    text = json.dumps(remote, sort_keys=True).replace(output, "OUTPUT")
    assert json.loads(text) == json.loads(json.dumps(local, sort_keys=True).replace(str(folder), "OUTPUT"))


@pytest.mark.parametrize("verb", ["ls", "validate", "stats"])
def test_a_report_on_s3_is_the_report_on_local_disk(verb, s3_run, s3_reference_dir, endpoint, capsys):
    rc, remote = _inspect(capsys, verb, s3_run)
    assert rc == 0, remote
    rc, local = _inspect(capsys, verb, s3_reference_dir)
    assert rc == 0
    _same_but_where(remote, local, s3_run, s3_reference_dir)


def test_show_finds_a_scene_on_s3(s3_run, s3_reference_dir, endpoint, capsys):
    summary = json.loads((s3_reference_dir / "shards" / "training-000002.summary.json").read_text())
    sid = summary["keys"][1]
    rc, remote = _inspect(capsys, "show", s3_run, sid)
    assert rc == 0, remote
    assert remote["scenario_id"] == sid
    rc, local = _inspect(capsys, "show", s3_reference_dir, sid)
    _same_but_where(remote, local, s3_run, s3_reference_dir)


def test_a_damaged_copy_on_s3_is_flagged_naming_the_files(s3_server, s3_run, bucket, endpoint, capsys):
    output = f"s3://{bucket}/broken"
    copy_output(s3_server, s3_run, output)
    s3_server.client.delete_object(Bucket=bucket, Key="broken/shards/training-000001.tar")
    s3_server.client.delete_object(Bucket=bucket, Key="broken/shards/training-000002.zarr/history/0.0.0.0")
    s3_server.client.put_object(Bucket=bucket, Key="broken/shards/training-000009.tar", Body=b"stray")
    rc, ls = _inspect(capsys, "ls", output)
    assert rc == 1 and "training-000001.tar missing" in ls["shards"][1]["status"], ls
    assert "training-000002.zarr has" in ls["shards"][2]["status"] and ls["extra_on_disk"] == ["training-000009.tar"]
    rc, report = _inspect(capsys, "validate", output)
    assert rc == 1 and any(p.startswith("training-000001.tar: missing") for p in report["problems"]), report
    assert any("training-000002.zarr" in p for p in report["problems"]), report


def test_a_missing_output_on_s3_is_refused_in_one_line(s3_server, bucket, endpoint, capsys):
    from kraken.cli import main

    capsys.readouterr()
    assert main(["inspect", "ls", f"s3://{bucket}/nothing-here"]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("kraken inspect: error: OUTPUT should be a finished pipeline output") and "Traceback" not in err
    )


def test_the_serve_app_answers_from_s3(s3_run, s3_reference_dir, endpoint):
    from kraken.inspect.serve.server import App

    sid = json.loads((s3_reference_dir / "shards" / "training-000000.summary.json").read_text())["keys"][0]
    app = App(s3_run, count_in_background=False)
    status, _, body = app.handle("/")
    assert status == 200 and f'data-id="{sid}"' in body.decode()
    status, _, body = app.handle(f"/api/scene/{sid}.json")
    assert status == 200 and json.loads(body)["scenario_id"] == sid


def test_diff_of_the_s3_output_and_the_local_one_finds_them_the_same(s3_run, s3_reference_dir, endpoint, capsys):
    rc, report = _inspect(capsys, "diff", s3_run, s3_reference_dir)
    assert rc == 0 and report["same"], report
