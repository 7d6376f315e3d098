"""Diffusion planner (paper Sec. 3.3 "Action Generation", Eq. 5): loss, sampling invariants, checkpoints.

Every model here is tiny (d_model 64, 2 layers) and runs on one thread: at these sizes one
thread is faster than two and immune to oversubscription under `pytest -n 2`.
"""

from __future__ import annotations

import math
import time
import dataclasses
from dataclasses import dataclass

import pytest
import torch

from tpsdrive.config import build, to_dict
from tpsdrive.keys import OUT_LOSS, OUT_PER_SAMPLE_LOSS
from tpsdrive.planner import DiffusionPlanner, PlannerConfig, TrajectoryNormalizer, features_to_poses, poses_to_features

COND_DIM = 16
SEQ = 6  # condition length S
T = 8  # poses


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread


def tiny_config(**kw) -> PlannerConfig:
    return PlannerConfig(**{"cond_dim": COND_DIM, "d_model": 64, "n_layers": 2, "n_heads": 4, "dropout": 0.0, **kw})


def arcs(speed: torch.Tensor, yaw_rate: torch.Tensor) -> torch.Tensor:
    """(N,) m/s and rad/s -> (N, 8, 3) constant-speed, constant-yaw-rate poses at 0.5 s, ego frame."""
    heading = yaw_rate[:, None] * 0.5 * torch.arange(1, T + 1)  # (N, T)
    mid = heading - yaw_rate[:, None] * 0.25  # heading at the middle of each 0.5 s step
    x = torch.cumsum(speed[:, None] * 0.5 * torch.cos(mid), dim=1)
    y = torch.cumsum(speed[:, None] * 0.5 * torch.sin(mid), dim=1)
    return torch.stack([x, y, heading], dim=-1)


def condition(n: int, seed: int, pad_from: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, S, COND_DIM) random hidden states and (n, S) bool mask; odd rows padded from `pad_from`."""
    cond = torch.randn(n, SEQ, COND_DIM, generator=torch.Generator().manual_seed(seed))
    mask = torch.ones(n, SEQ, dtype=torch.bool)
    if pad_from is not None:
        mask[1::2, pad_from:] = False
    return cond, mask


def fitted_planner(seed: int = 0, **kw) -> DiffusionPlanner:
    torch.manual_seed(seed)
    planner = DiffusionPlanner(tiny_config(**kw))
    return planner.fit_normalizer(arcs(torch.linspace(2, 12, 16), torch.linspace(-0.3, 0.3, 16)))


def mean_l2(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, T, 3) x2 -> (N,) mean over the poses of the position error, metres."""
    return (a[..., :2] - b[..., :2]).norm(dim=-1).mean(dim=-1)


# --- a planner trained on a fixed batch: 4 (condition, trajectory) pairs -------------------------
N_PAIRS = 4


@dataclass
class Trained:
    planner: DiffusionPlanner
    cond: torch.Tensor  # (4, S, COND_DIM)
    mask: torch.Tensor  # (4, S)
    trajectories: torch.Tensor  # (4, 8, 3)
    loss_before: float  # loss on a fixed probe (noise, timesteps) before training
    loss_after: float
    seconds: float


def train_on_fixed_batch(prediction_type: str, steps: int, repeats: int, lr: float) -> Trained:
    """Adam on the 4 pairs, each repeated `repeats` times per step with fresh noise and timesteps."""
    torch.manual_seed(0)
    trajectories = arcs(torch.tensor([4.0, 6.0, 8.0, 10.0]), torch.tensor([-0.25, 0.25, -0.08, 0.08]))
    cond, mask = condition(N_PAIRS, seed=1, pad_from=4)
    planner = DiffusionPlanner(tiny_config(prediction_type=prediction_type)).fit_normalizer(trajectories)
    c, m, x = cond.repeat(repeats, 1, 1), mask.repeat(repeats, 1), trajectories.repeat(repeats, 1, 1)
    probe = torch.Generator().manual_seed(2)
    probe_noise = torch.randn(len(x), T, 4, generator=probe)
    probe_steps = torch.randint(0, planner.config.num_train_timesteps, (len(x),), generator=probe)

    def probe_loss() -> float:
        with torch.no_grad():
            return planner(c, m, x, noise=probe_noise, timesteps=probe_steps)[OUT_LOSS].item()

    before = probe_loss()
    opt = torch.optim.Adam(planner.parameters(), lr=lr, foreach=True)
    gen = torch.Generator().manual_seed(3)
    start = time.perf_counter()
    for _ in range(steps):
        loss = planner(c, m, x, generator=gen)[OUT_LOSS]
        opt.zero_grad()
        loss.backward()
        opt.step()
    seconds = time.perf_counter() - start
    return Trained(planner.eval(), cond, mask, trajectories, before, probe_loss(), seconds)


@pytest.fixture(scope="module")
def trained_epsilon() -> Trained:
    """The default (paper) parameterisation: the network predicts the noise."""
    return train_on_fixed_batch("epsilon", steps=300, repeats=8, lr=2e-3)


@pytest.fixture(scope="module")
def trained_sample() -> Trained:
    """The network predicts tau^0: the same data fits far faster (see the test below)."""
    return train_on_fixed_batch("sample", steps=200, repeats=4, lr=3e-3)


def spread(trajectories: torch.Tensor) -> float:
    """Mean distance of the poses to the mean trajectory: the error of a model that ignores f_t."""
    return mean_l2(trajectories, trajectories.mean(dim=0, keepdim=True).expand_as(trajectories)).mean().item()


def sample_errors(t: Trained, seeds: int = 4, **kw) -> torch.Tensor:
    """(seeds, 4) mean L2 of samples (fresh noise per seed) to the training trajectories, metres."""
    return torch.stack([mean_l2(t.planner.sample(t.cond, t.mask, generator=torch.Generator().manual_seed(s), **kw),
                                t.trajectories) for s in range(seeds)])


