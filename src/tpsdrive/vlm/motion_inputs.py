"""B_t's ego-motion planes in the VLM's input, unquantised: a continuous offset on the current map's cells.

The temporal BEV carries the ego's own motion as constant planes (`BEVHistoryConfig.ego_motion`:
per history offset h the mean vx, vy and yaw rate over [t - h, t], from the poses): the analog of
the CAN-bus signal BEVFormer adds to every BEV query, which is how the paper's model without ego
status still sees its speed. The per-cell VQ quantises each cell's whole feature vector, map
content and planes together, so a map-wide scalar survives only coarsely: a kernel ridge probe of
the learn preset's primary codes recovers the ego speed to 1.12 m/s RMSE (README, *Does it
learn?*), and the planner of the variant without ego status is left guessing its speed. Here the
planes' values m (B, n_motion) reach the VLM without quantisation, as BEVFormer's CAN-bus
features reach its BEV encoder unquantised:

    x_n = E_tok[<bev_{z(1)_n}>] + W m + b        (n = 1..N, every cell of the prompt's current map)

with W, b zero-initialised (the model starts as the one without it; the gradient of a zero map
is not zero, so it trains from step 1). Only the CURRENT map gets the offset; every other
position's is 0. `WorldModelConfig.motion_inputs` turns it on (off: the paper's token-only
prompt, a documented departure when on); it enters every pass over a prompt through
`TPSDriveModel.input_offsets`, as the residual inputs do (residual_inputs.py).

What m holds (`WorldModelConfig.motion_source`):
- "planes": the BEV's ego-motion planes, the mean motion over each history window from the past
  poses (6 values with the offsets 0.5 / 1 s). They lag the present: on the learn preset's world 0
  they give the current speed to 0.38 m/s RMSE at best (a ridge fit on the training keyframes
  that have a history), so the plan trails constant velocity over its first 2 s (README, *Does it
  learn?*, per horizon).
- "can_bus": the ego's kinematics at t (vx, vy, ax, ay, yaw rate, `EgoKinematics.vector`, scaled
  like the planes): what BEVFormer's can_bus vector carries into every BEV query (the CAN bus's
  velocity, acceleration and rotation rate), so the variant "without ego status" reads its current
  motion through the BEV as BEVFormer-based planners do. It needs no history planes. It is the
  channel through which such planners see their ego status (the AD-MLP / BEV-Planner argument);
  the model without it is the stricter variant.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from ..data.bev import VELOCITY_SCALE_MPS, YAW_RATE_SCALE_RPS
from ..data.sft_dataset import SFTSamples
from .persistence_prior import current_map_positions
from .vocab import SpatialVocab

__all__ = ["CAN_BUS_SCALES", "MOTION_SOURCES", "MotionInputEmbedding", "can_bus_values", "motion_values",
           "with_motion_source"]

MOTION_SOURCES = ("planes", "can_bus")
# "can_bus" divides (vx, vy, ax, ay, yaw rate) by these so that each value is O(1), as the planes' are
# (data/bev.py: VELOCITY_SCALE_MPS, YAW_RATE_SCALE_RPS; accelerations of a car are a few m/s^2)
CAN_BUS_SCALES = (VELOCITY_SCALE_MPS, VELOCITY_SCALE_MPS, 2.0, 2.0, YAW_RATE_SCALE_RPS)


def can_bus_values(kinematics: np.ndarray) -> np.ndarray:
    """(..., 5) kinematics (vx, vy m/s, ax, ay m/s^2, yaw rate rad/s) -> (..., 5) float32 "can_bus" motion values."""
    k = np.asarray(kinematics, dtype=np.float32)
    if k.shape[-1] != len(CAN_BUS_SCALES):
        raise ValueError(f"can_bus motion values need (..., {len(CAN_BUS_SCALES)}) kinematics (vx, vy, ax, ay, yaw "
                         f"rate), got shape {k.shape}")
    if not np.isfinite(k).all():
        raise ValueError("can_bus motion values: the kinematics hold NaN / inf; expected finite (vx, vy, ax, ay, yaw rate)")
    return k / np.asarray(CAN_BUS_SCALES, dtype=np.float32)


def motion_values(source: str, planes: np.ndarray, kinematics: np.ndarray | None) -> np.ndarray:
    """The model's motion inputs m (B, n_motion) float32: the planes' values (B, n_planes) for "planes", the scaled
    kinematics (B, 5) for "can_bus" (module docstring)."""
    if source == "planes":
        return np.asarray(planes, dtype=np.float32)
    if source == "can_bus":
        if kinematics is None:
            raise ValueError("motion_source='can_bus' needs the ego kinematics at t (Sample.kinematics), got None")
        return can_bus_values(kinematics)
    raise ValueError(f"motion_source={source!r}: expected one of {MOTION_SOURCES}")


def with_motion_source(samples: SFTSamples, source: str) -> SFTSamples:
    """SFT samples whose `current_motion` is the model's m: as encoded (the planes) for "planes", the scaled
    kinematics for "can_bus". The cache keeps the planes, so one cache serves both sources."""
    if source == "planes":
        return samples
    return dataclasses.replace(samples, current_motion=motion_values(source, samples.current_motion, samples.kinematics))


class MotionInputEmbedding(nn.Module):
    """W (n_motion -> D) and b, zero-initialised (module docstring)."""

    def __init__(self, num_motion: int, hidden_size: int) -> None:
        super().__init__()
        if num_motion < 1:
            raise ValueError(f"MotionInputEmbedding: num_motion={num_motion} must be >= 1 (the BEV's ego-motion planes)")
        self.num_motion = int(num_motion)
        self.proj = nn.Linear(self.num_motion, hidden_size)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, input_ids: torch.Tensor, motion: torch.Tensor, vocab: SpatialVocab,
                num_cells: int) -> torch.Tensor:
        """(B, T) prompt ids holding the current map after `<bev>`, (B, n_motion) the planes' values
        -> (B, T, D) offsets to the input embeddings: W m + b at each of the map's N cells, 0 elsewhere."""
        m = torch.as_tensor(motion).float().to(self.proj.weight.device)
        if m.dim() != 2 or m.shape[1] != self.num_motion or m.shape[0] != input_ids.shape[0]:
            raise ValueError(f"motion inputs must be ({input_ids.shape[0]}, {self.num_motion}) ego-motion values, "
                             f"got {tuple(m.shape)}")
        if not bool(torch.isfinite(m).all()):
            raise ValueError("motion inputs hold non-finite values (NaN / inf): expected the BEV's finite planes")
        emb = self.proj(m)  # (B, D)
        b, d = emb.shape
        at = current_map_positions(input_ids, vocab, num_cells).to(emb.device)  # (B, N)
        out = emb.new_zeros(b, input_ids.shape[1], d)
        return out.scatter(1, at[..., None].expand(-1, -1, d), emb[:, None, :].expand(-1, num_cells, -1))
