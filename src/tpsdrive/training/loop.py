"""The one training loop every stage uses (Accelerate: CPU, one GPU, DDP / FSDP via `accelerate launch`).

A stage hands the loop a module whose `forward(batch) -> dict` returns the scalar OUT_LOSS ('loss')
(plus anything else worth logging), a dataset and a `TrainConfig`. The loop owns the
optimizer, the deterministic data order, checkpoints and exact resume:

- the global batch of step s is a function of (seed, s) only (`StepBatchSampler`); with N
  processes each takes its rank's slice of it, so the step count and the schedule do not
  depend on N (`batch_size` is the global batch);
- the global torch RNG is re-seeded from (seed, s) before every step, so stochastic parts of a
  step (VQ code restarts, diffusion noise) repeat on resume;
- a resumed run therefore logs the same losses as an uninterrupted one (a test).

Gradient accumulation splits each rank's slice into `grad_accum_steps` micro-batches; micro-batch
j of rank r is part p = r + j * N of the global batch (samples p, p + N*A, ...) and the RNG is
seeded from (seed, s, p). A run of N processes x A micro-batches therefore computes the same
gradients as any other factorisation of the same N*A parts (a 2-process run = a 1-process run
with 2 micro-batches, up to float summation order; a test). Logged values are the means over
the micro-batches and processes of a step.

With `ema_decay` > 0 the loop also keeps an exponential moving average of the trained parameters
(diffusers' EMAModel, as diffusion policies keep one): the run's result -- the module handed back
and what `on_save` exports -- is the average, while the checkpoint keeps the raw weights and the
average side by side, so a resumed or extended run continues both exactly.
"""

from __future__ import annotations

import json
import math
import shutil
from contextlib import nullcontext
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch
from torch import nn

from ..keys import OUT_LOSS
from .checkpoint import load_checkpoint, load_ema, save_checkpoint
from .configuration import TrainConfig

LAST = "checkpoint-last"


class CheckpointMismatchError(ValueError):
    """A checkpoint to resume from was made with a different configuration."""


class StepBatchSampler(torch.utils.data.Sampler):
    """Index batches for steps start..steps-1: epoch e is the permutation default_rng([seed, e])."""

    def __init__(self, n: int, batch_size: int, steps: int, seed: int, start_step: int = 0,
                 rank: int = 0, world: int = 1, micro: int = 1, repeat: int = 1) -> None:
        if repeat < 1:
            raise ValueError(f"{repeat=} must be >= 1")
        if n < 1:
            raise ValueError("the training set is empty")
        if batch_size < world * micro:
            raise ValueError(f"{batch_size=} is smaller than processes x micro-batches ({world} x {micro})")
        self.n, self.batch_size, self.steps, self.seed, self.start = n, batch_size, steps, seed, start_step
        self.rank, self.world, self.micro, self.repeat = rank, world, micro, repeat

    def batch(self, step: int) -> list[int]:
        """The global batch of `step`; with `repeat` = m, steps jm .. jm + m - 1 share batch j."""
        step //= self.repeat
        per_epoch = max(1, self.n // self.batch_size)
        epoch, k = divmod(step, per_epoch)
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        idx = perm[k * self.batch_size:(k + 1) * self.batch_size]
        if len(idx) < self.batch_size:  # fewer samples than one batch: wrap around
            idx = np.resize(perm, self.batch_size)
        return [int(i) for i in idx]

    def __iter__(self) -> Iterator[list[int]]:
        """This rank's slice of each step's batch, as `micro` micro-batches (part r + j*world: slice[j::micro])."""
        for step in range(self.start, self.steps):
            mine = self.batch(step)[self.rank::self.world]
            for j in range(self.micro):
                yield mine[j::self.micro]

    def __len__(self) -> int:
        return (self.steps - self.start) * self.micro


def _step_seed(seed: int, step: int, part: int) -> int:
    """Seed of micro-batch `part` of step `step` (part 0: the seed of a 1-process, 1-micro-batch run)."""
    return seed * 1_000_003 + step + part * 1_000_000_007


def resolve_mixed_precision(mode: str) -> str:
    """Accelerate's mixed_precision of a config value: 'auto' -> 'bf16' on a CUDA device with bf16 support,
    else 'no'; 'fp32' -> 'no'; 'bf16' / 'fp16' unchanged."""
    if mode == "auto":
        mode = "bf16" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "fp32"
    return "no" if mode == "fp32" else mode


def _accelerator(mixed_precision: str):
    """An Accelerator with this run's mixed precision (Accelerate's state is per process: reset if another differs)."""
    from accelerate import Accelerator
    from accelerate.state import AcceleratorState

    shared = AcceleratorState._shared_state
    if shared and shared.get("_mixed_precision", mixed_precision) != mixed_precision:
        AcceleratorState._reset_state()  # keeps the process group (PartialState); only the precision changes
    return Accelerator(cpu=not torch.cuda.is_available(), mixed_precision=mixed_precision)


def _lr_factor(step: int, cfg: TrainConfig) -> float:
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    progress = (step - cfg.warmup_steps) / span
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress))