def test_denoising_loss_decreases_on_a_fixed_batch(trained_epsilon):
    # measured: probe loss 1.38 -> 0.05 (epsilon, 300 Adam steps of batch 32)
    t = trained_epsilon
    assert t.loss_after < 0.15 * t.loss_before, (t.loss_before, t.loss_after, t.seconds)


def test_epsilon_samples_follow_their_condition(trained_epsilon):
    # measured: DDIM-10 mean L2 1.08 m (max 3.6 m), DDPM-100 0.51 m, against a spread of 6.0 m.
    # Epsilon prediction needs ~1000 such steps for ~0.4 m with DDIM: its loss is dominated by
    # the low-noise steps, the ones that matter least for where a sample lands.
    t = trained_epsilon
    s = spread(t.trajectories)
    assert sample_errors(t).mean() < 0.4 * s
    assert sample_errors(t, seeds=2, scheduler="ddpm").mean() < 0.2 * s


def test_ddim_samples_land_on_the_training_trajectories(trained_sample):
    # measured: probe loss 0.76 -> 0.0005, DDIM-10 mean L2 0.17 m (max 0.34 m), spread 6.0 m
    t = trained_sample
    assert t.loss_after < 0.05 * t.loss_before
    err = sample_errors(t)
    assert err.mean() < 0.1 * spread(t.trajectories), err
    heading_err = t.planner.sample(t.cond, t.mask, generator=torch.Generator().manual_seed(0))[..., 2] - t.trajectories[..., 2]
    assert heading_err.abs().max() < 0.1  # rad


def test_conditioning_tells_trajectories_apart(trained_sample):
    t = trained_sample
    for order in (torch.arange(N_PAIRS), torch.tensor([1, 0, 3, 2])):  # swapped conditions swap the plans
        samples = t.planner.sample(t.cond[order], t.mask[order], generator=torch.Generator().manual_seed(9))
        dist = mean_l2(samples[:, None].expand(-1, N_PAIRS, -1, -1),
                       t.trajectories[None].expand(N_PAIRS, -1, -1, -1))  # (sample, trajectory)
        assert torch.equal(dist.argmin(dim=1), order)
        own = dist[torch.arange(N_PAIRS), order]
        others = dist.masked_fill(torch.nn.functional.one_hot(order, N_PAIRS).bool(), math.inf).amin(dim=1)
        assert (own < 0.25 * others).all(), (own, others)


# --- invariants of sampling ------------------------------------------------------------------------
def test_padded_condition_positions_do_not_affect_samples():
    planner = fitted_planner().eval()
    cond, mask = condition(4, seed=5, pad_from=3)
    noise = torch.randn(4, T, 4, generator=torch.Generator().manual_seed(6))
    ref = planner.sample(cond, mask, noise=noise)
    junk = cond.clone()
    junk[~mask] = 1e4 * torch.randn(int((~mask).sum()), COND_DIM)
    junk[1, -1] = float("nan")  # even NaN padding cannot leak
    assert torch.equal(planner.sample(junk, mask, noise=noise), ref)
    # padded == unpadded: a padded row gives what the row alone, truncated, gives
    alone = planner.sample(cond[1:2, :3], mask[1:2, :3], noise=noise[1:2])
    torch.testing.assert_close(alone, ref[1:2], atol=1e-5, rtol=1e-5)
    # and the real positions do matter
    real = cond.clone()
    real[1, 0] += 1.0
    assert not torch.allclose(planner.sample(real, mask, noise=noise)[1], ref[1])


def test_fixed_noise_gives_identical_samples_and_seeds_differ_when_stochastic():
    planner = fitted_planner().eval()
    cond, mask = condition(3, seed=7, pad_from=4)
    noise = torch.randn(3, T, 4, generator=torch.Generator().manual_seed(8))

    def run(seed=None, **kw):
        gen = None if seed is None else torch.Generator().manual_seed(seed)
        return planner.sample(cond, mask, generator=gen, **kw)

    ddim = run(noise=noise)
    assert ddim.shape == (3, T, 3) and torch.isfinite(ddim).all()
    assert ddim[..., 2].abs().max() <= math.pi
    assert torch.equal(run(noise=noise), ddim)
    assert torch.equal(run(seed=1, noise=noise), ddim)  # eta = 0: the generator has nothing left to draw
    assert torch.equal(run(seed=4), run(seed=4))
    assert not torch.allclose(run(seed=4), run(seed=5))
    # stochastic DDIM: same initial noise, the per-step noise comes from the generator
    assert torch.equal(run(seed=1, noise=noise, eta=1.0), run(seed=1, noise=noise, eta=1.0))
    assert not torch.allclose(run(seed=1, noise=noise, eta=1.0), run(seed=2, noise=noise, eta=1.0))
    # DDPM ancestral sampling
    ddpm = {"scheduler": "ddpm", "num_inference_steps": 20}
    assert torch.equal(run(seed=3, **ddpm), run(seed=3, **ddpm))
    assert not torch.allclose(run(seed=3, noise=noise, **ddpm), run(seed=4, noise=noise, **ddpm))
    assert run(seed=3, scheduler="ddpm").shape == (3, T, 3)  # all K = 100 steps


def test_sampling_runs_without_dropout_and_restores_the_mode():
    planner = fitted_planner(dropout=0.5).train()
    cond, mask = condition(2, seed=3)
    noise = torch.randn(2, T, 4, generator=torch.Generator().manual_seed(0))
    assert torch.equal(planner.sample(cond, mask, noise=noise), planner.sample(cond, mask, noise=noise))
    assert planner.training and planner.denoiser.training


