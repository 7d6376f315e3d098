"""Stage 3's scene reward terms (rl/scene_rewards.py) on the hand-built road of tests/pdm_scenes.py.

The road: a straight two-lane road along x, the ego's lane centred on y = 0, the drivable area
y in [-1.75, 5.25] m; speed limit 10 m/s; plans of 8 poses at 0.5 s.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from pdm_scenes import LIMIT, PLAN_T, agent, cruise, make_scene, score

from tpsdrive.rl.rewards import RewardConfig, reward
from tpsdrive.rl.scene_rewards import SceneRewards, full_reward


def scene_named(token: str, **kwargs):
    return dataclasses.replace(make_scene(**kwargs), token=token)


def drift(start: float) -> np.ndarray:
    """(8, 3) the cruise, veering right from t = start s at 1.5 m/s toward (and over) the kerb at y = -1.75."""
    plan = cruise()
    plan[:, 1] = -1.5 * np.clip(PLAN_T - start, 0.0, None)
    return plan


def as_batch(*plans: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.stack(plans)).float()[None]  # (1, G, 8, 3)


def test_drivable_is_zero_on_the_road_and_grows_the_earlier_the_plan_leaves_it():
    terms = SceneRewards([scene_named("s")])
    out = terms(["s"], as_batch(cruise(), drift(2.0), drift(0.5)))
    on_road, late, early = out["drivable"][0].tolist()
    assert on_road == 0.0
    assert 0.0 < late < early < 1.0  # graded: the fraction of the 41 simulated states off the road
    assert score(make_scene(), drift(2.0))["dac"] == 0.0  # where NAVSIM's DAC is already 0 for both


def test_pdm_term_is_one_minus_the_evaluations_pdms_of_each_plan_alone():
    terms = SceneRewards([scene_named("s")])
    plans = [cruise(), cruise(0.5 * LIMIT), drift(1.0)]  # full progress, half progress, off the road
    out = terms(["s"], as_batch(*plans))["pdm"][0]
    expected = [1.0 - score(make_scene(), p)["pdms"] for p in plans]
    assert out.tolist() == pytest.approx(expected, abs=1e-6)
    assert expected[0] == pytest.approx(0.0, abs=1e-9) and 0.0 < expected[1] < 1.0 and expected[2] == 1.0


def test_agent_boxes_are_the_scene_agents_at_the_plan_times_and_padding_is_invalid():
    car = agent("car", 20.0, 0.0, 5.0, length=4.0, width=2.0)
    terms = SceneRewards([scene_named("a", agents=[car]), scene_named("empty")])
    boxes, valid = terms.agent_boxes(["a", "empty", "no-such-token"], 8)
    assert boxes.shape == (3, 1, 8, 1, 5) and valid.shape == (3, 1, 8, 1)
    assert valid[0].all() and not valid[1:].any()
    t = torch.arange(1, 9) * 0.5
    torch.testing.assert_close(boxes[0, 0, :, 0], torch.stack([20.0 + 5.0 * t, torch.zeros(8), torch.full((8,), 4.0),
                                                              torch.full((8,), 2.0), torch.zeros(8)], -1))
    with pytest.raises(ValueError, match="reach past"):
        terms.agent_boxes(["a"], 9)


def test_full_reward_adds_each_weighted_scene_term_to_the_base_reward():
    stopped = agent("stopped", 25.0, 0.0, 0.0)
    terms = SceneRewards([scene_named("s", agents=[stopped])])
    plans = as_batch(cruise(), cruise(0.5 * LIMIT), drift(1.0))  # through the stopped car, slower, off the road
    gt = plans[:, :1]
    valid = torch.ones(1, 1, 8, dtype=torch.bool)
    cfg = RewardConfig(collision=0.5, drivable=2.0, pdm=3.0)
    total, t = full_reward(plans, gt, valid, cfg, ["s"], terms)
    base, _ = reward(plans, gt, valid, RewardConfig())
    expected = base - 0.5 * t["collision"] - 2.0 * t["drivable"] - 3.0 * t["pdm"]
    torch.testing.assert_close(total, expected)
    assert t["collision"][0, 0] > 0  # cruising at 10 m/s reaches the car at 25 m ahead within 4 s
    assert t["drivable"][0, 2] > 0 and t["drivable"][0, 0] == 0
    # a keyframe without a PDM scene: no agents, no map terms
    total_none, t_none = full_reward(plans, gt, valid, cfg, ["no-such-token"], terms)
    torch.testing.assert_close(total_none, base)
    assert not t_none["collision"].any() and not t_none["pdm"].any()
    with pytest.raises(ValueError, match="no scene was given"):
        full_reward(plans, gt, valid, cfg)
    with pytest.raises(ValueError, match="NaN"):
        terms(["s"], torch.full((1, 1, 8, 3), float("nan")))