_ABSENT = object()


# Budget keys of a run config (top level or one level down, e.g. train.steps, stage2.steps, fit.save_every): not
# part of the resume check, so raising `steps` extends a finished run. The cosine schedule is a function of the
# total, so an extended run's lr re-stretches over the new total from the resumed step on (it is not a fresh run
# of that length).
BUDGET_KEYS = ("steps", "log_every", "save_every")
# Not the run's identity either: where the data lies (`dataset` says what it is), how many generator processes
# made it, and where the BEV source's maps or encoder lie (bev.features_dir, bev.camera_dir: a moved run resumes).
LOCATION_KEYS = ("dataroot", "workers", "camera_dir", "features_dir")
def _resume_key(config: dict) -> dict:
    """``config`` without its budget and location keys (top level and one level down), the part a resume must
    match."""
    drop = BUDGET_KEYS + LOCATION_KEYS
    out = {}
    for k, v in config.items():
        if k in drop:
            continue
        out[k] = {kk: vv for kk, vv in v.items() if kk not in drop} if isinstance(v, dict) else v
    return out


def _with_new_defaults(saved, now, defaults):
    """`saved` plus every key it lacks where `now` holds that key's default (`defaults`, the config's defaults
    tree): a field added to the config after the checkpoint was written, at its default, changes nothing the run
    was trained with, so it must not refuse the resume. Any other difference stays."""
    if not (isinstance(saved, dict) and isinstance(now, dict)):
        return saved
    defaults = defaults if isinstance(defaults, dict) else {}
    out = dict(saved)
    for k, v in now.items():
        if k in saved:
            out[k] = _with_new_defaults(saved[k], v, defaults.get(k))
        elif k in defaults and v == defaults[k]:
            out[k] = v
    return out


def _config_defaults() -> dict:
    from ..config import TPSDriveConfig, to_dict

    return json.loads(json.dumps(to_dict(TPSDriveConfig())))


def dataset_record(data) -> dict:
    """``{"dataset": data.dataset_id}`` for a run config when the data knows what it is (`BEVFrames`,
    `NuScenesReader`), else ``{}``: the part of a run config that refuses a resume on other data."""
    dataset_id = getattr(data, "dataset_id", None)
    return {"dataset": dataset_id} if dataset_id is not None else {}


