"""Traffic-signal programs: a two-phase cycle per intersection and what the SDC reports of it."""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.scene.codes import SignalState

__all__ = ["SignalProgram", "sample_program", "true_states", "reported_states", "must_stop", "is_caution"]


@dataclasses.dataclass(frozen=True)
class SignalProgram:
    """A fixed-time two-phase cycle: group 0 green, yellow, all red, then group 1 the same.

    Attributes:
      green: (2,) green seconds per phase group.
      yellow: seconds of yellow (caution).
      all_red: seconds both groups show red between phases.
      offset: seconds into the cycle at the scenario's first step.
      protected_left: whether left-turn connectors show arrows instead of balls.
    """

    green: tuple
    yellow: float
    all_red: float
    offset: float
    protected_left: bool

    @property
    def cycle(self) -> float:
        return float(sum(self.green) + 2 * (self.yellow + self.all_red))


def sample_program(rng: np.random.Generator) -> SignalProgram:
    green = (float(rng.uniform(7.0, 28.0)), float(rng.uniform(6.0, 20.0)))
    program = SignalProgram(
        green=green,
        yellow=float(rng.uniform(3.0, 4.0)),
        all_red=float(rng.uniform(1.0, 2.0)),
        offset=0.0,
        protected_left=bool(rng.random() < 0.5),
    )
    return dataclasses.replace(program, offset=float(rng.uniform(0.0, program.cycle)))


def true_states(group: np.ndarray, left_turn: np.ndarray, times: np.ndarray, program: SignalProgram) -> np.ndarray:
    """The state each controlled lane really shows at each time.

    Args:
      group: int (m,) phase group (0 or 1) of each controlled lane.
      left_turn: bool (m,) whether the lane is a left-turn connector.
      times: float64 (t,) seconds from the first step.
      program: the cycle.

    Returns:
      int8 (m, t) SignalState codes.
    """
    phase_start = np.array([0.0, program.green[0] + program.yellow + program.all_red])
    green = np.asarray(program.green)
    into = (times[None, :] + program.offset - phase_start[group][:, None]) % program.cycle
    is_green = into < green[group][:, None]
    is_yellow = ~is_green & (into < (green[group] + program.yellow)[:, None])
    ball = np.where(is_green, SignalState.GO, np.where(is_yellow, SignalState.CAUTION, SignalState.STOP))
    arrow = np.where(
        is_green, SignalState.ARROW_GO, np.where(is_yellow, SignalState.ARROW_CAUTION, SignalState.ARROW_STOP)
    )
    use_arrow = (left_turn & program.protected_left)[:, None]
    return np.where(use_arrow, arrow, ball).astype(np.int8)


def reported_states(states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What the perception reports: whole lanes and short spells read UNKNOWN, as in WOMD.

    Args:
      states: int8 (m, t) true states.
      rng: the scene's generator.

    Returns:
      int8 (m, t).
    """
    m, t = states.shape
    out = states.copy()
    unknown_share = rng.uniform(0.0, 0.7)
    out[rng.random(m) < unknown_share] = SignalState.UNKNOWN
    # Spells of a few steps where a light is occluded; they come and go together per lane.
    for lane in np.flatnonzero(rng.random(m) < 0.25):
        start = int(rng.integers(0, t))
        out[lane, start : start + int(rng.integers(2, 30))] = SignalState.UNKNOWN
    return out


_STOP = np.isin(np.arange(max(SignalState) + 1), (SignalState.STOP, SignalState.ARROW_STOP, SignalState.FLASHING_STOP))
_CAUTION = np.isin(
    np.arange(max(SignalState) + 1), (SignalState.CAUTION, SignalState.ARROW_CAUTION, SignalState.FLASHING_CAUTION)
)


def must_stop(states: np.ndarray) -> np.ndarray:
    """True where a state tells a vehicle to stop."""
    return _STOP[states]


def is_caution(states: np.ndarray) -> np.ndarray:
    return _CAUTION[states]
