"""MotionMetricsConfig as a frozen dataclass, with the challenge preset and proto text/JSON/wire readers."""

from __future__ import annotations

import dataclasses
import json
import re
import struct
from collections.abc import Mapping
from typing import Any

from kraken.scene.timeline import CURRENT_INDEX, FUTURE_STEPS, STEPS_PER_SECOND
from kraken.womd import wire

__all__ = [
    "SPEED_LOWER_BOUND",
    "SPEED_UPPER_BOUND",
    "SPEED_SCALE_LOWER",
    "SPEED_SCALE_UPPER",
    "MeasurementStep",
    "MotionMetricsConfig",
    "CHALLENGE_CONFIG",
    "config_from_text",
    "config_from_dict",
    "config_from_json",
    "config_from_proto_bytes",
    "config_to_text",
    "config_to_proto_bytes",
]


# The challenge's speed scaling of the miss thresholds (motion_metrics.proto's defaults;
# docs/METRICS.md): SPEED_SCALE_LOWER at and below SPEED_LOWER_BOUND m/s of initial speed,
# SPEED_SCALE_UPPER at and above SPEED_UPPER_BOUND, linear between. The model's "waymo"
# covariance (kraken.model.config.CovarianceConfig) defaults to the same.
SPEED_LOWER_BOUND = 1.4
SPEED_UPPER_BOUND = 11.0
SPEED_SCALE_LOWER = 0.5
SPEED_SCALE_UPPER = 1.0


def _f32(value: float) -> float:
    # The proto fields are `float`: the op sees 1.8 as 1.7999999523..., so do we.
    return struct.unpack("<f", struct.pack("<f", float(value)))[0]


@dataclasses.dataclass(frozen=True)
class MeasurementStep:
    """MotionMetricsConfig.MeasurementStepConfig: one measurement time and its miss thresholds.

    Attributes:
      measurement_step: index into the prediction points (0-based); 5, 9, 15 are 3, 5, 8 s at 2 Hz.
      lateral_miss_threshold: metres, before speed scaling.
      longitudinal_miss_threshold: metres, before speed scaling.
    """

    measurement_step: int
    lateral_miss_threshold: float
    longitudinal_miss_threshold: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "measurement_step", int(self.measurement_step))
        object.__setattr__(self, "lateral_miss_threshold", _f32(self.lateral_miss_threshold))
        object.__setattr__(self, "longitudinal_miss_threshold", _f32(self.longitudinal_miss_threshold))


@dataclasses.dataclass(frozen=True)
class MotionMetricsConfig:
    """Mirror of waymo_open_dataset.protos.motion_metrics_pb2.MotionMetricsConfig (proto2 defaults).

    Float fields are rounded to float32 on construction, as the proto stores them. Validation
    follows the official op, except that measurement_step == num_prediction_steps (which the op
    accepts and then reads past the end) is rejected.

    Attributes:
      track_steps_per_second: ground-truth rate (Hz).
      prediction_steps_per_second: prediction rate (Hz); divides track_steps_per_second.
      track_history_samples: history steps before the current one (the current step's index).
      track_future_samples: future steps after the current one.
      speed_lower_bound, speed_upper_bound: m/s; speed scaling is linear between them.
      speed_scale_lower, speed_scale_upper: miss-threshold scale at and below / at and above them.
      step_configurations: the measurement steps, in output order.
      max_predictions: modes scored per object (K); extra modes are ignored.
    """

    track_steps_per_second: int = STEPS_PER_SECOND
    prediction_steps_per_second: int = 2
    track_history_samples: int = CURRENT_INDEX
    track_future_samples: int = FUTURE_STEPS
    speed_lower_bound: float = SPEED_LOWER_BOUND
    speed_upper_bound: float = SPEED_UPPER_BOUND
    speed_scale_lower: float = SPEED_SCALE_LOWER
    speed_scale_upper: float = SPEED_SCALE_UPPER
    step_configurations: tuple[MeasurementStep, ...] = ()
    max_predictions: int = 6

    def __post_init__(self) -> None:
        for name in (
            "track_steps_per_second",
            "prediction_steps_per_second",
            "track_history_samples",
            "track_future_samples",
            "max_predictions",
        ):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("speed_lower_bound", "speed_upper_bound", "speed_scale_lower", "speed_scale_upper"):
            object.__setattr__(self, name, _f32(getattr(self, name)))
        steps = tuple(
            s if isinstance(s, MeasurementStep) else MeasurementStep(**dict(s)) for s in self.step_configurations
        )
        object.__setattr__(self, "step_configurations", steps)
        track, pred = self.track_steps_per_second, self.prediction_steps_per_second
        if pred <= 0 or track <= 0:
            raise ValueError(f"steps per second should be positive, got track {track}, prediction {pred}")
        if pred > track:
            raise ValueError(
                f"prediction_steps_per_second should not exceed track_steps_per_second ({track}), got {pred}"
            )
        if track % pred:
            raise ValueError(
                f"track_steps_per_second should be a multiple of prediction_steps_per_second ({pred}), got {track}"
            )
        if self.track_history_samples < 0 or self.track_future_samples < 0:
            raise ValueError(
                "track_history_samples and track_future_samples should be >= 0, got "
                f"{self.track_history_samples}, {self.track_future_samples}"
            )
        if self.max_predictions < 1:
            raise ValueError(f"max_predictions should be >= 1, got {self.max_predictions}")
        if self.speed_lower_bound >= self.speed_upper_bound:
            raise ValueError(
                f"speed_lower_bound should be below speed_upper_bound ({self.speed_upper_bound}), "
                f"got {self.speed_lower_bound}"
            )
        if not steps:
            raise ValueError("step_configurations should hold at least one MeasurementStep, got none")
        for s in steps:
            if not 0 <= s.measurement_step < self.num_prediction_steps:
                raise ValueError(
                    f"measurement_step should be in [0, {self.num_prediction_steps}), got {s.measurement_step}"
                )

    @property
    def ratio(self) -> int:
        """Track steps per prediction step (5 for the challenge)."""
        return self.track_steps_per_second // self.prediction_steps_per_second

    @property
    def current_step(self) -> int:
        """Track index of the current time (10 for the challenge)."""
        return self.track_history_samples

    @property
    def num_track_steps(self) -> int:
        """Ground-truth steps per track: history + current + future (91 for the challenge)."""
        return self.track_history_samples + 1 + self.track_future_samples

    @property
    def num_prediction_steps(self) -> int:
        """Points per predicted trajectory (16 for the challenge)."""
        return self.track_future_samples * self.prediction_steps_per_second // self.track_steps_per_second

    @property
    def measurement_steps(self) -> tuple[int, ...]:
        return tuple(s.measurement_step for s in self.step_configurations)

    def speed_scale(self, speed):
        """The miss-threshold scale at each initial speed (m/s): speed_scale_lower up to
        speed_lower_bound, speed_scale_upper from speed_upper_bound, linear between. `speed` is
        a numpy array or a torch tensor (the hit-score targets take it on the model's device)."""
        lo, hi = self.speed_lower_bound, self.speed_upper_bound
        frac = ((speed - lo) / (hi - lo)).clip(0.0, 1.0)
        return self.speed_scale_lower + (self.speed_scale_upper - self.speed_scale_lower) * frac

    def track_step(self, prediction_index):
        """Track index of prediction point `prediction_index` (int or int array): (i+1)*ratio + current."""
        return (prediction_index + 1) * self.ratio + self.current_step

    def seconds(self, measurement_step: int) -> float:
        """Time after the current step of a measurement step, in seconds."""
        return (measurement_step + 1) / self.prediction_steps_per_second