def config_diff(saved, now, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON configs differ, each as 'key: saved -> now' ('absent' for a missing key)."""
    if isinstance(saved, dict) and isinstance(now, dict):
        out = []
        for k in sorted(set(saved) | set(now), key=str):
            out += config_diff(saved.get(k, _ABSENT), now.get(k, _ABSENT), f"{prefix}.{k}" if prefix else str(k))
        return out
    if saved == now:
        return []
    show = lambda v: "absent" if v is _ABSENT else json.dumps(v)[:60]  # noqa: E731
    return [f"{prefix or '<root>'}: {show(saved)} -> {show(now)}"]


def train(module: nn.Module, dataset, cfg: TrainConfig, out_dir: str | Path, run_config: dict,
          collate: Callable | None = None, resume: bool = True, progress: bool = True,
          on_save: Callable[[Path], None] | None = None, stop_at: int | None = None,
          on_log: Callable[[dict], None] | None = None, repeat: int = 1,
          data_source: str | None = None, export: str | Path | None = None) -> list[dict]:
    """Train `module` for cfg.steps steps (continuing from `out_dir/checkpoint-last` if present).

    Returns the per-step logs of the whole run (resumed part included). Only parameters with
    requires_grad are optimised. `on_save(checkpoint_dir)` lets a stage write its export (e.g.
    `save_pretrained`) once the run is finished — at its last save, and again whenever a finished run is
    called (so a lost export is rewritten) — never at an intermediate checkpoint: an export is complete or
    absent, and a consumer of a killed run's export finds none (`fileio.unfinished_hint` says why). `stop_at` ends this call early (after a
    checkpoint) at that step, as an interruption would; calling again resumes. `on_log(record)`
    (main process only) receives the step's record every `log_every` steps and at the last one
    (e.g. TensorBoard scalars). `repeat` = m hands every global batch to m consecutive steps
    (Stage 3: m inner epochs over one batch of rollouts). `data_source` (e.g. the dataroot read) is kept
    in the checkpoint and named when a resume is refused because ``run_config["dataset"]`` (what the
    data is, e.g. `NuScenesReader.dataset_id`) differs; it is not compared itself, so a moved dataset resumes.
    `export`: the directory `on_save` writes. A run that will train further removes it first (an extended or
    restarted run's old export would look like its result); a finished run rewrites it only when it is missing.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    accelerator = _accelerator(resolve_mixed_precision(cfg.mixed_precision))
    if accelerator.device.type == "cpu":
        # denormal floats (|x| < 1.2e-38: small gradients, Adam's second moments) take a slow path on x86
        # CPUs; flushing them to 0 made the planner fit 2x faster with bit-identical losses (README)
        torch.set_flush_denormal(True)
    last = out_dir / LAST
    if resume and not last.is_dir() and last.with_name(LAST + ".old").is_dir():  # a save interrupted mid-rename
        last = last.with_name(LAST + ".old")
    named = [(n, p) for n, p in module.named_parameters() if p.requires_grad]
    params = [p for _, p in named]
    if not params:
        raise ValueError("the module has no trainable parameters")
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, logs = 0, []
    if resume and last.is_dir():
        model_state, opt_state, state, saved_config = load_checkpoint(last)
        now = json.loads(json.dumps(run_config))
        saved_config = _with_new_defaults(saved_config, now, _config_defaults())
        if _resume_key(saved_config) != _resume_key(now):
            diff = config_diff(_resume_key(saved_config), _resume_key(now))
            more = f" (+{len(diff) - 4} more)" if len(diff) > 4 else ""
            what = "another config"
            if "dataset" not in saved_config and "dataset" in now:
                what = ("an older version of tpsdrive that did not record its data (its dataset cannot be checked, "
                        "and its config differs)")
            elif saved_config.get("dataset") != now.get("dataset"):
                what = (f"other data ({state.get('data_source') or 'unrecorded'} -> {data_source or 'unrecorded'}; "
                        "resuming would mix the two datasets)")
            raise CheckpointMismatchError(f"{last} was trained with {what} ({'; '.join(diff[:4])}{more}); use a "
                                          "new output directory or restart (--restart) to train from scratch")
        module.load_state_dict(model_state)
        if opt_state is not None:
            optimizer.load_state_dict(opt_state)
        start, logs = int(state["step"]), list(state["logs"])
        averages = _saved_averages(last, [n for n, _ in named]) if cfg.ema_decay else None
        if start >= cfg.steps:
            if averages is not None:  # a finished run's result is the average
                with torch.no_grad():
                    for (n, p) in named:
                        p.copy_(averages[n])
            lost = export is None or not Path(export).exists()
            if on_save is not None and lost and accelerator.is_main_process:
                on_save(last)  # the export of a finished run, written again (it was lost)
            accelerator.wait_for_everyone()
            return logs
    if export is not None and Path(export).exists() and accelerator.is_main_process:
        shutil.rmtree(export)  # this run trains further: the old export is not its result
    rank, world, micro = accelerator.process_index, accelerator.num_processes, cfg.grad_accum_steps
    sampler = StepBatchSampler(len(dataset), cfg.batch_size, cfg.steps, cfg.seed, start,
                               rank=rank, world=world, micro=micro, repeat=repeat)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, collate_fn=collate)
    # The loader is not prepared: the sampler already shards each global batch by rank.
    module, optimizer = accelerator.prepare(module, optimizer)
    ema = _ema(params, cfg)  # after prepare: the averages live on the parameters' device
    if ema is not None and start:
        ema.load_state_dict({"shadow_params": [averages[n].to(p.device) for n, p in named], "optimization_step": start})
    bar = None
    if progress and accelerator.is_main_process:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start, desc=out_dir.name, leave=False)

    def save(step: int) -> None:
        accelerator.wait_for_everyone()
        if accelerator.is_main_process:
            unwrapped = accelerator.unwrap_model(module)
            save_checkpoint(out_dir / LAST, unwrapped.state_dict(), optimizer.state_dict(),
                            {"step": step, "seed": cfg.seed, "logs": logs, "data_source": data_source},
                            run_config, None if ema is None else {n: a for (n, _), a in zip(named, ema.shadow_params)})
        if ema is not None and step >= cfg.steps:
            ema.copy_to(params)  # the finished run's result (export, returned module) is the average
        if on_save is not None and step >= cfg.steps and accelerator.is_main_process:  # exports only of a finished run
            on_save(out_dir / LAST)
        accelerator.wait_for_everyone()

    step = start
    module.train()
    batches = iter(loader)
    while step < cfg.steps:
        for g in optimizer.param_groups:  # the schedule is a function of the step (a resumed state holds the last lr)
            g["lr"] = cfg.lr * _lr_factor(step, cfg)
        optimizer.zero_grad(set_to_none=True)
        sums: dict[str, torch.Tensor] = {}
        for j in range(micro):
            batch = next(batches)
            torch.manual_seed(_step_seed(cfg.seed, step, rank + j * world))
            # gradients sync across processes on the last micro-batch only (the sum is the same)
            with accelerator.no_sync(module) if j < micro - 1 else nullcontext():
                out = module(_to_device(batch, accelerator.device))
                loss = out[OUT_LOSS]
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"step {step}: loss is {loss.item()} (not finite); "
                                             f"last finite logs: {logs[-1:]}")
                accelerator.backward(loss / micro if micro > 1 else loss)
            for k, v in out.items():
                v = v.detach().float() if torch.is_tensor(v) else torch.tensor(float(v))
                sums[k] = sums[k] + v if k in sums else v
        if cfg.grad_clip > 0:
            accelerator.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        if ema is not None:
            ema.step(params)
        means = torch.stack([sums[k] for k in sums]).to(accelerator.device) / micro  # (keys,)
        if world > 1:
            means = accelerator.reduce(means, reduction="mean")
        record = {"step": step, **{k: float(v) for k, v in zip(sums, means.cpu())}}
        logs.append(record)
        step += 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            if bar is not None:
                bar.set_postfix({k: f"{v:.4g}" for k, v in record.items() if k != "step"})
            if on_log is not None and accelerator.is_main_process:
                on_log(record)
        if bar is not None:
            bar.update(1)
        if stop_at is not None and step >= stop_at:
            break
        if cfg.save_every and step % cfg.save_every == 0 and step < cfg.steps:
            save(step)
    if bar is not None:
        bar.close()
    save(step)
    if accelerator.is_main_process:
        with open(out_dir / "metrics.jsonl", "w") as f:
            f.write("\n".join(json.dumps(r) for r in logs) + "\n")
    accelerator.unwrap_model(module).to("cpu")  # callers get their module back where they built it
    return logs


def _ema(params: list[nn.Parameter], cfg: TrainConfig):
    """diffusers' EMAModel over the trained parameters when cfg.ema_decay > 0, else None."""
    if not cfg.ema_decay:
        return None
    from diffusers.training_utils import EMAModel

    return EMAModel(params, decay=cfg.ema_decay, foreach=True)


def _saved_averages(checkpoint: Path, names: list[str]) -> dict[str, torch.Tensor]:
    """The moving averages a checkpoint keeps of the parameters `names` (one EMA update per optimizer step, so
    the average's step count is the checkpoint's step)."""
    saved = load_ema(checkpoint)
    missing = [n for n in names if saved is None or n not in saved]
    if missing:
        raise CheckpointMismatchError(f"{checkpoint} keeps no moving average of {missing[0]!r} (+{len(missing) - 1} "
                                      "more): it was trained without ema_decay; restart (--restart) to train with it")
    return saved


def _to_device(batch, device):
    """Tensors of a (nested) batch moved to the device; everything else as is."""
    if torch.is_tensor(batch):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch
