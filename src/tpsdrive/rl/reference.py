"""The frozen Stage-2 reference pi_ref of Stage 3, held as a snapshot instead of a second model.

    ref = SnapshotReference(policy)          # after freezing: the backbone's trainable tensors now
    with ref.swapped_in():                   # the policy's backbone computes pi_ref inside
        logp_ref, _ = world_logprobs(policy, ...)

pi_ref differs from the policy only in what Stage 3 trains in the backbone (LoRA factors, the new
token rows' deltas, decoder layers trained in full): everything else of the backbone is frozen
and so still holds its Stage-2 values, and only the backbone enters `world_logprobs` (the
planner and the residual heads do not). So pi_ref is the policy with those tensors at their
Stage-2 values: the snapshot keeps a copy of them alone (for Qwen3.5-VL-2B with LoRA: the
adapter and the token rows, tens of MB, instead of a second 2B-parameter model), and
`swapped_in` points each parameter at its snapshot for a no-grad pass and back afterwards
(parameter objects, their gradients and the optimizer's state untouched; restored on error).
The snapshot moves to the parameters' device on first use, so it follows the policy onto the
accelerator wherever the training loop puts it.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn

__all__ = ["SnapshotReference"]


class SnapshotReference:
    """pi_ref: the Stage-2 values of `model.backbone`'s trainable parameters (module docstring)."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        self.params = [(n, p) for n, p in model.backbone.named_parameters() if p.requires_grad]
        self.values = [p.detach().clone() for _, p in self.params]

    @property
    def names(self) -> list[str]:
        """The backbone parameters the snapshot holds (those trainable when it was taken)."""
        return [n for n, _ in self.params]

    def numel(self) -> int:
        """Elements held (what the reference costs beyond the policy)."""
        return sum(v.numel() for v in self.values)

    @contextmanager
    def swapped_in(self) -> Iterator[nn.Module]:
        """Inside: the model computes pi_ref under no_grad; afterwards every parameter holds its own values again."""
        current = [p.data for _, p in self.params]
        for i, ((_, p), v) in enumerate(zip(self.params, self.values)):
            if v.device != p.device or v.dtype != p.dtype:
                self.values[i] = v = v.to(device=p.device, dtype=p.dtype)
        try:
            with torch.no_grad():
                for (_, p), v in zip(self.params, self.values):
                    p.data = v
                yield self.model
        finally:
            for (_, p), c in zip(self.params, current):
                p.data = c