# GetChallengeConfig() in motion_metrics.cc and the tutorial's _default_metrics_config().
CHALLENGE_CONFIG = MotionMetricsConfig(
    step_configurations=(
        MeasurementStep(5, 1.0, 2.0),
        MeasurementStep(9, 1.8, 3.6),
        MeasurementStep(15, 3.0, 6.0),
    )
)

_INT_FIELDS = {
    1: "track_steps_per_second",
    2: "prediction_steps_per_second",
    3: "track_history_samples",
    4: "track_future_samples",
    10: "max_predictions",
}
_FLOAT_FIELDS = {5: "speed_lower_bound", 6: "speed_upper_bound", 7: "speed_scale_lower", 8: "speed_scale_upper"}
_STEP_FIELDS = {1: "measurement_step", 2: "lateral_miss_threshold", 3: "longitudinal_miss_threshold"}
_SCALAR_NAMES = set(_INT_FIELDS.values()) | set(_FLOAT_FIELDS.values())


def config_from_dict(data: Mapping[str, Any]) -> MotionMetricsConfig:
    """Builds a config from a dict in proto JSON form (snake_case or lowerCamelCase keys).

    Missing fields take the proto2 defaults. Raises ValueError for an unknown key.
    """

    def snake(key: str) -> str:
        return re.sub(r"([A-Z])", lambda m: "_" + m.group(1).lower(), key)

    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        name = snake(key)
        if name == "step_configurations":
            steps = []
            for entry in value:
                step = {snake(k): v for k, v in entry.items()}
                unknown = set(step) - set(_STEP_FIELDS.values())
                if unknown:
                    raise ValueError(
                        f"step_configurations entry should have keys {sorted(_STEP_FIELDS.values())}, got {sorted(unknown)}"
                    )
                steps.append(
                    MeasurementStep(
                        step.get("measurement_step", 0),
                        step.get("lateral_miss_threshold", 0.0),
                        step.get("longitudinal_miss_threshold", 0.0),
                    )
                )
            kwargs[name] = tuple(steps)
        elif name in _SCALAR_NAMES:
            kwargs[name] = value
        else:
            raise ValueError(f"MotionMetricsConfig has no field {key!r}")
    return MotionMetricsConfig(**kwargs)


def config_from_json(text: str) -> MotionMetricsConfig:
    """Builds a config from proto JSON text (json_format.MessageToJson output)."""
    return config_from_dict(json.loads(text))


