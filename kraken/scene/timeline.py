"""The WOMD time axis: 91 steps at 10 Hz, the current step at index 10 (1.1 s of history, 8 s of future).

The one definition of these numbers (https://waymo.com/open/data/motion/, scenario.proto's
`current_time_index`, and motion_metrics.proto's defaults, which the challenge uses). A
scene carries its own `current_time_index` and `num_steps`; these are what WOMD scenes hold
and what features, models and metrics default to.
"""

__all__ = ["STEPS_PER_SECOND", "STEP_SECONDS", "NUM_STEPS", "CURRENT_INDEX", "HISTORY_STEPS", "FUTURE_STEPS"]

STEPS_PER_SECOND = 10
STEP_SECONDS = 0.1  # 1 / STEPS_PER_SECOND, the same float
NUM_STEPS = 91  # a training or validation scenario's tracks: 9.1 s
CURRENT_INDEX = 10  # the current step: 10 past steps before it
HISTORY_STEPS = CURRENT_INDEX + 1  # 11: the past and the current step (all a testing-split track holds)
FUTURE_STEPS = NUM_STEPS - HISTORY_STEPS  # 80: 8 s after the current step
