"""kraken.scene.timeline: the WOMD time axis agrees with itself, with the challenge config and with real data."""

from kraken.metrics.config import CHALLENGE_CONFIG
from kraken.scene.timeline import CURRENT_INDEX, FUTURE_STEPS, HISTORY_STEPS, NUM_STEPS, STEP_SECONDS, STEPS_PER_SECOND
from kraken.synth import generate_scene
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records


def test_the_axis_adds_up():
    assert STEP_SECONDS == 1 / STEPS_PER_SECOND
    assert (HISTORY_STEPS, FUTURE_STEPS) == (CURRENT_INDEX + 1, NUM_STEPS - CURRENT_INDEX - 1)
    assert (NUM_STEPS - 1) * STEP_SECONDS == 9.0


def test_the_challenge_config_uses_the_same_axis():
    c = CHALLENGE_CONFIG
    assert (c.track_steps_per_second, c.current_step, c.num_track_steps, c.track_future_samples) == (
        STEPS_PER_SECOND,
        CURRENT_INDEX,
        NUM_STEPS,
        FUTURE_STEPS,
    )


def test_synthetic_scenes_follow_the_axis():
    for split, steps in (("training", NUM_STEPS), ("testing", HISTORY_STEPS)):
        scene = generate_scene(0, split, 0, 0)
        assert (scene.num_steps, scene.current_time_index) == (steps, CURRENT_INDEX)
        assert abs(scene.timestamps[1] - scene.timestamps[0] - STEP_SECONDS) < 1e-9


def test_the_real_womd_scenario_follows_the_axis(womd_fixture_path):
    scene = scene_from_scenario_bytes(next(read_records(str(womd_fixture_path))).data)
    assert (scene.num_steps, scene.current_time_index) == (NUM_STEPS, CURRENT_INDEX)
    steps = scene.timestamps[1:] - scene.timestamps[:-1]
    assert abs(steps - STEP_SECONDS).max() < 2e-3
