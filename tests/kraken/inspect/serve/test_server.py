"""`kraken inspect serve` over HTTP: the pages, the data they draw from, and what it refuses
(traversal, unknown ids, writes, a corrupt shard), on a real pipeline output."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from kraken.format import CONTRACT_VERSION
from tests.kraken.inspect.serve.conftest import REPO_ROOT, scene_ids


def test_index_lists_the_run_the_shards_and_a_filtered_page_of_scenes(served_output, run_app):
    output, _, _ = served_output
    app = run_app(output, count_in_background=False)
    ids = scene_ids(output)
    status, headers, body = app.get("/")
    html = body.decode()
    assert status == 200 and headers["Content-Type"].startswith("text/html")
    assert (
        "contract" in html
        and f"v{CONTRACT_VERSION}" in html
        and json.loads((output / "manifest.json").read_text())["config_hash"] in html
    )
    assert html.count('data-shard="training-') == 3 and html.count('<tr data-id="') == len(ids)
    # Filters: by id substring, by shard, and by counts (which need the agents read).
    status, _, body = app.get(f"/?q={ids[5][:6]}")
    assert status == 200 and f'data-id="{ids[5]}"' in body.decode()
    rows = body.decode().count('<tr data-id="')
    assert rows == sum(ids[5][:6] in i for i in ids)
    _, _, body = app.get("/?shard=training-000001")
    assert [i for i in ids if f'data-id="{i}"' in body.decode()] == ids[4:8]
    from kraken.inspect.output import Output

    out = Output(str(output))
    predict = {k: int(out.sample(k)[0].is_predict.sum()) for k in ids}
    most = max(predict.values())
    _, _, body = app.get(f"/?min_predict={most}&sort=agents&desc=1")
    listed = [i for i in ids if f'data-id="{i}"' in body.decode()]
    assert listed and set(listed) == {k for k, n in predict.items() if n >= most}
    # Paging: 3 per page, page 2 holds the 4th to 6th scene.
    _, _, body = app.get("/?per_page=3&page=1")
    assert [i for i in ids if f'data-id="{i}"' in body.decode()] == ids[3:6] and "page 2 of" in body.decode()


def test_scene_json_layers_and_predictions_come_from_the_shard(served_output, run_app):
    output, raw, preds = served_output
    app = run_app(output, predictions=preds, raw=raw, count_in_background=False)
    from kraken.inspect.output import Output

    out = Output(str(output))
    sid = next(k for k in scene_ids(output) if out.sample(k)[0].is_predict.sum() >= 2)
    sample = out.sample(sid)[0]
    status, _, body = app.get(f"/api/scene/{sid}.json")
    scene = json.loads(body)
    assert status == 200 and scene["scenario_id"] == sid and len(scene["agents"]) == sample.num_agents
    assert [a["id"] for a in scene["agents"] if a["predict"]] == sample.id[sample.is_predict].tolist()
    sdc = next(a for a in scene["agents"] if a["sdc"])
    assert np.allclose(sdc["centre"], [200, 200], atol=0.01)  # the SDC is the raster's centre
    model, baseline = scene["predictions"]
    assert model["label"] == "oracle-model" and baseline["label"] == "cv-baseline"
    for agent in model["agents"]:
        assert len(agent["modes"]) == 6 and abs(sum(m["probability"] for m in agent["modes"]) - 1) < 1e-3
        assert agent["modes"][0]["probability"] == 0.5  # sorted by probability
        eight = (agent["metrics"] or {}).get("8 s")
        if eight:  # the ground-truth mode: ~0 error, no miss
            assert eight["min_ade"] < 0.05 and not eight["miss"]
    errors = [a["metrics"]["8 s"]["min_ade"] for a in baseline["agents"] if a["metrics"] and "8 s" in a["metrics"]]
    assert errors and max(errors) > 0.1
    # One channel per PNG, transparent where the channel is empty, in inspect render's colour.
    import cv2

    from kraken.raster.render import COLORS

    status, headers, png = app.get(f"/layer/{sid}/road_area.png")
    assert status == 200 and headers["Content-Type"] == "image/png"
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape == (400, 400, 4)
    on = image[..., 3] > 0
    assert np.array_equal(on, sample.raster_map[6] > 0)
    assert (image[on][:, [2, 1, 0]] == COLORS["road_area"]).all()
    # The raw record's 91 steps, the current one where the shard has the agents.
    status, _, body = app.get(f"/api/raw/{sid}.json")
    rawj = json.loads(body)
    assert status == 200 and rawj["steps"] == 91 and rawj["current"] == 10
    track = {t["id"]: t for t in rawj["tracks"]}[sdc["id"]]
    assert abs(track["u"][10] - 200) < 0.01 and abs(track["v"][10] - 200) < 0.01


def test_scene_json_carries_the_vector_map_and_every_agents_trails(served_output, run_app):
    output, _, _ = served_output
    app = run_app(output, count_in_background=False)
    from kraken.inspect.draw import scene_to_pixel
    from kraken.inspect.output import Output
    from kraken.scene import MapFeatureKind

    out = Output(str(output))
    for sid in scene_ids(output)[:2]:
        sample = out.sample(sid)[0]
        status, _, body = app.get(f"/api/scene/{sid}.json")
        scene = json.loads(body)
        assert status == 200 and set(scene["vector_colors"]) >= {"lane", "road_line", "road_edge", "crosswalk"}
        features = scene["vector_map"]["features"]
        lanes = [f for f in features if f["kind"] == "lane"]
        assert 0 < len(lanes) <= int((sample.roadgraph.kind == MapFeatureKind.LANE).sum())
        rows = {int(i): r for r, i in enumerate(sample.roadgraph.id)}
        for f in lanes[:20]:  # the polylines are the stored ones, in raster pixels
            xy = sample.roadgraph.points.row(rows[f["id"]])[:, :2]
            uv = scene_to_pixel(xy, float(sample.meta["raster_angle"]), sample.geometry.resolution, sample.raster_size)
            assert np.allclose(f["points"], uv, atol=0.005)
        # Every agent carries its trails: the valid history (current step included) and future.
        for i, agent in enumerate(scene["agents"]):
            assert len(agent["history"]) == int(sample.history_valid[i].sum())
            assert len(agent["future"]) == int(sample.future_valid[i].sum())
    _, _, script = app.get("/static/scene.js")
    assert b"show-vector-map" in script and b"show-trails" in script


@pytest.mark.parametrize(
    "path",
    [
        "/static/../manifest.json",
        "/static/%2e%2e/manifest.json",
        "/static/..%2fmanifest.json",
        "/static/%2fetc%2fpasswd",
        "/..%2f..%2fetc%2fpasswd",
        "/layer/%2e%2e/%2e%2e/manifest.json",
        "/static//etc/passwd",
        "/shards/training-000000.tar",
        "/manifest.json",
        "/static/app.css%00.png",
        "/layer/{sid}/..%2f..%2fmanifest.json.png",
        "/scene/..%2F..%2Fkraken-output.json",
    ],
)
def test_no_path_outside_the_app_can_be_requested(served_output, run_app, path):
    output, _, _ = served_output
    app = run_app(output, count_in_background=False)
    status, _, body = app.get(path.format(sid=scene_ids(output)[0]))
    assert status == 404, (path, body[:300])
    assert b"Traceback" not in body and b"config_hash" not in body and b"root:" not in body


def test_unknown_ids_get_a_404_naming_them_and_writes_are_refused(served_output, run_app):
    output, _, _ = served_output
    app = run_app(output, count_in_background=False)
    sid = scene_ids(output)[0]
    for path, words in [
        ("/scene/0123456789abcdef", "0123456789abcdef"),
        ("/api/scene/nosuch.json", "nosuch"),
        (f"/layer/{sid}/no_channel.png", "no_channel"),
        ("/api/raw/nosuch.json", "nosuch"),
        (f"/api/raw/{sid}.json", "--raw"),
        ("/nowhere", "/nowhere"),
    ]:
        status, headers, body = app.get(path)
        assert status == 404 and words in body.decode() and b"Traceback" not in body, (path, body)
    import http.client

    conn = http.client.HTTPConnection("127.0.0.1", app.server.server_address[1], timeout=30)
    conn.request("GET", "/", headers={"Host": "attacker.example:80"})
    answer = conn.getresponse()
    assert answer.status == 403 and b"Host" in answer.read()
    conn.close()
    status, headers, _ = app.get("/", method="POST")
    assert status == 405 and headers["Allow"] == "GET, HEAD"
    status, _, body = app.get("/static/scene.js", method="HEAD")
    assert status == 200 and body == b""


def test_a_corrupt_shard_is_named_with_the_reason(served_output, run_app, tmp_path):
    output, _, _ = served_output
    bad = tmp_path / "bad"
    shutil.copytree(output, bad)
    ids = scene_ids(bad)
    # Shard 1: its Zarr store's attributes are garbage (the app reads Zarr first).
    (bad / "shards" / "training-000001.zarr" / ".zattrs").write_bytes(b"\x00 not json")
    # Shard 2: no Zarr store, and the tar's first bundle is broken.
    shutil.rmtree(bad / "shards" / "training-000002.zarr")
    tar = bad / "shards" / "training-000002.tar"
    data = bytearray(tar.read_bytes())
    start = data.index(b"KTB1")
    data[start + 200 : start + 260] = b"\xff" * 60
    tar.write_bytes(bytes(data))
    app = run_app(bad, count_in_background=False)
    status, _, body = app.get(f"/api/scene/{ids[4]}.json")
    text = body.decode()
    assert status == 500 and "training-000001" in text and "training-000001.zarr" in text and "Zarr" in text
    assert "Traceback" not in text
    status, _, body = app.get(f"/scene/{ids[5]}")  # the page itself, not only its data
    assert status == 500 and "training-000001.zarr" in body.decode() and b"Traceback" not in body
    status, _, body = app.get(f"/api/scene/{ids[8]}.json")
    text = body.decode()
    assert status == 500 and "training-000002" in text and "training-000002.tar" in text and "Traceback" not in text
    status, _, body = app.get("/")
    index = body.decode()
    assert status == 200 and "training-000002.zarr missing" in index  # the shard table says it
    assert app.get(f"/api/scene/{ids[0]}.json")[0] == 200  # the good shard still works


def test_the_dead_letter_page_groups_entries_by_kind_and_keeps_unknown_keys(served_output, run_app, tmp_path):
    output, _, _ = served_output
    bad = tmp_path / "dead"
    shutil.copytree(output, bad)
    entries = [
        {"kind": "bad_crc", "source": "a.tfrecord", "record": 3, "message": "data CRC mismatch", "stage": "read"},
        {"kind": "bad_crc", "source": "a.tfrecord", "record": 7, "message": "data CRC mismatch", "stage": "read"},
        {
            "kind": "duplicate",
            "scenario_id": scene_ids(bad)[0],
            "source": "b.tfrecord",
            "record": 0,
            "message": "already in the output",
            "first_seen": "c.tfrecord#2",
        },
    ]
    with open(bad / "dead_letter.jsonl", "w") as f:
        f.write("".join(json.dumps(e) + "\n" for e in entries) + "this line is not JSON\n[1, 2]\n")
    app = run_app(bad, count_in_background=False)
    status, _, body = app.get("/dead-letters")
    html = body.decode()
    assert status == 200
    assert 'data-kind="bad_crc"><h2>bad_crc (2)' in html and 'data-kind="duplicate"><h2>duplicate (1)' in html
    assert "first_seen" in html and "c.tfrecord#2" in html and "this line is not JSON" in html
    assert 'data-kind="unreadable line"><h2>unreadable line (2)' in html
    _, _, body = app.get("/?dead=1")
    assert body.decode().count('<tr data-id="') == 1  # the scene with a duplicate dead letter


def test_the_dead_letter_page_reads_100k_entries_a_line_at_a_time():
    import tracemalloc

    from kraken.inspect.serve.pages import dead_letters_page

    def entries():
        for i in range(100_000):
            yield {
                "kind": "bad_crc" if i % 4 else "truncated",
                "source": f"f{i // 1000}.tfrecord",
                "record": i,
                "message": "data CRC mismatch " + "x" * 100,
            }

    tracemalloc.start()
    html = dead_letters_page(entries(), {"bad_crc": 75_000, "truncated": 25_000}, limit=50)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert "100000 entries in 2 kinds" in html
    assert 'data-kind="bad_crc"><h2>bad_crc (75000)' in html and "… and 74950 more" in html
    assert 'data-kind="truncated"><h2>truncated (25000)' in html and "… and 24950 more" in html
    assert html.count("<tr><td>") == 100  # 50 rows a kind
    assert peak < 4 << 20, f"{peak / 2**20:.1f} MiB: the page held the entries (a list of them is ~30 MiB)"


def test_stats_page_histograms(served_output, run_app):
    output, _, _ = served_output
    app = run_app(output, count_in_background=False)
    app.app.catalog.count_all()
    status, _, body = app.get("/stats")
    html = body.decode()
    assert status == 200
    stats = json.loads((output / "stats.json").read_text())
    for kind, n in stats["agents_by_type"].items():
        assert f"<th>{kind}</th>" in html and f">{n}</td>" in html
    assert (
        'id="per-scene-agents"' in html
        and f"{len(scene_ids(output))} of {len(scene_ids(output))} scenes counted" in html
    )


def test_the_cli_binds_loopback_and_refuses_bad_arguments(served_output, tmp_path):
    output, _, preds = served_output
    bad = subprocess.run(
        [sys.executable, "-m", "kraken", "inspect", "serve", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert bad.returncode == 2 and "manifest.json" in bad.stderr and "Traceback" not in bad.stderr
    three = subprocess.run(
        [
            sys.executable,
            "-m",
            "kraken",
            "inspect",
            "serve",
            str(output),
            "--predictions",
            *preds,
            "--predictions",
            preds[0],
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO_ROOT,
    )
    assert three.returncode == 2 and "one or two" in three.stderr
    proc = subprocess.Popen(
        [sys.executable, "-m", "kraken", "inspect", "serve", str(output), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO_ROOT,
    )
    try:
        line = proc.stdout.readline()
        assert "http://127.0.0.1:" in line, line + proc.stderr.read() if proc.poll() is not None else line
        import urllib.request

        url = line.split(" at ")[1].split()[0]
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"training-000000" in r.read()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