# --- the loss ---------------------------------------------------------------------------------------
def loss_inputs(b: int = 4) -> dict:
    cond, mask = condition(b, seed=11, pad_from=4)
    gen = torch.Generator().manual_seed(12)
    return {"cond": cond, "cond_mask": mask, "trajectory": arcs(torch.rand(b, generator=gen) * 10, torch.zeros(b)),
            "noise": torch.randn(b, T, 4, generator=gen), "timesteps": torch.randint(0, 100, (b,), generator=gen)}


def test_loss_shapes_weights_and_determinism():
    planner = fitted_planner()
    inputs = loss_inputs()
    before = {k: v.clone() for k, v in inputs.items()}
    out = planner(**inputs)
    assert set(out) == {OUT_LOSS, OUT_PER_SAMPLE_LOSS}
    assert out[OUT_PER_SAMPLE_LOSS].shape == (4,) and out[OUT_LOSS].shape == ()
    assert torch.equal(out[OUT_LOSS], out[OUT_PER_SAMPLE_LOSS].mean())
    assert torch.equal(planner(**inputs, weights=torch.ones(4))[OUT_LOSS], out[OUT_LOSS])  # bit-equal
    w = torch.tensor([2.0, 0.0, 1.0, 0.5])
    weighted = planner(**inputs, weights=w)
    assert torch.equal(weighted[OUT_PER_SAMPLE_LOSS], out[OUT_PER_SAMPLE_LOSS])  # per-sample stays unweighted
    torch.testing.assert_close(weighted[OUT_LOSS], (w * out[OUT_PER_SAMPLE_LOSS]).mean())
    assert all(torch.equal(inputs[k], before[k]) for k in inputs)  # forward leaves the batch untouched
    # drawn noise / timesteps: reproducible from the generator
    draw = {k: inputs[k] for k in ("cond", "cond_mask", "trajectory")}
    a = planner(**draw, generator=torch.Generator().manual_seed(0))[OUT_LOSS]
    assert torch.equal(a, planner(**draw, generator=torch.Generator().manual_seed(0))[OUT_LOSS])
    assert not torch.equal(a, planner(**draw, generator=torch.Generator().manual_seed(1))[OUT_LOSS])


def test_invalid_poses_are_left_out_of_the_loss():
    planner = fitted_planner()  # epsilon: the target is the noise
    inputs = loss_inputs()
    valid = torch.ones(4, T, dtype=torch.bool)
    valid[0, 5:] = False
    valid[2, 1:] = False
    seen = []
    planner.denoiser.register_forward_hook(lambda module, args, out: seen.append(out.detach()))
    per_sample = planner(**inputs, valid=valid)[OUT_PER_SAMPLE_LOSS]
    err = (seen[0] - inputs["noise"]).square()  # (B, T, 4)
    expected = torch.stack([err[i][valid[i]].mean() for i in range(4)])
    torch.testing.assert_close(per_sample, expected)
    all_valid = planner(**inputs, valid=torch.ones(4, T, dtype=torch.bool))[OUT_PER_SAMPLE_LOSS]
    torch.testing.assert_close(all_valid, planner(**inputs)[OUT_PER_SAMPLE_LOSS])


@pytest.mark.parametrize("detach", [True, False])
def test_detach_condition_stops_gradients_at_the_vlm(detach):
    planner = fitted_planner(detach_condition=detach)
    inputs = loss_inputs()
    cond = inputs.pop("cond").requires_grad_(True)
    planner(cond, **inputs)[OUT_LOSS].backward()
    assert all(p.grad is not None for p in planner.parameters())
    if detach:
        assert cond.grad is None
    else:
        mask = inputs["cond_mask"]
        assert cond.grad[mask].abs().sum() > 0
        assert torch.equal(cond.grad[~mask], torch.zeros_like(cond.grad[~mask]))  # padding gets none


# --- representation and normalisation --------------------------------------------------------------
def test_pose_features_round_trip_and_are_continuous_across_pi():
    poses = torch.tensor([[[1.0, 2.0, math.pi - 1e-3], [3.0, -1.0, -math.pi + 1e-3], [0.0, 0.0, 0.3]]])
    feats = poses_to_features(poses)
    assert feats.shape == (1, 3, 4)
    torch.testing.assert_close(features_to_poses(feats), poses)
    assert (feats[0, 0, 2:] - feats[0, 1, 2:]).norm() < 3e-3  # 2e-3 rad apart, not 2 pi
    torch.testing.assert_close(features_to_poses(2.5 * feats)[..., 2], poses[..., 2])  # (cos, sin) need not be unit


def test_normalizer_round_trip_range_and_constant_dimensions():
    gen = torch.Generator().manual_seed(0)
    data = torch.randn(50, T, 4, generator=gen) * torch.tensor([10.0, 2.0, 0.1, 0.1]) + 3.0
    data[:, :, 3] = 0.0  # a dimension that never varies
    norm = TrajectoryNormalizer(T, 4).fit(data)
    y = norm.normalize(data)
    torch.testing.assert_close(y[..., :3].amin(dim=0), -torch.ones(T, 3))
    torch.testing.assert_close(y[..., :3].amax(dim=0), torch.ones(T, 3))
    assert torch.equal(y[..., 3], torch.zeros(50, T))
    torch.testing.assert_close(norm.unnormalize(y), data, atol=1e-6, rtol=1e-6)
    z = torch.randn(7, T, 4, generator=gen)
    torch.testing.assert_close(norm.normalize(norm.unnormalize(z)), z, atol=1e-6, rtol=1e-6)
    assert set(norm.state_dict()) == {"data_min", "data_max", "fitted"}


