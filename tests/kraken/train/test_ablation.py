"""kraken ablate end to end on the TINY test shards: variants trained, scored, tabulated, resumed; curves plotted."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.train


@pytest.fixture(scope="module")
def truth():
    from kraken.metrics.ground_truth import ground_truth_from_scene
    from kraken.synth import generate_scene
    from tests.kraken.train.conftest import VAL_SCENES

    # The validation shards' scenes (make_samples(VAL_SCENES, "validation", seed=47)).
    scenes = [generate_scene(47, "validation", 0, i) for i in range(VAL_SCENES)]
    return {s.scenario_id: ground_truth_from_scene(s) for s in scenes}


def test_ablation_trains_scores_and_resumes(shards, truth, make_config, tmp_path):
    from kraken.train.ablation import deep_merge, markdown_table, plot_validation, run_ablation
    from tests.kraken.train.conftest import write_toml

    base = write_toml(make_config(validate_every=1), tmp_path / "base.toml")
    out = tmp_path / "ablate"
    args = (
        base,
        ["baseline", "no_mode_transformer", "gmp"],
        [0, 1],
        shards["train"],
        shards["validation"],
        truth,
        out,
        {"max_steps": 2},
    )
    results = run_ablation(*args, say=lambda *a: None)
    assert sorted(results) == ["baseline", "gmp", "no_mode_transformer"]
    for by_seed in results.values():
        assert sorted(by_seed) == [0, 1]
        for result in by_seed.values():
            assert 0 <= result["average"]["mean_average_precision"] <= 1 and result["average"]["min_ade"] > 0
    # The two variants are different models; gmp scores the baseline's checkpoints.
    cfg = json.loads((out / "no_mode_transformer" / "seed0" / "config.json").read_text())
    assert cfg["model"]["use_mode_transformer"] is False
    assert not (out / "gmp" / "seed0" / "best.pt").exists() and (out / "gmp" / "seed0" / "predictions.ktb").is_file()
    table = markdown_table(results)
    assert table.count("\n") == 4 and "| baseline | 2 |" in table and "±" in table
    # A rerun reads the finished runs instead of training again.
    stamp = (out / "baseline" / "seed0" / "best.pt").stat().st_mtime_ns
    assert run_ablation(*args, say=lambda *a: None) == results
    assert (out / "baseline" / "seed0" / "best.pt").stat().st_mtime_ns == stamp
    png = plot_validation(out, tmp_path / "val.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert deep_merge({"a": {"b": 1, "c": 2}}, {"a": {"b": 3}}) == {"a": {"b": 3, "c": 2}}


def test_unknown_variant_is_refused(shards, truth, tmp_path):
    from kraken.train.ablation import run_ablation

    with pytest.raises(ValueError, match="variants should be among"):
        run_ablation("x.toml", ["no_such"], [0], shards["train"], shards["validation"], truth, tmp_path)
