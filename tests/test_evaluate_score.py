"""``score``, behind every model card's figures, on hand-built traces with the expected values worked out by hand.

The rule (``ippo_ctrl.training.rl.evaluate``): an episode succeeds at ``tau`` when some step ``t`` has error
``< tau`` (strictly) and no collision happened at or before ``t``; its steps to reach are ``t + 1`` of the
first such step; the final error is the trace's last value, wherever the episode ended.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ippo_ctrl.training.rl.evaluate import score, success_at

#: 0.5 mm (nobody gets there), 5, 10, 15 and 100 mm.
THRESHOLDS = (0.5, 5.0, 10.0, 15.0, 100.0)


def episode(errors: list[float], collision_step: int | None = None) -> dict[str, object]:
    return {"seed": 0, "errors": errors, "collision_step": collision_step, "wall_s": 0.0}


#: A: reaches 0.8 mm and terminates (the env's own 1 mm end).
#: B: lands exactly on 10 mm (the threshold edge: not below it), then drifts to 25 mm.
#: C: a contact on the very step it gets to 4 mm (the collision ends the episode there).
#: D: truncated after 100 steps; 4 mm at step 40, a contact at step 60 (after the reach), 30 mm at the end.
EPISODES = [
    episode([0.2, 0.05, 0.012, 0.004, 0.0008]),
    episode([0.15, 0.01, 0.02, 0.025]),
    episode([0.1, 0.06, 0.004], collision_step=2),
    episode([0.5] * 40 + [0.004] + [0.03] * 59, collision_step=60),
]


def test_success_and_steps_per_threshold_by_hand() -> None:
    result = score(EPISODES, THRESHOLDS)
    assert result["episodes"] == 4
    rows = {row["threshold_mm"]: row for row in result["thresholds"]}
    assert list(rows) == list(THRESHOLDS)
    # 0.5 mm: nobody; the mean of no steps is NaN.
    assert rows[0.5]["success_rate"] == 0.0 and math.isnan(rows[0.5]["mean_steps_to_reach"])
    # 5 mm: A at step index 3 (4 steps), D at 40 (41 steps; its contact at 60 came later). C got to 4 mm on the
    # step of its contact: a failure. B never went below 10 mm.
    assert rows[5.0]["success_rate"] == 2 / 4
    assert rows[5.0]["mean_steps_to_reach"] == (4 + 41) / 2
    # 10 mm: the same two. B's 0.01 is not below 0.01 (strict), A's 0.012 neither.
    assert rows[10.0]["success_rate"] == 2 / 4
    assert rows[10.0]["mean_steps_to_reach"] == (4 + 41) / 2
    # 15 mm: A at 0.012 (3 steps), B at its 0.01 (2 steps), D (41); C still fails on its contact step.
    assert rows[15.0]["success_rate"] == 3 / 4
    assert rows[15.0]["mean_steps_to_reach"] == pytest.approx((3 + 2 + 41) / 3, rel=1e-15)
    # 100 mm: A at 0.05 (2), B at 0.01 (2; its 0.15 is above), C at 0.06 (2: its 0.1 is not below 0.1, and the
    # contact came a step later), D (41).
    assert rows[100.0]["success_rate"] == 1.0
    assert rows[100.0]["mean_steps_to_reach"] == (2 + 2 + 2 + 41) / 4
    assert success_at(result, 15.0) == 0.75


def test_final_errors_and_collisions_by_hand() -> None:
    """Final errors [mm]: A 0.8, B 25, C 4 (where the contact ended it), D 30 (where truncation ended it)."""
    result = score(EPISODES, THRESHOLDS)
    final = result["final_error_mm"]
    assert final["mean"] == pytest.approx((0.8 + 25 + 4 + 30) / 4, rel=1e-12)  # 14.95
    deviations = [0.8 - 14.95, 25 - 14.95, 4 - 14.95, 30 - 14.95]
    assert final["std"] == pytest.approx(math.sqrt(sum(d * d for d in deviations) / 4), rel=1e-12)  # population
    assert final["median"] == pytest.approx((4 + 25) / 2, rel=1e-12)  # sorted 0.8, 4, 25, 30
    # p90, linear between order statistics: position 0.9 * (4 - 1) = 2.7, so 25 + 0.7 * (30 - 25).
    assert final["p90"] == pytest.approx(28.5, rel=1e-12)
    assert result["collision_rate"] == 2 / 4  # C and D, whether or not the contact came after the reach


def test_a_contact_before_the_reach_fails_and_one_after_does_not() -> None:
    trace = [0.3, 0.2, 0.1, 0.04, 0.02]
    for collision_step, succeeds in ((None, True), (0, False), (2, False), (3, False), (4, True)):
        result = score([episode(trace, collision_step)], (50.0,))
        row = result["thresholds"][0]
        assert row["success_rate"] == (1.0 if succeeds else 0.0), collision_step
        assert (row["mean_steps_to_reach"] == 4) if succeeds else math.isnan(row["mean_steps_to_reach"])
        assert result["collision_rate"] == (0.0 if collision_step is None else 1.0)
        assert result["final_error_mm"]["mean"] == pytest.approx(20.0, rel=1e-12)


def test_only_the_first_step_below_counts_and_the_last_value_is_final() -> None:
    """A trace that dips below 5 mm twice: steps to reach from the first dip; final error the last value, even
    though the trace was lower before (the episode did not end there)."""
    trace = list(np.array([80.0, 4.0, 9.0, 3.0, 60.0]) / 1000.0)
    result = score([episode(trace)], (5.0, 10.0, 50.0))
    steps = [row["mean_steps_to_reach"] for row in result["thresholds"]]
    assert steps == [2.0, 2.0, 2.0]
    assert result["final_error_mm"]["mean"] == pytest.approx(60.0, rel=1e-12)
    assert result["final_error_mm"]["median"] == pytest.approx(60.0, rel=1e-12)