def test_unfitted_normalizer_refuses_to_work():
    norm = TrajectoryNormalizer(T, 4)
    for fn in (norm.normalize, norm.unnormalize):
        with pytest.raises(RuntimeError, match="not fitted") as e:
            fn(torch.zeros(1, T, 4))
        assert "\n" not in str(e.value)
    planner = DiffusionPlanner(tiny_config())
    cond, mask = condition(1, seed=0)
    with pytest.raises(RuntimeError, match="not fitted"):
        planner.sample(cond, mask)
    with pytest.raises(RuntimeError, match="not fitted"):
        planner(cond, mask, torch.zeros(1, T, 3))
    with pytest.raises(ValueError, match=r"\(N >= 1, 8, 4\)"):
        norm.fit(torch.zeros(3, T, 3))


# --- checkpoints, config, schedulers ---------------------------------------------------------------
def test_save_load_round_trip_reproduces_samples(tmp_path):
    planner = fitted_planner(prediction_type="sample", num_inference_steps=5)
    with torch.no_grad():  # make the weights something other than the init
        for p in planner.parameters():
            p.add_(0.01 * torch.randn_like(p))
    planner.save_pretrained(tmp_path / "planner")
    loaded = DiffusionPlanner.from_pretrained(tmp_path / "planner")
    assert loaded.config == planner.config and not loaded.training
    assert loaded.normalizer.is_fitted
    state = planner.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in loaded.state_dict().items())
    cond, mask = condition(3, seed=2, pad_from=2)
    planner.eval()
    for eta in (0.0, 0.7):
        a = loaded.sample(cond, mask, generator=torch.Generator().manual_seed(0), eta=eta)
        assert torch.equal(a, planner.sample(cond, mask, generator=torch.Generator().manual_seed(0), eta=eta))


def test_schedulers_share_one_noise_schedule():
    planner = DiffusionPlanner(tiny_config(num_train_timesteps=50, num_inference_steps=5))
    ddpm, ddim = planner.noise_scheduler, planner.inference_scheduler
    assert torch.equal(ddpm.alphas_cumprod, ddim.alphas_cumprod)
    for key in ("num_train_timesteps", "beta_schedule", "prediction_type", "clip_sample", "clip_sample_range",
                "timestep_spacing"):
        assert ddpm.config[key] == ddim.config[key] == getattr(planner.config, key)
    ddim.set_timesteps(5)
    assert ddim.timesteps.tolist() == [49, 39, 29, 19, 9]  # "trailing": the first step is pure noise


def test_config_round_trips_through_plain_data():
    cfg = tiny_config(eta=0.3, detach_condition=False)
    assert build(PlannerConfig, to_dict(cfg)) == cfg


@pytest.mark.parametrize("field, value", [
    ("d_model", 0), ("n_heads", 5), ("num_inference_steps", 101), ("num_train_timesteps", 0), ("dropout", 1.0),
    ("beta_schedule", "cosine"), ("prediction_type", "v"), ("clip_sample_range", 0.0), ("eta", 1.5),
    ("timestep_spacing", "uniform"), ("horizon", 0), ("cond_dim", 2.5), ("beta_end", 1e-5),
])
def test_config_rejects_bad_values_and_names_them(field, value):
    with pytest.raises(ValueError, match=field):
        tiny_config(**{field: value})


def test_bad_inputs_fail_with_one_line_errors():
    planner = fitted_planner()
    cond, mask = condition(2, seed=0)
    traj = torch.zeros(2, T, 3)
    cases = [
        (lambda: planner.sample(cond[..., :5], mask), "cond must be"),
        (lambda: planner.sample(cond, mask[:, :3]), "cond_mask must be"),
        (lambda: planner.sample(cond, torch.zeros_like(mask)), "hold no real position"),
        (lambda: planner.sample(cond, mask, noise=torch.zeros(2, T, 3)), "noise must be"),
        (lambda: planner.sample(cond, mask, scheduler="euler"), "scheduler"),
        (lambda: planner.sample(cond, mask, scheduler="ddpm", eta=0.5), "DDIM only"),
        (lambda: planner.sample(cond, mask, num_inference_steps=101), "num_inference_steps"),
        (lambda: planner.sample(cond, mask, num_inference_steps=0), "num_inference_steps"),
        (lambda: planner(cond, mask, traj[:1]), "trajectory must be"),
        (lambda: planner(cond, mask, traj, timesteps=torch.tensor([0, 100])), "timesteps must lie"),
        (lambda: planner(cond, mask, traj, weights=torch.ones(3)), "weights must be"),
        (lambda: planner(cond, mask, traj, valid=torch.ones(2, 6, dtype=torch.bool)), "valid must be"),
    ]
    for call, match in cases:
        with pytest.raises(ValueError, match=match) as e:
            call()
        assert "\n" not in str(e.value)


# --- the ego-status token (TPS-Drive*) and several noisings per step -------------------------------
def ego_vectors(speed: torch.Tensor) -> torch.Tensor:
    """(N,) m/s -> (N, 5) kinematics (vx = speed, the rest 0)."""
    return torch.stack([speed, *[torch.zeros_like(speed)] * 4], 1)


def test_noise_samples_average_m_independent_noisings():
    """train_noise_samples = m: the per-sample loss is the mean of m single-noising losses (rows j B + i)."""
    one = fitted_planner(seed=3)
    many = DiffusionPlanner(tiny_config(train_noise_samples=3))
    many.load_state_dict(one.state_dict())
    x = loss_inputs(4)
    gen = torch.Generator().manual_seed(5)
    noise, steps = torch.randn(12, T, 4, generator=gen), torch.randint(0, 100, (12,), generator=gen)
    got = many(x["cond"], x["cond_mask"], x["trajectory"], noise=noise, timesteps=steps)[OUT_PER_SAMPLE_LOSS]
    want = torch.stack([one(x["cond"], x["cond_mask"], x["trajectory"], noise=noise[j * 4:(j + 1) * 4],
                            timesteps=steps[j * 4:(j + 1) * 4])[OUT_PER_SAMPLE_LOSS] for j in range(3)]).mean(0)
    torch.testing.assert_close(got, want)
    with pytest.raises(ValueError, match=r"noise must be \(12, 8, 4\)"):
        many(x["cond"], x["cond_mask"], x["trajectory"], noise=x["noise"], timesteps=steps)


