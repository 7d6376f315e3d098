"""The forecasting baselines, as agents that forecast world codes and plan nothing (scored by eval/score.py).

    PersistenceAgent(planner)                   future codes = the tokenizer's codes of B_t
    PersistenceAgent(planner, compensate=True)  the same, moved back by the rows the ego covers in dt
    OracleAgent(planner, reader)                the tokenizer's codes of the TRUE B_{t+dt}: the ceiling of any forecast

`planner` is the TPS-Drive whose tokenizer and detection heads the forecast is compared with
(vlm/inference.py `TPSDrive`: `encode(bevs)`, `detect(codes, head)`, `head`, `frozen_head`): the
baselines are decoded and detected exactly as its forecast is, so their NDS is comparable.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..constants import KEYFRAME_DT_S
from ..types import Sample, Targets
from .agent import Agent, AgentOutput

__all__ = ["OracleAgent", "PersistenceAgent", "shift_rows"]


def shift_rows(codes: np.ndarray, rows: int) -> np.ndarray:
    """(..., H', W') token codes of B_t -> the same map moved `rows` rows back (towards the bottom edge): cell
    (r, c) gets the code of (r - rows, c), what a static world looks like after the ego drove `rows` tokens
    forward (row 0 is the front edge). The first `rows` rows, whose source is off the map, keep their own codes."""
    rows = int(rows)
    if rows < 0:
        raise ValueError(f"shift_rows: rows={rows} must be >= 0 (the ego drives forward)")
    out = codes.copy()
    if 0 < rows < codes.shape[-2]:
        out[..., rows:, :] = codes[..., :-rows, :]
    return out


def _encode(planner, bevs: list) -> np.ndarray:
    if any(b is None for b in bevs):
        raise ValueError("the forecasting baselines need samples with a BEV (read with TPSDrive.make_reader)")
    return planner.encode(bevs).numpy()  # (B, L, H', W')


class _ForecastBaseline(Agent):
    """A forecast made from `planner`'s tokenizer, decoded and detected by `planner` (module docstring)."""

    reads_bev = True

    def __init__(self, planner) -> None:
        self.planner = planner

    @property
    def forecast_decoder(self):
        return self.planner

    def describe(self) -> dict:
        return {"head": self.planner.head_kind}


class PersistenceAgent(_ForecastBaseline):
    """Persistence: B_t's codes stand in for B_{t+dt}.

    compensate: ego-motion-compensated persistence: the codes moved back by round(max(v_x, 0) * dt / token
        size) rows (`shift_rows`; constant velocity from the kinematics at t, so a baseline WITH ego status).
        Needs `grid` (the BEV grid, for the token size) and `delta_keyframes` (dt = delta_keyframes * 0.5 s).
    """

    def __init__(self, planner, compensate: bool = False, grid=None, delta_keyframes: int | None = None) -> None:
        if compensate and (grid is None or delta_keyframes is None):
            raise ValueError("PersistenceAgent(compensate=True) needs the BEV grid and dt (reader.bev_source.grid, "
                             "reader.delta_keyframes)")
        super().__init__(planner)
        self.compensate, self.grid = compensate, grid
        self.dt_s = (delta_keyframes or 0) * KEYFRAME_DT_S
        self.name = "Persistence (ego-motion compensated)" if compensate else "Persistence (current codes)"

    def plan(self, samples: Sequence[Sample], targets: Sequence[Targets] | None = None) -> list[AgentOutput]:
        if not samples:
            return []
        codes = _encode(self.planner, [s.bev for s in samples])
        if self.compensate:
            token_m = self.grid.resolution_m * self.grid.shape[0] / codes.shape[-2]
            codes = np.stack([shift_rows(c, round(max(float(s.kinematics.velocity[0]), 0.0) * self.dt_s / token_m))
                              for c, s in zip(codes, samples)])
        return [AgentOutput(s.token, world_codes=c) for s, c in zip(samples, codes)]


class OracleAgent(_ForecastBaseline):
    """The forecast ceiling: the tokenizer's codes of the true B_{t+dt} (privileged: it reads the future
    keyframe through `reader`, the reader the scorer reads, with its BEV source)."""

    name = "Oracle (tokenizer codes of the true B_t+Δt: the ceiling)"
    requires_targets = True

    def __init__(self, planner, reader) -> None:
        super().__init__(planner)
        self.reader = reader
        self._index = {tok: i for i, tok in enumerate(reader.sample_tokens)}

    def plan(self, samples: Sequence[Sample], targets: Sequence[Targets] | None = None) -> list[AgentOutput]:
        if targets is None:
            raise ValueError("OracleAgent.plan needs the targets (it reads the future keyframe)")
        out = [AgentOutput(s.token) for s in samples]
        have = [i for i, t in enumerate(targets) if t.future_token is not None]
        if have:
            codes = _encode(self.planner, [self.reader[self._index[targets[i].future_token]][0].bev for i in have])
            for i, c in zip(have, codes):
                out[i].world_codes = c
        return out