_TOKEN = re.compile(
    r"\s*(?:#[^\n]*\n?|([A-Za-z_][A-Za-z0-9_]*)\s*:?\s*(\{)|([A-Za-z_][A-Za-z0-9_]*)\s*:\s*([^\s{}]+)|(\}))"
)


def config_from_text(text: str) -> MotionMetricsConfig:
    """Builds a config from protobuf text format, e.g. `max_predictions: 6 step_configurations { ... }`.

    Raises:
      ValueError: on syntax this reader does not understand or an unknown field.
    """
    top: dict[str, Any] = {}
    steps: list[dict[str, Any]] = []
    current: dict[str, Any] | None = None
    pos = 0
    text = text.strip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if not m or m.end() == pos:
            raise ValueError(
                f"config text should be MotionMetricsConfig text format, cannot parse at {text[pos : pos + 40]!r}"
            )
        pos = m.end()
        open_name, _, name, value, close = m.groups()
        if open_name:
            if open_name != "step_configurations" or current is not None:
                raise ValueError(f"MotionMetricsConfig has no message field {open_name!r} here")
            current = {}
        elif close:
            if current is None:
                raise ValueError("config text has an unmatched '}'")
            steps.append(current)
            current = None
        elif name:
            (top if current is None else current)[name] = (
                float(value) if "." in value or "e" in value.lower() else int(value)
            )
    if current is not None:
        raise ValueError("config text has an unclosed step_configurations block")
    if steps:
        top["step_configurations"] = steps
    return config_from_dict(top)


def config_to_text(config: MotionMetricsConfig) -> str:
    """Protobuf text format of `config` (parses with google.protobuf.text_format)."""
    lines = [f"{name}: {getattr(config, name)!r}" for name in (*_INT_FIELDS.values(), *_FLOAT_FIELDS.values())]
    for s in config.step_configurations:
        lines.append(
            "step_configurations { "
            f"measurement_step: {s.measurement_step} lateral_miss_threshold: {s.lateral_miss_threshold!r} "
            f"longitudinal_miss_threshold: {s.longitudinal_miss_threshold!r} }}"
        )
    return "\n".join(lines) + "\n"


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    try:
        return wire.read_varint(buf, pos, len(buf))
    except wire.WireError:
        raise ValueError("config bytes should be a serialized MotionMetricsConfig, got a truncated varint") from None


def _fields(buf: bytes):
    pos = 0
    while pos < len(buf):
        tag, pos = _read_varint(buf, pos)
        number, wire = tag >> 3, tag & 7
        if wire == 0:
            value, pos = _read_varint(buf, pos)
            if value >= 1 << 63:
                value -= 1 << 64
        elif wire == 5:
            value = struct.unpack_from("<f", buf, pos)[0]
            pos += 4
        elif wire == 1:
            value = struct.unpack_from("<d", buf, pos)[0]
            pos += 8
        elif wire == 2:
            length, pos = _read_varint(buf, pos)
            value = buf[pos : pos + length]
            pos += length
        else:
            raise ValueError(f"config bytes should be a serialized MotionMetricsConfig, got wire type {wire}")
        yield number, value


def config_from_proto_bytes(data: bytes) -> MotionMetricsConfig:
    """Parses a serialized MotionMetricsConfig (what the official op takes as `config`)."""
    kwargs: dict[str, Any] = {}
    steps = []
    for number, value in _fields(bytes(data)):
        if number in _INT_FIELDS:
            kwargs[_INT_FIELDS[number]] = value
        elif number in _FLOAT_FIELDS:
            kwargs[_FLOAT_FIELDS[number]] = value
        elif number == 9:
            step = {_STEP_FIELDS[n]: v for n, v in _fields(value) if n in _STEP_FIELDS}
            steps.append(
                MeasurementStep(
                    step.get("measurement_step", 0),
                    step.get("lateral_miss_threshold", 0.0),
                    step.get("longitudinal_miss_threshold", 0.0),
                )
            )
    kwargs["step_configurations"] = tuple(steps)
    return MotionMetricsConfig(**kwargs)


def config_to_proto_bytes(config: MotionMetricsConfig) -> bytes:
    """Serializes `config` as MotionMetricsConfig wire bytes (field by field, in number order)."""
    out = bytearray()
    for number in range(1, 11):
        if number in _INT_FIELDS:
            out += wire.encode_varint(number << 3) + wire.encode_varint(getattr(config, _INT_FIELDS[number]))
        elif number in _FLOAT_FIELDS:
            out += wire.encode_varint((number << 3) | 5) + struct.pack("<f", getattr(config, _FLOAT_FIELDS[number]))
        elif number == 9:
            for s in config.step_configurations:
                body = (
                    wire.encode_varint(1 << 3)
                    + wire.encode_varint(s.measurement_step)
                    + wire.encode_varint((2 << 3) | 5)
                    + struct.pack("<f", s.lateral_miss_threshold)
                    + wire.encode_varint((3 << 3) | 5)
                    + struct.pack("<f", s.longitudinal_miss_threshold)
                )
                out += wire.encode_varint((9 << 3) | 2) + wire.encode_varint(len(body)) + body
    return bytes(out)
