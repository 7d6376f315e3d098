"""Stage-3 pure functions: offline reward terms, group advantages, reward weights, clipped surrogate, k3 KL."""

from __future__ import annotations

import math

import pytest
import torch

from tpsdrive.rl import (
    RewardConfig,
    clipped_ratio_loss,
    group_advantages,
    k3_kl,
    oriented_boxes_overlap,
    reward,
    reward_terms,
    reward_weights,
)

T = 8
DT = 0.5


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def straight(v: float = 4.0, heading: float = 0.0) -> torch.Tensor:
    """(T, 3) constant-velocity plan along +x: x_i = v * dt * (i + 1), so origin + poses are equally spaced."""
    x = v * DT * torch.arange(1, T + 1, dtype=torch.float64)
    return torch.stack([x, torch.zeros_like(x), torch.full_like(x, heading)], -1)


def all_valid(*shape: int) -> torch.Tensor:
    return torch.ones(*shape, T, dtype=torch.bool)


# --- group_advantages -------------------------------------------------------------------------


def test_advantages_zero_mean_unit_population_std():
    r = torch.randn(5, 6, generator=torch.Generator().manual_seed(0)) * 3 + 1
    a = group_advantages(r)
    assert a.shape == (5, 6)
    torch.testing.assert_close(a.mean(-1), torch.zeros(5), atol=1e-5, rtol=0)
    torch.testing.assert_close(a.std(-1, unbiased=False), torch.ones(5), atol=1e-5, rtol=0)


def test_advantages_exactly_zero_for_identical_group_mixed_in_batch():
    # For 7 float32 copies of this value, r - mean(r) is ~2e-7, not 0, and the naive
    # (r - mean) / (std + eps) gives -0.32 for every rollout: the guard must return exactly 0.
    r = torch.tensor([[3.495406150817871] * 7, [0.3, -1.0, 2.0, 0.5, 0.0, 1.0, 4.0]])
    a = group_advantages(r)
    assert torch.equal(a[0], torch.zeros(7))
    assert a[1].abs().max() > 0.5
    assert torch.equal(group_advantages(torch.full((2, 3), -7.3, dtype=torch.float64)), torch.zeros(2, 3,
                                                                                                   dtype=torch.float64))