def test_ego_token_is_fitted_saved_required_and_reaches_the_output(tmp_path):
    speed = torch.linspace(2, 12, 16)
    planner = DiffusionPlanner(tiny_config(ego_dim=5)).fit_normalizer(arcs(speed, torch.zeros(16)), ego=ego_vectors(speed))
    torch.testing.assert_close(planner.ego_mean, ego_vectors(speed).mean(0))
    assert float(planner.ego_std[0]) == pytest.approx(float(speed.std(unbiased=False)), rel=1e-5)
    assert float(planner.ego_std[1]) == pytest.approx(1e-3)  # constant inputs: the floor, not a division by 0
    cond, mask = condition(2, seed=4)
    noise = torch.randn(2, T, 4, generator=torch.Generator().manual_seed(0))
    slow = planner.sample(cond, mask, noise=noise, ego=ego_vectors(torch.tensor([2.0, 2.0])))
    fast = planner.sample(cond, mask, noise=noise, ego=ego_vectors(torch.tensor([12.0, 12.0])))
    assert not torch.allclose(slow, fast)  # the same f_t and noise, another speed: another plan
    planner.save_pretrained(tmp_path / "p")
    loaded = DiffusionPlanner.from_pretrained(tmp_path / "p")
    torch.testing.assert_close(loaded.ego_std, planner.ego_std)
    assert torch.equal(loaded.sample(cond, mask, noise=noise, ego=ego_vectors(torch.tensor([2.0, 2.0]))), slow)
    with pytest.raises(ValueError, match="reads the ego status"):
        planner.sample(cond, mask, noise=noise)
    with pytest.raises(ValueError, match=r"rows \[1\] are not finite"):
        planner.sample(cond, mask, noise=noise, ego=torch.tensor([[1.0, 0, 0, 0, 0], [float("nan"), 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="needs the training kinematics"):
        DiffusionPlanner(tiny_config(ego_dim=5)).fit_normalizer(arcs(speed, torch.zeros(16)))
    with pytest.raises(ValueError, match="ego_dim=0"):
        fitted_planner().sample(cond, mask, noise=noise, ego=ego_vectors(torch.tensor([2.0, 2.0])))


def test_ego_token_lets_one_condition_plan_many_speeds():
    """With f_t identical for every sample, only the ego token tells a 3 m/s plan from a 11 m/s one."""
    torch.manual_seed(0)
    speed = torch.tensor([3.0, 5.0, 7.0, 9.0, 11.0])
    traj = arcs(speed, torch.zeros(5))
    cond, mask = condition(1, seed=6)
    cond, mask = cond.expand(5, -1, -1), mask.expand(5, -1)
    planner = DiffusionPlanner(tiny_config(ego_dim=5, prediction_type="sample", train_noise_samples=8))
    planner.fit_normalizer(traj, ego=ego_vectors(speed))
    opt = torch.optim.Adam(planner.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(150):
        loss = planner(cond, mask, traj, generator=gen, ego=ego_vectors(speed))[OUT_LOSS]
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = planner.sample(cond, mask, noise=torch.randn(5, T, 4, generator=gen), ego=ego_vectors(speed))
    err = mean_l2(out, traj)
    spread_of_targets = mean_l2(traj, traj.mean(0, keepdim=True).expand_as(traj))  # the best plan blind to speed
    assert float(err.mean()) < 0.25 * float(spread_of_targets.mean()), (err, spread_of_targets)


def test_command_token_lets_one_condition_plan_left_straight_and_right(tmp_path):
    """With f_t identical for every sample, only the command token tells the left turn from the right one:
    trained on (left, straight, right) = (+0.3, 0, -0.3) rad/s arcs, each command plans its own turn."""
    torch.manual_seed(0)
    yaw_rate = torch.tensor([0.0, 0.3, -0.3])  # COMMANDS order: straight, left, right
    traj = arcs(torch.full((3,), 8.0), yaw_rate)
    command = torch.tensor([0, 1, 2])
    cond, mask = condition(1, seed=6)
    cond, mask = cond.expand(3, -1, -1), mask.expand(3, -1)
    planner = DiffusionPlanner(tiny_config(num_commands=3, prediction_type="sample", train_noise_samples=8))
    planner.fit_normalizer(traj)
    opt = torch.optim.Adam(planner.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(150):
        loss = planner(cond, mask, traj, generator=gen, command=command)[OUT_LOSS]
        opt.zero_grad()
        loss.backward()
        opt.step()
    noise = torch.zeros(3, T, 4)
    out = planner.sample(cond, mask, noise=noise, command=command)
    assert out[1, -1, 1] > 2.0 and out[2, -1, 1] < -2.0 and abs(float(out[0, -1, 1])) < 1.0, out[:, -1]
    assert float(mean_l2(out, traj).max()) < 0.5
    planner.save_pretrained(tmp_path / "p")  # the embedding table is saved with the weights
    assert torch.equal(DiffusionPlanner.from_pretrained(tmp_path / "p").sample(cond, mask, noise=noise, command=command), out)
    with pytest.raises(ValueError, match="reads the navigation command"):
        planner.sample(cond, mask, noise=noise)
    with pytest.raises(ValueError, match=r"command ids \[0, 3\] must lie in \[0, 3\)"):
        planner.sample(cond, mask, noise=noise, command=torch.tensor([0, 3, 0]))
    with pytest.raises(ValueError, match=r"command must be \(3,\) integer"):
        planner.sample(cond, mask, noise=noise, command=torch.tensor([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="num_commands=0"):
        fitted_planner().sample(cond, mask, noise=noise, command=command)


# --- the memory layout (cells and segments), world pooling, the ego-status prior ---------------------
GRID = (4, 4)  # 16 world cells at the head of f_t


def layout_inputs(b: int = 2, scene: int = 3, action: int = 2, seed: int = 0):
    """f_t = [16 world cells, `scene` scene states, `action` action states] (b, S, COND_DIM), mask, segments."""
    from tpsdrive.planner import SEGMENT_ACTION, SEGMENT_SCENE, SEGMENT_WORLD

    n = GRID[0] * GRID[1]
    cond = torch.randn(b, n + scene + action, COND_DIM, generator=torch.Generator().manual_seed(seed))
    mask = torch.ones(b, n + scene + action, dtype=torch.bool)
    segments = torch.tensor([SEGMENT_WORLD] * n + [SEGMENT_SCENE] * scene + [SEGMENT_ACTION] * action).expand(b, -1)
    return cond, mask, segments


@pytest.mark.parametrize("pool", [1, 2])
def test_permuting_world_states_changes_the_plan(pool):
    """With the layout, the planner knows which cell a state is from: the same states in another order
    plan differently; without it (the paper's unordered set) the order cannot matter."""
    cond, mask, seg = layout_inputs()
    noise = torch.randn(2, T, 4, generator=torch.Generator().manual_seed(1))
    perm = torch.cat([torch.randperm(16, generator=torch.Generator().manual_seed(2)), torch.arange(16, 21)])
    aware = fitted_planner(grid=GRID, world_pool=pool)
    a, b = (aware.sample(c, mask, noise=noise, segments=seg) for c in (cond, cond[:, perm]))
    assert (a - b).abs().max() > 1e-4
    blind = fitted_planner()
    a, b = (blind.sample(c, mask, noise=noise) for c in (cond, cond[:, perm]))
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    memory, m = aware.denoiser.encode_condition(cond, mask, seg)
    assert memory.shape[1] == 16 // pool ** 2 + 5 and m.shape == memory.shape[:2]


def test_segments_tell_scene_from_action_and_are_required():
    cond, mask, seg = layout_inputs()
    planner = fitted_planner(grid=GRID)
    noise = torch.randn(2, T, 4, generator=torch.Generator().manual_seed(1))
    swapped = seg.clone()
    swapped[:, 16:] = seg[:, 16:].flip(1)  # the same states, scene and action labels exchanged
    assert (planner.sample(cond, mask, noise=noise, segments=seg)
            - planner.sample(cond, mask, noise=noise, segments=swapped)).abs().max() > 1e-5
    with pytest.raises(ValueError, match="pass segments"):
        planner.sample(cond, mask, noise=noise)
    bad = seg.clone()
    bad[:, 3] = 1  # a scene label among the world cells
    with pytest.raises(ValueError, match="first 16 rows of f_t must be the world cells"):
        planner.sample(cond, mask, noise=noise, segments=bad)
    with pytest.raises(ValueError, match="must divide both sides"):
        tiny_config(grid=(5, 5), world_pool=2)


def test_cv_yaw_rate_prior_is_the_baseline_and_the_planner_denoises_the_residual_to_it():
    import numpy as np

    from tpsdrive.planner.kinematic import constant_velocity_yaw_rate_batch
    from tpsdrive.planner.prior import cv_yaw_rate_prior, from_residual, to_residual

    ego = torch.tensor([[8.0, 0.2, 0.5, 0.0, 0.15], [3.0, 0.0, -1.0, 0.0, -0.4], [0.0, 0.0, 0.0, 0.0, 0.0]])
    prior = cv_yaw_rate_prior(ego, T)  # (3, 8, 3)
    want = constant_velocity_yaw_rate_batch(ego[:, :2].double().numpy(), ego[:, 4].double().numpy(), steps=T)
    np.testing.assert_allclose(prior[..., :2].numpy(), want, atol=1e-5)
    torch.testing.assert_close(prior[:, :, 2], ego[:, 4:5] * 0.5 * torch.arange(1, T + 1))
    poses = arcs(torch.tensor([5.0, 6.0, 1.0]), torch.tensor([3.0, -3.0, 0.1]))  # headings past +-pi
    torch.testing.assert_close(from_residual(to_residual(poses, prior), prior)[..., :2], poses[..., :2])
    torch.testing.assert_close(torch.cos(from_residual(to_residual(poses, prior), prior)[..., 2]), torch.cos(poses[..., 2]))
    # the prior planner = the same network denoising residuals (normaliser fitted on them), plus the prior
    torch.manual_seed(0)
    with_prior = DiffusionPlanner(tiny_config(ego_dim=5, prior="cv_yaw_rate")).fit_normalizer(poses, ego=ego)
    plain = DiffusionPlanner(tiny_config(ego_dim=5)).fit_normalizer(to_residual(poses, prior), ego=ego)
    plain.load_state_dict(with_prior.state_dict())
    torch.testing.assert_close(plain.normalizer.data_max, with_prior.normalizer.data_max)
    cond, mask = condition(3, seed=0)
    noise = torch.randn(3, T, 4, generator=torch.Generator().manual_seed(0))
    residual = plain.sample(cond, mask, noise=noise, ego=ego)
    out = with_prior.sample(cond, mask, noise=noise, ego=ego)
    torch.testing.assert_close(out, from_residual(residual, prior))
    x = {"cond": cond, "cond_mask": mask, "noise": noise, "timesteps": torch.tensor([3, 50, 90]), "ego": ego}
    torch.testing.assert_close(with_prior(trajectory=poses, **x)[OUT_LOSS],
                               plain(trajectory=to_residual(poses, prior), **x)[OUT_LOSS])
    blind = DiffusionPlanner(tiny_config(prior="cv_yaw_rate"))  # no ego status: nothing to roll out, no prior
    assert blind.prior(None, torch.device("cpu")) is None


def braking_arcs(speed: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
    """(N,) m/s, (N,) command ids -> (N, 8, 3) straight poses that brake at 0.5 * command m/s^2 (ego frame)."""
    t = 0.5 * torch.arange(1, T + 1)
    decel = 0.5 * command.float()[:, None]
    x = (speed[:, None] * t - 0.5 * decel * t ** 2).clamp_min(0.0)
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)


def test_ego_mlp_prior_is_fitted_on_the_kinematics_frozen_saved_and_denoised_around(tmp_path):
    """prior="ego_mlp": an MLP of (kinematics, command) -- the ego-status MLP baseline's model -- fitted once by
    fit_normalizer on the valid poses, never moved by the planner's loss, and the planner denoises residuals to it."""
    from tpsdrive.planner.prior import cv_yaw_rate_prior, from_residual, to_residual

    g = torch.Generator().manual_seed(0)
    n = 48
    speed, command = 2 + 10 * torch.rand(n, generator=g), torch.randint(0, 3, (n,), generator=g)
    poses, ego = braking_arcs(speed, command), ego_vectors(speed)
    cfg = tiny_config(ego_dim=5, num_commands=3, prior="ego_mlp", prior_fit_steps=400)
    unfitted = DiffusionPlanner(cfg)  # zero last layer: an unfitted prior plans standing still
    assert torch.equal(unfitted.prior(ego, torch.device("cpu"), command), torch.zeros(n, T, 3))
    valid = torch.ones(n, T, dtype=torch.bool)
    valid[::4, 5:] = False
    garbage = poses.clone()
    garbage[::4, 5:] = 1e3  # padding past a scene's end must not move the fit
    torch.manual_seed(0)
    planner = DiffusionPlanner(cfg).fit_normalizer(garbage, ego=ego, command=command, valid=valid)
    torch.manual_seed(1)
    clean = DiffusionPlanner(cfg).fit_normalizer(poses, ego=ego, command=command, valid=valid)
    prior = planner.prior(ego, torch.device("cpu"), command)  # (n, T, 3)
    torch.testing.assert_close(prior, clean.prior(ego, torch.device("cpu"), command))  # seeded fit, padding ignored
    err = mean_l2(prior, poses)
    cv_err = mean_l2(cv_yaw_rate_prior(ego, T), poses)  # blind to the command's braking
    assert float(err.mean()) < 0.25 * float(cv_err.mean()), (err.mean(), cv_err.mean())
    assert not any(p.requires_grad for p in planner.prior_mlp.parameters())
    # the normaliser is fitted on the residuals to the learned prior
    want = TrajectoryNormalizer(T, 4).fit(poses_to_features(to_residual(garbage, prior)))
    torch.testing.assert_close(planner.normalizer.data_max, want.data_max)
    # the planner's loss trains the denoiser, never the prior (even with every parameter set to train)
    before = {k: v.clone() for k, v in planner.prior_mlp.state_dict().items()}
    planner.requires_grad_(True)
    opt = torch.optim.AdamW(planner.parameters(), lr=1e-2, weight_decay=0.1)
    cond, mask = condition(n, seed=3)
    for _ in range(3):
        planner(cond, mask, poses, ego=ego, command=command)[OUT_LOSS].backward()
        opt.step()
        opt.zero_grad()
    for k, v in planner.prior_mlp.state_dict().items():
        assert torch.equal(v, before[k]), k
    # sample = the prior + the denoised residual, and save / load keeps the prior
    noise = torch.randn(n, T, 4, generator=g)
    out = planner.sample(cond, mask, noise=noise, ego=ego, command=command)
    planner.save_pretrained(tmp_path / "p")
    loaded = DiffusionPlanner.from_pretrained(tmp_path / "p")
    assert torch.equal(loaded.sample(cond, mask, noise=noise, ego=ego, command=command), out)
    other = command.roll(1)  # another command, same condition and noise: another prior, another plan
    assert not torch.allclose(planner.sample(cond, mask, noise=noise, ego=ego, command=other), out)
    residual = out[..., :2] - prior[..., :2]
    assert float(residual.abs().max()) <= float((planner.normalizer.data_max - planner.normalizer.data_min)[..., :2].max())
    torch.testing.assert_close(from_residual(to_residual(out, prior), prior)[..., :2], out[..., :2])
    with pytest.raises(ValueError, match="reads the navigation command"):
        DiffusionPlanner(cfg).fit_normalizer(poses, ego=ego)
    with pytest.raises(ValueError, match=r"valid must be \(48, 8\)"):
        DiffusionPlanner(cfg).fit_normalizer(poses, ego=ego, command=command, valid=valid[:, :6])


def test_condition_prior_is_a_ridge_of_the_pooled_scene_states_fitted_once_and_denoised_around(tmp_path):
    """prior="condition" (no ego status): a linear map of the mean scene / action state and the command, fitted in
    closed form on training conditions (the world states and padding poses left out), frozen, saved, and the
    planner denoises the residual to it."""
    from tpsdrive.config import ConfigError, load_config
    from tpsdrive.planner.prior import from_residual, to_residual

    g = torch.Generator().manual_seed(0)
    n = 60
    speed, command = 4 + 8 * torch.rand(n, generator=g), torch.randint(0, 3, (n,), generator=g)
    poses = braking_arcs(speed, command)  # linear in (speed, command): a ridge can be exact
    cond, mask, seg = layout_inputs(b=n, seed=4)
    cond[:, 16:, 0] = speed[:, None] + 0.01 * torch.randn(n, 5, generator=g)  # the scene states hold the speed
    cfg = tiny_config(grid=GRID, num_commands=3, prior="condition")
    planner = DiffusionPlanner(cfg).fit_normalizer(poses, command=command)
    assert torch.equal(planner.prior(None, torch.device("cpu"), command, cond, mask, seg), torch.zeros(n, T, 3))
    valid = torch.ones(n, T, dtype=torch.bool)
    valid[::5, 6:] = False
    garbage = poses.clone()
    garbage[::5, 6:] = 1e3  # padding past a scene's end must not move the fit
    record = planner.fit_condition_prior(cond, mask, seg, command, garbage, valid)
    assert record["n"] == n and record["lambda"] <= 1.0 and max(record["cv_l2_m"]) < 0.1, record
    prior = planner.prior(None, torch.device("cpu"), command, cond, mask, seg)
    assert float(mean_l2(prior, poses).max()) < 0.05
    # the world states are not pooled; the normaliser is refitted on the residuals
    other_world = cond.clone()
    other_world[:, :16] = torch.randn(n, 16, COND_DIM, generator=g)
    torch.testing.assert_close(planner.prior(None, torch.device("cpu"), command, other_world, mask, seg), prior)
    want = TrajectoryNormalizer(T, 4).fit(poses_to_features(to_residual(garbage, prior)))
    torch.testing.assert_close(planner.normalizer.data_max, want.data_max)
    # the planner's loss never moves the prior; sample = prior + denoised residual; save / load keeps it
    before = planner.prior_condition.weight.clone()
    planner.requires_grad_(True)
    opt = torch.optim.AdamW(planner.parameters(), lr=1e-2, weight_decay=0.1)
    for _ in range(2):
        planner(cond, mask, poses, command=command, segments=seg)[OUT_LOSS].backward()
        opt.step()
        opt.zero_grad()
    assert torch.equal(planner.prior_condition.weight, before)
    noise = torch.randn(n, T, 4, generator=g)
    out = planner.sample(cond, mask, noise=noise, command=command, segments=seg)
    assert float((out - prior)[..., :2].abs().max()) <= float(
        (planner.normalizer.data_max - planner.normalizer.data_min)[..., :2].max())  # a residual in the fitted range
    torch.testing.assert_close(from_residual(to_residual(out, prior), prior)[..., :2], out[..., :2])
    planner.save_pretrained(tmp_path / "p")
    loaded = DiffusionPlanner.from_pretrained(tmp_path / "p")
    assert torch.equal(loaded.sample(cond, mask, noise=noise, command=command, segments=seg), out)
    faster = cond.clone()
    faster[:, 16:, 0] += 3.0  # the same scene 3 m/s faster: the plan goes ~1.5 m further per 0.5 s
    gain = loaded.prior(None, torch.device("cpu"), command, faster, mask, seg)[:, 0, 0] - prior[:, 0, 0]
    torch.testing.assert_close(gain, torch.full((n,), 1.5), atol=0.05, rtol=0.0)
    with pytest.raises(ValueError, match="reads the condition"):
        planner.prior(None, torch.device("cpu"), command)
    with pytest.raises(ValueError, match="at least 10 training conditions"):
        DiffusionPlanner(cfg).fit_condition_prior(cond[:4], mask[:4], seg[:4], command[:4], poses[:4])
    with pytest.raises(ValueError, match="not 'condition'"):
        fitted_planner().fit_condition_prior(cond, mask, seg, command, poses)
    with pytest.raises(ConfigError, match="set stage2.planner_fit"):
        load_config("configs/demo.yaml", ["stage2.model.planner.prior=condition", "stage2.planner_fit=null"])


def test_condition_prior_reads_the_world_mean_with_its_pool_and_the_residual_scale_shrinks_the_correction():
    """prior_pool="scene_action_world": the speed held only by the world states reaches the prior (the default pool
    cannot see it); residual_scale s: sample = prior + s x the denoised residual (0 = the prior alone)."""
    g = torch.Generator().manual_seed(1)
    n = 60
    speed, command = 4 + 8 * torch.rand(n, generator=g), torch.randint(0, 3, (n,), generator=g)
    poses = braking_arcs(speed, command)
    cond, mask, seg = layout_inputs(b=n, seed=5)
    cond[:, :16, 0] = speed[:, None] + 0.01 * torch.randn(n, 16, generator=g)  # only the world states hold it
    errs = {}
    for pool in ("scene_action", "scene_action_world"):
        planner = DiffusionPlanner(tiny_config(grid=GRID, num_commands=3, prior="condition", prior_pool=pool))
        planner.fit_normalizer(poses, command=command)
        planner.fit_condition_prior(cond, mask, seg, command, poses)
        errs[pool] = float(mean_l2(planner.prior(None, torch.device("cpu"), command, cond, mask, seg), poses).mean())
    assert planner.prior_condition.weight.shape[0] == 2 * COND_DIM + 3 + 1
    assert errs["scene_action_world"] < 0.05 < 0.5 < errs["scene_action"], errs
    prior = planner.prior(None, torch.device("cpu"), command, cond, mask, seg)
    noise = torch.randn(n, T, 4, generator=g)
    plans = {}
    for s in (0.0, 0.5, 1.0):
        planner.config = dataclasses.replace(planner.config, residual_scale=s)
        plans[s] = planner.sample(cond, mask, noise=noise, command=command, segments=seg)
    torch.testing.assert_close(plans[0.0], prior)
    assert float((plans[1.0] - prior)[..., :2].abs().max()) > 1e-3  # an untrained denoiser's residual is not zero
    torch.testing.assert_close(plans[0.5][..., :2], (prior[..., :2] + plans[1.0][..., :2]) / 2)
    with pytest.raises(ValueError, match="pass segments"):
        planner.prior(None, torch.device("cpu"), command, cond, mask, None)
    with pytest.raises(ValueError, match="needs grid"):
        tiny_config(prior="condition", prior_pool="scene_action_world")
    with pytest.raises(ValueError, match="prior_pool='world' must be one of"):
        tiny_config(prior_pool="world")
    with pytest.raises(ValueError, match=r"residual_scale=1.5 must be a number in \[0, 1\]"):
        tiny_config(residual_scale=1.5)
