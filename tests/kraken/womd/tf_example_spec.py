"""The official WOMD tf.Example feature spec (the motion tutorial's `features_description`),
written out from its table of names, shapes and dtypes, for tf.io.parse_single_example."""

from __future__ import annotations

_WINDOWS = {"past": 10, "current": 1, "future": 80}
_STATE_FLOATS = ("bbox_yaw", "height", "length", "vel_yaw", "velocity_x", "velocity_y", "width", "x", "y", "z")


def features_description(num_map_samples: int = 30000, num_agents: int = 128, num_signals: int = 16) -> dict:
    import tensorflow as tf

    def fixed(shape, dtype):
        return tf.io.FixedLenFeature(shape, dtype, default_value=None)

    spec = {
        "roadgraph_samples/dir": fixed([num_map_samples, 3], tf.float32),
        "roadgraph_samples/id": fixed([num_map_samples, 1], tf.int64),
        "roadgraph_samples/type": fixed([num_map_samples, 1], tf.int64),
        "roadgraph_samples/valid": fixed([num_map_samples, 1], tf.int64),
        "roadgraph_samples/xyz": fixed([num_map_samples, 3], tf.float32),
        "state/id": fixed([num_agents], tf.float32),
        "state/type": fixed([num_agents], tf.float32),
        "state/is_sdc": fixed([num_agents], tf.int64),
        "state/tracks_to_predict": fixed([num_agents], tf.int64),
    }
    for window, steps in _WINDOWS.items():
        for name in _STATE_FLOATS:
            spec[f"state/{window}/{name}"] = fixed([num_agents, steps], tf.float32)
        spec[f"state/{window}/timestamp_micros"] = fixed([num_agents, steps], tf.int64)
        spec[f"state/{window}/valid"] = fixed([num_agents, steps], tf.int64)
    for window in ("past", "current"):
        steps = _WINDOWS[window]
        for name, dtype in (
            ("state", tf.int64),
            ("valid", tf.int64),
            ("x", tf.float32),
            ("y", tf.float32),
            ("z", tf.float32),
        ):
            spec[f"traffic_light_state/{window}/{name}"] = fixed([steps, num_signals], dtype)
    return spec