def test_advantages_invariant_to_shift_and_positive_scale():
    r = torch.randn(4, 5, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    a = group_advantages(r)
    torch.testing.assert_close(group_advantages(r + 12.5), a, atol=1e-5, rtol=0)
    torch.testing.assert_close(group_advantages(r * 3.0), a, atol=1e-5, rtol=0)
    # a different shift per group too (normalisation is per group, not over the batch)
    torch.testing.assert_close(group_advantages(r + torch.arange(4.0, dtype=torch.float64)[:, None] * 10), a,
                               atol=1e-5, rtol=0)


def test_advantages_reject_bad_input():
    with pytest.raises(ValueError, match="expected \\(B, G\\)"):
        group_advantages(torch.zeros(6))
    with pytest.raises(ValueError, match="not finite"):
        group_advantages(torch.tensor([[0.0, float("nan")]]))


# --- reward_weights ---------------------------------------------------------------------------


def test_reward_weights_all_ones_for_equal_advantages():
    a = torch.tensor([[0.3] * 7, [0.0] * 7])
    torch.testing.assert_close(reward_weights(a, beta=0.37), torch.ones(2, 7), atol=1e-6, rtol=0)


def test_reward_weights_positive_mean_one_monotone():
    a = group_advantages(torch.randn(3, 6, generator=torch.Generator().manual_seed(2)))
    for beta in (0.1, 1.0, 10.0):
        w = reward_weights(a, beta)
        assert (w > 0).all()
        torch.testing.assert_close(w.mean(-1), torch.ones(3), atol=1e-5, rtol=0)
        order = a.argsort(-1)
        assert (w.gather(-1, order).diff(dim=-1) > 0).all(), "higher advantage must get a higher weight"
    # temperature: a smaller beta concentrates more weight on the best rollout
    best = a.argmax(-1, keepdim=True)
    assert (reward_weights(a, 0.1).gather(-1, best) > reward_weights(a, 1.0).gather(-1, best)).all()


@pytest.mark.parametrize("beta", [0.0, -1.0, float("nan")])
def test_reward_weights_reject_bad_beta(beta):
    with pytest.raises(ValueError, match="beta"):
        reward_weights(torch.zeros(1, 3), beta)


# --- clipped_ratio_loss -----------------------------------------------------------------------


def test_clipped_ratio_loss_hand_computed():
    eps = 0.2  # clip range [0.8, 1.2]
    ratios = torch.tensor([[1.1, 1.5, 3.0],
                           [0.5, 1.5, 0.9]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    adv = torch.tensor([1.0, -2.0], dtype=torch.float64)
    logp_old = torch.randn(2, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    logp = logp_old + ratios.log()
    # rollout 0, A = +1:
    #   r = 1.1 inside:            -min(1.1, 1.1)            = -1.1
    #   r = 1.5 above, clips:      -min(1.5, 1.2)            = -1.2   (clipped)
    #   r = 3.0 masked out
    #   mean over its 2 tokens = -2.3 / 2 = -1.15
    # rollout 1, A = -2:
    #   r = 0.5 below, clips:      -min(-1.0, 0.8 * -2 = -1.6) =  1.6   (clipped)
    #   r = 1.5 above, no clip:    -min(-3.0, 1.2 * -2 = -2.4) =  3.0   (pessimistic unclipped term)
    #   r = 0.9 inside:            -min(-1.8, -1.8)            =  1.8
    #   mean = 6.4 / 3 = 2.1333...
    # loss = (-1.15 + 6.4 / 3) / 2 = 0.491666...
    loss, stats = clipped_ratio_loss(logp, logp_old, adv, mask, eps)
    assert loss.shape == ()
    assert loss.item() == pytest.approx((-1.15 + 6.4 / 3) / 2, abs=1e-12)
    assert stats["clip_fraction"].item() == pytest.approx(2 / 5)  # 2 of the 5 masked tokens
    assert stats["ratio_mean"].item() == pytest.approx((1.1 + 1.5 + 0.5 + 1.5 + 0.9) / 5)
    # A third rollout without any masked token changes nothing (excluded from the mean, not a 0 in it).
    pad = torch.tensor([[5.0, -9.0, 40.0]], dtype=torch.float64)
    loss3, _ = clipped_ratio_loss(torch.cat([logp, pad]), torch.cat([logp_old, -pad]),
                                  torch.cat([adv, adv.new_tensor([3.0])]),
                                  torch.cat([mask, torch.zeros(1, 3, dtype=torch.bool)]), eps)
    assert loss3.item() == pytest.approx(loss.item(), abs=1e-12)


def test_clipped_ratio_loss_on_policy_value_and_gradient():
    # logp == logp_old: ratio 1, loss = -(mean over rollouts of A); rollout lengths differ (3 and 1 tokens)
    logp_old = torch.randn(2, 4, generator=torch.Generator().manual_seed(4))
    logp = logp_old.clone().requires_grad_(True)
    mask = torch.tensor([[True, True, True, False], [False, True, False, False]])
    adv = torch.tensor([0.5, -1.5])
    loss, stats = clipped_ratio_loss(logp, logp_old, adv, mask, 0.2)
    assert loss.item() == pytest.approx(-(0.5 - 1.5) / 2)
    assert stats["clip_fraction"].item() == 0.0 and stats["ratio_mean"].item() == pytest.approx(1.0)
    loss.backward()
    # d loss / d logp_rt = -A_r / (n_r * R) on masked tokens (per-sequence mean, then mean over R = 2), 0 elsewhere
    expected = torch.tensor([[-0.5 / 6, -0.5 / 6, -0.5 / 6, 0.0], [0.0, 1.5 / 2, 0.0, 0.0]])
    torch.testing.assert_close(logp.grad, expected)


def test_clipped_ratio_loss_second_inner_epoch_clips_and_stops_gradient():
    eps, lr = 0.2, 0.6
    logp_old = torch.zeros(2, 4)
    mask = torch.tensor([[True, False, False, False], [True, True, True, True]])
    adv = torch.tensor([1.0, 1.0])
    logp = logp_old.clone().requires_grad_(True)
    opt = torch.optim.SGD([logp], lr=lr)

    loss, stats = clipped_ratio_loss(logp, logp_old, adv, mask, eps)
    assert stats["clip_fraction"].item() == 0.0
    opt.zero_grad()
    loss.backward()
    opt.step()
    # step 1: grad -A / (n * R): rollout 0 moves by 0.6 * 1/2 = 0.3 (ratio e^0.3 = 1.35 > 1.2),
    #         rollout 1 by 0.6 * 1/8 = 0.075 (ratio 1.078, inside)
    torch.testing.assert_close(logp.detach()[0, 0], torch.tensor(0.3))
    torch.testing.assert_close(logp.detach()[1], torch.full((4,), 0.075))

    loss, stats = clipped_ratio_loss(logp, logp_old, adv, mask, eps)
    assert stats["clip_fraction"].item() == pytest.approx(1 / 5)
    opt.zero_grad()
    loss.backward()
    assert logp.grad[0, 0].item() == 0.0, "a clipped token must get exactly no gradient"
    torch.testing.assert_close(logp.grad[1], -torch.exp(torch.full((4,), 0.075)) / 8)
    assert (logp.grad[0, 1:] == 0).all()


def test_masked_out_padding_log_probs_leave_gradients_finite():
    # padding positions often hold -inf / huge log-probs; exp of their ratio must never enter the graph
    logp = torch.tensor([[-0.5, float("-inf"), 200.0]], requires_grad=True)
    logp_old = torch.tensor([[-0.7, float("-inf"), -200.0]])
    mask = torch.tensor([[True, False, False]])
    loss, stats = clipped_ratio_loss(logp, logp_old, torch.ones(1), mask, 0.2)
    (loss + k3_kl(logp, logp_old, mask)).backward()
    assert torch.isfinite(loss) and torch.isfinite(stats["ratio_mean"])
    assert torch.isfinite(logp.grad).all() and (logp.grad[0, 1:] == 0).all()


def test_clipped_ratio_loss_detaches_old_and_advantages_and_rejects_bad_input():
    logp_old = torch.zeros(1, 2, requires_grad=True)
    adv = torch.ones(1, requires_grad=True)
    logp = torch.full((1, 2), 0.1, requires_grad=True)
    loss, _ = clipped_ratio_loss(logp, logp_old, adv, torch.ones(1, 2, dtype=torch.bool), 0.2)
    loss.backward()
    assert logp.grad is not None and logp_old.grad is None and adv.grad is None
    with pytest.raises(ValueError, match="no token"):
        clipped_ratio_loss(logp, logp_old, adv, torch.zeros(1, 2, dtype=torch.bool), 0.2)
    with pytest.raises(ValueError, match="bool"):
        clipped_ratio_loss(logp, logp_old, adv, torch.ones(1, 2), 0.2)
    with pytest.raises(ValueError, match="one per rollout"):
        clipped_ratio_loss(logp, logp_old, torch.ones(2), torch.ones(1, 2, dtype=torch.bool), 0.2)


# --- k3_kl ------------------------------------------------------------------------------------


def test_k3_kl_hand_computed():
    ln2 = math.log(2.0)
    logp = torch.zeros(2, 3, dtype=torch.float64)
    logp_ref = torch.tensor([[ln2, -ln2, 50.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    # rollout 0: d = ln2 -> 2 - ln2 - 1 = 1 - ln2;  d = -ln2 -> 1/2 + ln2 - 1 = ln2 - 1/2;  mean = (1/2) / 2 = 0.25
    #            (the masked d = 50 would add e^50)
    # rollout 1: d = 0 -> 0
    # k3 = (0.25 + 0) / 2 = 0.125
    assert k3_kl(logp, logp_ref, mask).item() == pytest.approx(0.125, abs=1e-12)


def test_k3_kl_zero_when_equal_and_nonnegative():
    g = torch.Generator().manual_seed(5)
    logp = torch.randn(4, 6, generator=g)
    mask = torch.rand(4, 6, generator=g) > 0.3
    mask[:, 0] = True
    assert k3_kl(logp, logp.clone(), mask).item() == 0.0
    for _ in range(5):
        ref = logp + 2 * torch.randn(4, 6, generator=g)
        per_token_min = (torch.exp(ref - logp) - (ref - logp) - 1).min()
        assert per_token_min >= 0 and k3_kl(logp, ref, mask).item() > 0


def test_k3_kl_gradient_pulls_toward_reference():
    g = torch.Generator().manual_seed(6)
    ref = torch.randn(3, 5, generator=g, requires_grad=True)
    logp = (ref.detach() + torch.randn(3, 5, generator=g)).requires_grad_(True)
    mask = torch.ones(3, 5, dtype=torch.bool)
    k3_kl(logp, ref, mask).backward()
    gap = logp.detach() - ref.detach()
    assert (torch.sign(logp.grad) == torch.sign(gap)).all()  # descent moves logp toward logp_ref
    assert ref.grad is None
    assert ((logp.detach() - 0.1 * logp.grad) - ref.detach()).abs().lt(gap.abs()).all()


# --- rewards ----------------------------------------------------------------------------------


def test_reward_l2_gt_plan_and_lateral_offset():
    gt = straight()
    cfg = RewardConfig()
    assert reward_terms(gt, gt, all_valid(), cfg)["l2"].item() == 0.0
    plan = gt.clone()
    plan[:, 1] += 1.0
    plan[-2:, 0] += 30.0  # padding poses: large error, must not count
    valid = all_valid()
    valid[-2:] = False
    assert reward_terms(plan, gt, valid, cfg)["l2"].item() == pytest.approx(1.0, abs=1e-12)
    # horizon_l2 = 2: only the first two poses are read
    plan[2:, 1] += 5.0
    assert reward_terms(plan, gt, all_valid(), RewardConfig(horizon_l2=2))["l2"].item() == pytest.approx(1.0)


def test_reward_straight_constant_velocity_is_smooth():
    terms = reward_terms(straight(), straight(), all_valid(), RewardConfig())
    for k in ("jerk", "curvature", "yaw_rate", "reverse"):
        assert terms[k].item() == pytest.approx(0.0, abs=1e-12), k
    # heading 2 pi is heading 0: the wrapped difference from the prepended 0 is ~0, not 2 pi
    terms = reward_terms(straight(heading=2 * math.pi), straight(), all_valid(), RewardConfig())
    assert terms["yaw_rate"].item() == pytest.approx(0.0, abs=1e-9)


def test_reward_jerk_of_cubic_and_constant_acceleration():
    t = DT * torch.arange(1, T + 1, dtype=torch.float64)
    zeros = torch.zeros_like(t)
    cubic = torch.stack([t**3, zeros, zeros], -1)  # x = t^3 from the origin at t = 0: jerk = 6 m/s^3
    quad = torch.stack([1.5 * t**2, zeros, zeros], -1)  # constant acceleration: jerk 0
    cfg = RewardConfig()
    assert reward_terms(cubic, cubic, all_valid(), cfg)["jerk"].item() == pytest.approx(6.0, abs=1e-9)
    assert reward_terms(quad, quad, all_valid(), cfg)["jerk"].item() == pytest.approx(0.0, abs=1e-9)


def test_reward_curvature_and_yaw_rate_hand_computed():
    plan = straight(v=4.0)  # 2 m steps
    plan[:, 2] = 0.1 * torch.arange(1, T + 1, dtype=torch.float64)  # +0.1 rad per step, from 0 at t = 0
    terms = reward_terms(plan, plan, all_valid(), RewardConfig())
    assert terms["yaw_rate"].item() == pytest.approx(0.1 / DT)
    assert terms["curvature"].item() == pytest.approx(0.1 / 2.0)
    # turning in place: step length 0 is floored at 0.5 m
    plan[:, :2] = 0.0
    assert reward_terms(plan, plan, all_valid(), RewardConfig())["curvature"].item() == pytest.approx(0.1 / 0.5)


def test_reward_reverse():
    fwd = straight()  # x = 2, 4, ..., 16
    rev = fwd.clone()
    rev[-2:, 0] = torch.tensor([11.0, 9.5], dtype=torch.float64)  # 12 -> 11 -> 9.5: 1 m then 1.5 m backwards
    cfg = RewardConfig()
    assert reward_terms(fwd, fwd, all_valid(), cfg)["reverse"].item() == 0.0
    assert reward_terms(rev, fwd, all_valid(), cfg)["reverse"].item() == pytest.approx(2.5)
    # projected on the previous heading, not on x: driving left with heading +pi/2 is forward, with -pi/2 backwards
    left = torch.stack([fwd[:, 1], fwd[:, 0], torch.zeros(T, dtype=torch.float64)], -1)
    left[:, 2] = math.pi / 2  # step 1 leaves the origin at heading 0 sideways: projection 0
    assert reward_terms(left, left, all_valid(), cfg)["reverse"].item() == pytest.approx(0.0, abs=1e-12)
    left[:, 2] = -math.pi / 2  # steps 2..T go 2 m against the heading of the pose before
    assert reward_terms(left, left, all_valid(), cfg)["reverse"].item() == pytest.approx(2.0 * (T - 1))
    # moving along +x while pointing along -x (heading pi) from pose 1 on: steps 2..T are backwards
    facing_back = straight(heading=math.pi)
    assert reward_terms(facing_back, fwd, all_valid(), cfg)["reverse"].item() == pytest.approx(2.0 * (T - 1))


def test_reward_total_is_negative_weighted_sum():
    g = torch.Generator().manual_seed(7)
    plans = torch.randn(3, 4, T, 3, generator=g, dtype=torch.float64).cumsum(-2)
    gt = torch.randn(3, 1, T, 3, generator=g, dtype=torch.float64).cumsum(-2)
    cfg = RewardConfig()
    total, terms = reward(plans, gt, all_valid(3, 1), cfg)
    assert set(terms) == {"l2", "jerk", "curvature", "yaw_rate", "reverse"}
    expected = -(1.0 * terms["l2"] + 0.05 * terms["jerk"] + 0.5 * terms["curvature"] + 0.5 * terms["yaw_rate"]
                 + 2.0 * terms["reverse"])
    torch.testing.assert_close(total, expected)
    assert all((v >= 0).all() for v in terms.values()) and (total < 0).all()


def test_reward_collision_fraction():
    plan = straight()  # poses at x = 2, 4, ..., 16, 2 m apart
    boxes = torch.zeros(T, 1, 5, dtype=torch.float64)
    # a 1 m box turned 0.3 rad on pose 3 (x = 8): x extent 8 +- 0.625
    boxes[:, 0] = torch.tensor([8.0, 0.0, 1.0, 1.0, 0.3], dtype=torch.float64)
    agent_valid = torch.zeros(T, 1, dtype=torch.bool)
    agent_valid[3] = True  # ...present at step 3 only
    cfg = RewardConfig(collision=1.0)
    total, terms = reward(plan, plan, all_valid(), cfg, agent_boxes=boxes, agent_valid=agent_valid)
    assert terms["collision"].item() == pytest.approx(1 / T)
    torch.testing.assert_close(total, -(terms["l2"] + 0.05 * terms["jerk"] + 0.5 * terms["curvature"]
                                        + 0.5 * terms["yaw_rate"] + 2.0 * terms["reverse"] + terms["collision"]))
    beside = plan.clone()
    beside[:, 1] = 10.0
    assert reward_terms(beside, plan, all_valid(), cfg, boxes, agent_valid)["collision"].item() == 0.0
    # the box present at every step: the ego box (half-length 2.042 m) centred on poses 2 and 4 (x = 6, 10)
    # reaches it too, the ones on x = 4 and 12 do not
    assert reward_terms(plan, plan, all_valid(), cfg, boxes, torch.ones(T, 1, dtype=torch.bool)
                        )["collision"].item() == pytest.approx(3 / T)
    with pytest.raises(ValueError, match="agent_boxes"):
        reward_terms(plan, plan, all_valid(), cfg)


def test_oriented_boxes_overlap_uses_the_rotated_axes():
    ego = torch.tensor([0.0, 0.0, 4.084, 1.85, 0.0], dtype=torch.float64)  # corner at (2.042, 0.925)
    # a 1 m square turned 45 deg off that corner, centre at corner + (0.6, 0.6): its axis-aligned bounds
    # (half-size 0.707) overlap the ego box, but along its own axis (1, 1)/sqrt2 the half-extents
    # 2.098 (ego) + 0.5 < 2.947 (centre distance) separate them; at corner + (0.25, 0.25) 2.452 < 2.598
    far = torch.tensor([2.642, 1.525, 1.0, 1.0, math.pi / 4], dtype=torch.float64)
    near = torch.tensor([2.292, 1.175, 1.0, 1.0, math.pi / 4], dtype=torch.float64)
    assert not oriented_boxes_overlap(ego, far)
    assert oriented_boxes_overlap(ego, near)
    assert oriented_boxes_overlap(far, near)  # symmetric use, same shapes
    # rotating the ego 90 deg makes a box 1.5 m ahead of its centre miss it (ego half-width 0.925 + 0.5 < 1.5)
    ahead = torch.tensor([1.5, 0.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    assert oriented_boxes_overlap(ego, ahead)
    assert not oriented_boxes_overlap(ego.clone().index_fill_(0, torch.tensor([4]), math.pi / 2), ahead)


def test_reward_broadcasts_gt_over_group():
    g = torch.Generator().manual_seed(8)
    b, grp = 2, 3
    plans = torch.randn(b, grp, T, 3, generator=g).cumsum(-2)
    gt = torch.randn(b, 1, T, 3, generator=g).cumsum(-2)
    valid = torch.rand(b, 1, T, generator=g) > 0.2
    total, terms = reward(plans, gt, valid, RewardConfig())
    assert total.shape == (b, grp) and all(v.shape == (b, grp) for v in terms.values())
    for i in range(b):
        for j in range(grp):
            one, _ = reward(plans[i, j], gt[i, 0], valid[i, 0], RewardConfig())
            torch.testing.assert_close(total[i, j], one)
    # an identical rollout in every group slot gives an identical reward, so zero advantages
    same = plans[:, :1].expand(b, grp, T, 3)
    assert torch.equal(group_advantages(reward(same, gt, valid, RewardConfig())[0]), torch.zeros(b, grp))


def test_reward_rejects_non_finite_plans_and_bad_config():
    plans = straight().expand(4, T, 3).clone()
    plans[2, 5, 1] = float("nan")
    with pytest.raises(ValueError, match="1 of 4 plans are not finite") as err:
        reward(plans, straight(), all_valid(), RewardConfig())
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="jerk"):
        RewardConfig(jerk=-1.0)
    with pytest.raises(ValueError, match="dt"):
        RewardConfig(dt=0.0)
    with pytest.raises(ValueError, match="l2"):
        RewardConfig(l2=float("inf"))
    with pytest.raises(ValueError, match="broadcast"):
        reward(torch.zeros(2, 3, T, 3), torch.zeros(4, 1, T, 3), torch.ones(4, 1, T, dtype=torch.bool), RewardConfig())
