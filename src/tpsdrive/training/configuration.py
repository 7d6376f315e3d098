"""The training sections of the config: one run's optimisation budget (`TrainConfig`) and the planner's own
schedule after the SFT steps (`PlannerFitConfig`, training/planner_fit.py).

Apart from the loop so that the composition root (config.py) reads them without importing the training code.
"""

from __future__ import annotations

from dataclasses import dataclass

MIXED_PRECISION = ("fp32", "bf16", "fp16", "auto")  # fp32 = Accelerate's "no" (YAML reads a bare no as false)
CONDITIONS = ("decoded", "teacher_forced")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation budget and bookkeeping of one training run."""

    steps: int = 200
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # max global grad norm; 0 = off
    warmup_steps: int = 0  # linear warm-up, then cosine decay to 10 % of lr
    log_every: int = 10
    save_every: int = 0  # 0 = only at the end
    seed: int = 0
    grad_accum_steps: int = 1  # micro-batches per optimizer step (per process); batch_size stays the global batch
    # "fp32" | "bf16" | "fp16" | "auto" (bf16 on a CUDA device that supports it, else fp32); Accelerate's
    # autocast. The config wins over `accelerate launch --mixed_precision`.
    mixed_precision: str = "fp32"
    # exponential moving average of the trained weights (diffusers' EMAModel, its warm-up (1 + s) / (10 + s) capped
    # at this decay): 0 = off; else the run's result (export, returned module) is the average, the checkpoint
    # keeps the raw weights beside it (`ema.safetensors`) so a resumed or extended run continues both exactly
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"{self.ema_decay=} must lie in [0, 1) (0 = no moving average)")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError(f"{self.steps=} and {self.batch_size=} must be >= 1")
        if self.grad_accum_steps < 1 or self.batch_size < self.grad_accum_steps:
            raise ValueError(f"{self.grad_accum_steps=} must lie in [1, batch_size={self.batch_size}]")
        if self.mixed_precision not in MIXED_PRECISION:
            raise ValueError(f"{self.mixed_precision=} must be one of {MIXED_PRECISION}")
        if self.lr <= 0:
            raise ValueError(f"{self.lr=} must be > 0")
        if self.warmup_steps < 0 or self.warmup_steps > self.steps:
            raise ValueError(f"{self.warmup_steps=} must lie in [0, steps={self.steps}]")
        if self.log_every < 1:
            raise ValueError(f"{self.log_every=} must be >= 1")
        if self.save_every < 0:
            raise ValueError(f"{self.save_every=} must be >= 0 (0 = only at the end)")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(f"{self.weight_decay=} and {self.grad_clip=} must be >= 0")


@dataclass(frozen=True)
class PlannerFitConfig(TrainConfig):
    """The planner's own schedule after the SFT steps (module docstring); TrainConfig's fields.

    condition: "decoded" (the states inference gives the planner) | "teacher_forced".
    decode_batch_size: prompts per constrained decode while the cache is built.
    noise_samples: noisings per trajectory per step here (the planner's train_noise_samples is
        for the SFT steps, where the batch is small; here a larger batch does the same job).
    max_conditions: 0 (every training sample) or at most this many samples, evenly spaced over the
        split (`condition_subset`), get a cached condition and train the planner: the decoded cache
        costs one constrained decode per sample (~0.6 s a prompt on 2 CPU cores for the learn preset),
        the largest part of the fit.
    """

    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    warmup_steps: int = 50
    log_every: int = 100
    condition: str = "decoded"
    decode_batch_size: int = 16
    noise_samples: int = 1
    max_conditions: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.condition not in CONDITIONS:
            raise ValueError(f"planner_fit.condition={self.condition!r} must be one of {CONDITIONS}")
        if self.max_conditions < 0:
            raise ValueError(f"planner_fit.max_conditions={self.max_conditions} must be >= 0 (0 = every sample)")
        for name in ("decode_batch_size", "noise_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"planner_fit.{name}={getattr(self, name)} must be >= 1")
