"""The shipped policies load, and their model cards' kinematic-mode figures reproduce from the shipped files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ippo_ctrl import Controller
from ippo_ctrl._resources import data_dir
from ippo_ctrl.policy.policy import Policy
from ippo_ctrl.training.rl.evaluate import EvalConfig, evaluate

SHIPPED = {"ur5e_reach": 16, "ur5e_reach_obstacles": 37, "ur10e_reach_obstacles": 37}


@pytest.mark.parametrize(("name", "size"), SHIPPED.items())
def test_shipped_policy_loads_and_acts(name: str, size: int) -> None:
    policy = Policy.from_pretrained(name)
    assert policy.observation_size == size and policy.action_size == 6
    action = policy.act(np.zeros(size))
    assert action.shape == (6,) and np.all(np.abs(action) <= 1.0)
    card = (data_dir("policies") / name / "MODEL_CARD.md").read_text()
    for field in ("command:", "seed:", "steps:", "wall time:", "machine:"):
        assert field in card
    assert Controller.from_pretrained(name).robot.tcp_frame == "tcp"  # trained with the 2F-140 TCP


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_model_card_figures_reproduce(name: str) -> None:
    recorded = json.loads((data_dir("policies") / name / "eval_kinematic" / "eval.json").read_text())
    policy = Policy.from_pretrained(name)
    result = evaluate(policy, EvalConfig(episodes=recorded["episodes"], env_kwargs={"mode": "kinematic"}))
    assert [r["success_rate"] for r in result["thresholds"]] == [r["success_rate"] for r in recorded["thresholds"]]
    assert result["collision_rate"] == recorded["collision_rate"]
    # Success and collisions reproduce exactly; the mean error to float rounding: a fresh install's wheels
    # (numpy, pinocchio, torch) may round a chaotic episode's last bits differently (4e-9 relative seen).
    assert result["final_error_mm"]["mean"] == pytest.approx(recorded["final_error_mm"]["mean"], rel=1e-6)
