"""The shared training loop: loss falls, checkpoints load, resuming reproduces the losses."""

import torch
from torch import nn

from tpsdrive.training.checkpoint import load_checkpoint
from tpsdrive.training.configuration import TrainConfig
from tpsdrive.training.loop import LAST, StepBatchSampler, train


class Toy(nn.Module):
    """Linear regression with a random (RNG-dependent) input dropout, to exercise the per-step seeding."""

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 1)

    def forward(self, batch):
        x, y = batch
        mask = (torch.rand_like(x) > 0.1).float()
        loss = ((self.lin(x * mask) - y) ** 2).mean()
        return {"loss": loss, "mask_mean": mask.mean()}


def _data():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(40, 4, generator=g)
    y = x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]])
    return torch.utils.data.TensorDataset(x, y)


def test_sampler_shards_the_global_batch_by_rank():
    full = list(StepBatchSampler(20, 6, 5, seed=2))
    shards = [list(StepBatchSampler(20, 6, 5, seed=2, rank=r, world=3)) for r in range(3)]
    for step in range(5):
        assert sorted(sum((sh[step] for sh in shards), [])) == sorted(full[step])


def test_micro_batches_partition_the_global_batch_alike_for_any_factorisation():
    """Part p = rank + j * world holds batch[p::world * micro]: 2 processes x 1 = 1 process x 2 micro-batches."""
    full = StepBatchSampler(20, 8, 3, seed=5)
    for world, micro in ((1, 4), (2, 2), (4, 1)):
        per_rank = [list(StepBatchSampler(20, 8, 3, seed=5, rank=r, world=world, micro=micro)) for r in range(world)]
        for step in range(3):
            for r in range(world):
                for j in range(micro):
                    assert per_rank[r][step * micro + j] == full.batch(step)[r + j * world::world * micro]


def test_sampler_is_a_function_of_seed_and_step():
    a = StepBatchSampler(10, 4, 12, seed=3)
    b = StepBatchSampler(10, 4, 12, seed=3, start_step=5)
    assert list(a)[5:] == list(b)
    epoch0 = sum(list(a)[:2], [])  # 10 samples, batches of 4: two full batches per epoch
    assert len(set(epoch0)) == 8, "no sample twice within an epoch"
    assert list(StepBatchSampler(10, 4, 3, seed=4)) != list(StepBatchSampler(10, 4, 3, seed=3))


def test_loss_falls_and_resume_reproduces_the_losses(tmp_path):
    cfg = TrainConfig(steps=30, batch_size=8, lr=0.3, seed=1, log_every=5)
    torch.manual_seed(0)
    full = train(Toy(), _data(), cfg, tmp_path / "full", {"toy": True}, progress=False)
    losses = [r["loss"] for r in full]
    assert sum(losses[-5:]) < 0.3 * sum(losses[:5])

    torch.manual_seed(0)
    train(Toy(), _data(), cfg, tmp_path / "resumed", {"toy": True}, progress=False, stop_at=12)  # interrupted
    _, _, state, _ = load_checkpoint(tmp_path / "resumed" / LAST)
    assert state["step"] == 12
    resumed = train(Toy(), _data(), cfg, tmp_path / "resumed", {"toy": True}, progress=False)
    assert [r["loss"] for r in resumed] == losses  # bit-identical, including the random masks

    model_state, opt_state, state, config = load_checkpoint(tmp_path / "resumed" / LAST)
    assert state["step"] == 30 and config == {"toy": True} and "lin.weight" in model_state
    assert opt_state["state"]  # Adam moments were saved
    fresh = Toy()
    fresh.load_state_dict(model_state)


def test_non_finite_loss_is_reported(tmp_path):
    class Bad(Toy):
        def forward(self, batch):
            return {"loss": self.lin(batch[0]).sum() * float("nan")}

    import pytest

    with pytest.raises(FloatingPointError, match="step 0: loss is nan"):
        train(Bad(), _data(), TrainConfig(steps=2), tmp_path / "bad", {}, progress=False)


def test_resuming_with_another_config_is_refused(tmp_path):
    import pytest

    from tpsdrive.training.loop import CheckpointMismatchError

    cfg = TrainConfig(steps=2, batch_size=4)
    train(Toy(), _data(), cfg, tmp_path / "run", {"lr_of_the_stage": 1}, progress=False)
    with pytest.raises(CheckpointMismatchError, match=r"trained with another config \(lr_of_the_stage: 1 -> 2\)"):
        train(Toy(), _data(), cfg, tmp_path / "run", {"lr_of_the_stage": 2}, progress=False)
    with pytest.raises(CheckpointMismatchError, match=r"lr_of_the_stage: 1 -> 2; model: absent -> \{\"new_key\": \[0\]\}"):
        train(Toy(), _data(), cfg, tmp_path / "run", {"lr_of_the_stage": 2, "model": {"new_key": [0]}}, progress=False)


def test_raising_steps_extends_a_finished_run(tmp_path):
    """`steps` (and log / save intervals) are the budget, not the run's identity: a finished run trained again with
    more steps continues from its last step (the first steps' logs unchanged), with fewer it is left as it is."""
    import dataclasses

    cfg = TrainConfig(steps=2, batch_size=4)
    rc = lambda c: {"train": dataclasses.asdict(c), "other": 1}  # noqa: E731  (as the stages record it)
    first = train(Toy(), _data(), cfg, tmp_path / "run", rc(cfg), progress=False)
    longer = dataclasses.replace(cfg, steps=4, log_every=1)
    logs = train(Toy(), _data(), longer, tmp_path / "run", rc(longer), progress=False)
    assert [r["step"] for r in logs] == [0, 1, 2, 3] and logs[:2] == first
    assert train(Toy(), _data(), cfg, tmp_path / "run", rc(cfg), progress=False) == logs  # already past 2 steps
    import pytest

    from tpsdrive.training.loop import CheckpointMismatchError

    with pytest.raises(CheckpointMismatchError, match="train.lr"):  # anything else still refuses
        train(Toy(), _data(), dataclasses.replace(longer, lr=0.5), tmp_path / "run",
              rc(dataclasses.replace(longer, lr=0.5)), progress=False)


