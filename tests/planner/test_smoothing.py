"""The plan's polynomial projection (planner/smoothing.py): exact on polynomials, idempotent, drops wiggle."""

from __future__ import annotations

import pytest
import torch

from tpsdrive.planner.smoothing import polynomial_projection

DT = 0.5
T = 0.5 * torch.arange(1, 9, dtype=torch.float64)  # waypoint times (s)


def poses_of(x: torch.Tensor, y: torch.Tensor, heading: torch.Tensor | None = None) -> torch.Tensor:
    heading = torch.zeros_like(x) if heading is None else heading
    return torch.stack([x, y, heading], -1)[None]  # (1, 8, 3)


def test_a_cubic_through_the_ego_is_kept_with_its_heading():
    x, y = 8.0 * T + 0.3 * T**2 - 0.05 * T**3, 0.2 * T**2 + 0.04 * T**3
    heading = torch.atan2(0.4 * T + 0.12 * T**2, 8.0 + 0.6 * T - 0.15 * T**2)  # the velocity's direction
    out = polynomial_projection(poses_of(x, y, heading), DT, 3)[0]
    torch.testing.assert_close(out, poses_of(x, y, heading)[0], atol=1e-9, rtol=0)


def test_the_projection_is_idempotent_and_keeps_dtype_and_batch():
    g = torch.Generator().manual_seed(0)
    poses = torch.cumsum(torch.rand(5, 8, 3, generator=g) * torch.tensor([2.0, 0.3, 0.05]), 1).float()
    once = polynomial_projection(poses, DT, 3)
    assert once.shape == poses.shape and once.dtype == torch.float32
    torch.testing.assert_close(polynomial_projection(once, DT, 3), once, atol=1e-4, rtol=0)
    # each sample is projected on its own: a batch of one gives the same row
    torch.testing.assert_close(polynomial_projection(poses[2:3], DT, 3)[0], once[2], atol=1e-6, rtol=0)


def test_alternating_wiggle_is_removed():
    wiggle = 0.3 * torch.tensor([(-1.0) ** k for k in range(8)], dtype=torch.float64)
    x, y = 6.0 * T, wiggle  # straight at 6 m/s, zig-zagging +-0.3 m
    out = polynomial_projection(poses_of(x, y), DT, 3)[0]
    second_diff = lambda v: (v[2:] - 2 * v[1:-1] + v[:-2]).abs().max()  # noqa: E731
    assert second_diff(out[:, 1]) < 0.1 * second_diff(y)  # 1.2 m before
    torch.testing.assert_close(out[:, 0], x, atol=1e-9, rtol=0)  # the course along x is kept


def test_the_heading_is_the_planned_one():
    g = torch.Generator().manual_seed(1)
    poses = torch.cumsum(torch.rand(3, 8, 3, generator=g) * torch.tensor([2.0, 0.3, 0.05]), 1).double()
    torch.testing.assert_close(polynomial_projection(poses, DT, 3)[..., 2], poses[..., 2], atol=0, rtol=0)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match=r"must be \(B, T, 3\)"):
        polynomial_projection(torch.zeros(8, 3), DT, 3)
    with pytest.raises(ValueError, match="degree=9"):
        polynomial_projection(torch.zeros(1, 8, 3), DT, 9)


def test_braking_to_a_stop_never_drives_back_nor_turns_around():
    """A stop at 1.5 s: the cubic alone overshoots and comes back (x ... 6.28, 6.12, 5.84) with heading pi."""
    x = torch.tensor([2.75, 4.5, 5.25, 5.25, 5.25, 5.25, 5.25, 5.25], dtype=torch.float64)  # 6 m/s, -4 m/s^2
    out = polynomial_projection(poses_of(x, torch.zeros(8, dtype=torch.float64)), DT, 3)[0]
    steps = out[1:, 0] - out[:-1, 0]
    assert (steps >= 0).all() and out[0, 0] > 0
    assert out[-1, 0] == out[3, 0]  # the overshoot is held, not driven back