def test_ema_is_the_result_and_resumes_exactly(tmp_path):
    """With ema_decay the returned module and the export hold the hand-computed moving average of the raw
    weights (diffusers' warm-up: decay_s = min(decay, (1 + s) / (10 + s)), 0 at the first update), the
    checkpoint keeps the raw weights beside it, and an interrupted run ends with the same average."""
    import dataclasses

    from tpsdrive.training.checkpoint import load_ema

    decay = 0.8
    cfg = TrainConfig(steps=12, batch_size=8, lr=0.1, seed=3, ema_decay=decay)
    raw_cfg = dataclasses.replace(cfg, ema_decay=0.0)
    torch.manual_seed(0)
    trajectory = []  # the raw weights after every step, from a run without the average (same losses)
    for s in range(1, cfg.steps + 1):
        torch.manual_seed(0)
        m = Toy()
        train(m, _data(), dataclasses.replace(raw_cfg, steps=cfg.steps), tmp_path / f"raw{s}", {}, progress=False,
              stop_at=s)
        trajectory.append(torch.cat([m.lin.weight.detach().flatten(), m.lin.bias.detach()]))
    expected = trajectory[0].clone()
    for s in range(2, cfg.steps + 1):
        d = min(decay, s / (s + 9))  # diffusers: step = optimization_step - 1, (1 + step) / (10 + step)
        expected = d * expected + (1 - d) * trajectory[s - 1]

    exported = []
    torch.manual_seed(0)
    m = Toy()
    logs = train(m, _data(), cfg, tmp_path / "ema", {}, progress=False,
                 on_save=lambda ckpt: exported.append(m.lin.weight.detach().clone()))
    got = torch.cat([m.lin.weight.detach().flatten(), m.lin.bias.detach()])
    torch.testing.assert_close(got, expected)
    assert not torch.allclose(got, trajectory[-1]), "the average is not the last weights"
    torch.testing.assert_close(exported[0], m.lin.weight.detach())  # the export is the average too
    raw_state = load_checkpoint(tmp_path / "ema" / LAST)[0]
    torch.testing.assert_close(torch.cat([raw_state["lin.weight"].flatten(), raw_state["lin.bias"]]), trajectory[-1])
    assert set(load_ema(tmp_path / "ema" / LAST)) == {"lin.weight", "lin.bias"}

    torch.manual_seed(0)
    train(Toy(), _data(), cfg, tmp_path / "resumed", {}, progress=False, stop_at=5)  # interrupted mid-run
    resumed = Toy()
    assert [r["loss"] for r in train(resumed, _data(), cfg, tmp_path / "resumed", {}, progress=False)] == \
        [r["loss"] for r in logs]
    assert torch.equal(resumed.lin.weight, m.lin.weight) and torch.equal(resumed.lin.bias, m.lin.bias)
    again = Toy()  # a finished run called again hands back the average, not the raw weights
    train(again, _data(), cfg, tmp_path / "resumed", {}, progress=False)
    assert torch.equal(again.lin.weight, m.lin.weight)


def test_turning_ema_on_for_a_run_trained_without_it_is_refused(tmp_path):
    import dataclasses

    import pytest

    from tpsdrive.training.loop import CheckpointMismatchError

    cfg = TrainConfig(steps=4, batch_size=4)
    train(Toy(), _data(), cfg, tmp_path / "run", {}, progress=False, stop_at=2)
    with pytest.raises(CheckpointMismatchError, match="no moving average of 'lin.weight'"):
        train(Toy(), _data(), dataclasses.replace(cfg, ema_decay=0.9), tmp_path / "run", {}, progress=False)
    with pytest.raises(ValueError, match="ema_decay=1.0 must lie in"):
        TrainConfig(ema_decay=1.0)


def test_a_config_field_added_since_the_checkpoint_resumes_at_its_default(tmp_path):
    """A run saved before `data.format` existed resumes while the field holds its default ("nuscenes"), and is
    refused when the field is set to something else (the run was not trained on that; the resumed run recorded the
    default)."""
    import pytest

    from tpsdrive.training.loop import CheckpointMismatchError

    cfg = TrainConfig(steps=2, batch_size=4)
    old = {"data": {"version": "v1.0-synthetic"}}
    train(Toy(), _data(), cfg, tmp_path / "run", old, progress=False)
    longer = TrainConfig(steps=3, batch_size=4)
    logs = train(Toy(), _data(), longer, tmp_path / "run", {"data": {"version": "v1.0-synthetic", "format": "nuscenes"}},
                 progress=False)
    assert [r["step"] for r in logs][-1] == 2  # resumed: one more step
    with pytest.raises(CheckpointMismatchError, match=r"data.format: \"nuscenes\" -> \"navsim\""):
        train(Toy(), _data(), TrainConfig(steps=4, batch_size=4), tmp_path / "run",
              {"data": {"version": "v1.0-synthetic", "format": "navsim"}}, progress=False)
