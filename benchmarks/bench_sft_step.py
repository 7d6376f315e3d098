"""One Stage-2 SFT step (forward + backward + AdamW) against the FLOP floor of this CPU, per preset.

    .venv/bin/python benchmarks/bench_sft_step.py                          # demo and learn presets, 2 threads
    .venv/bin/python benchmarks/bench_sft_step.py --config configs/learn.yaml --threads 1 --repeats 5

For each preset the model of `stage2.model` (TPS-Drive*, the ego-status variant) is built from the
config (tiny random backbone) and trained on a batch of `stage2.batch_size` sequences of random
codes with a valid s_t: N current + N future codes, the scene text, the action span (~1,460
tokens at N = 625). Printed:

    step          wall time of one optimizer step (best of --repeats after one warm-up step), and
                  the same step with scheduled sampling off (its extra no-grad forward)
    FLOPs         fwd + bwd FLOPs of the step, counted by torch.utils.flop_counter (matmuls /
                  convolutions / attention; elementwise ops are not counted)
    floor         the time this CPU takes for a square fp32 matmul of the same FLOPs, timed in the
                  same run (the best the step could do if every FLOP ran at matmul speed)
    ratio         step / floor: how far the step is from compute-bound

The floor is the reference the ratio is measured against, in the same process and thread count.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from tpsdrive.config import load_config
from tpsdrive.data.scene.template import SceneStruct, SceneTemplate
from tpsdrive.keys import OUT_LOSS
from tpsdrive.types import EgoKinematics
from tpsdrive.vlm.model import TPSDriveModel

SCENE = SceneStruct(area="intersection", lanes="2", crosswalk="10-20m", lighting="day", weather="clear", signal="red",
                    lead="slower", lead_distance="10-20m", vru="none", vru_distance=None, speed="5-10m/s",
                    stopping_distance="10-20m", surface="dry", command="left")


def batch_of(model: TPSDriveModel, b: int, seed: int = 0) -> dict:
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    side = int(cfg.num_cells ** 0.5)
    kin = EgoKinematics(velocity=np.array([6.0, 0.1]), acceleration=np.array([0.2, 0.0]), yaw_rate=0.05, source="can_bus")
    text = SceneTemplate().render(SCENE)
    seqs = [model.builder.build(None, torch.randint(0, cfg.num_codes, (side, side), generator=g), 0, kin, text,
                                torch.randint(0, cfg.num_codes, (side, side), generator=g)) for _ in range(b)]
    x = torch.linspace(0, 30, 8)
    traj = torch.stack([x, torch.zeros(8), torch.zeros(8)], -1).expand(b, 8, 3).clone()
    def residual():  # (B, L-1, N) codes of the residual levels
        return torch.randint(0, cfg.residual_codebook_size, (b, cfg.num_residual_levels, cfg.num_cells), generator=g)

    return model.builder.collate(seqs, residual_codes=residual(), current_residual_codes=residual(),
                                 trajectory=traj, trajectory_valid=torch.ones(b, 8, dtype=torch.bool),
                                 ego_status=torch.from_numpy(np.stack([kin.vector()] * b)))


def time_step(model: TPSDriveModel, batch: dict, repeats: int) -> float:
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    best = float("inf")
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        model(batch)[OUT_LOSS].backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if i:  # the first step warms up the allocator and kernels
            best = min(best, time.perf_counter() - t0)
    return best


def step_flops(model: TPSDriveModel, batch: dict) -> int:
    with FlopCounterMode(display=False) as counter:
        model(batch)[OUT_LOSS].backward()
    model.zero_grad(set_to_none=True)
    return int(counter.get_total_flops())


def matmul_floor(flops: int, repeats: int) -> float:
    """Seconds of square fp32 matmuls (n = 1024) totalling `flops`, best of `repeats`."""
    n = 1024
    a, b = torch.randn(n, n), torch.randn(n, n)
    per = 2 * n ** 3
    k = max(1, round(flops / per))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(k):
            torch.mm(a, b)
        best = min(best, (time.perf_counter() - t0) * flops / (k * per))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", nargs="*", default=["configs/demo.yaml", "configs/learn.yaml"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print("| preset | step (s) | no scheduled sampling (s) | GFLOPs | floor (s) | ratio |")
    print("|:---|---:|---:|---:|---:|---:|")
    for path in args.config:
        cfg = load_config(path)
        m = cfg.stage2.model
        m = dataclasses.replace(m, prompt=dataclasses.replace(m.prompt, ego_status=True))
        torch.manual_seed(0)
        model = TPSDriveModel(m).fit_planner_normalizer(torch.randn(16, 8, 3), torch.randn(16, 5),
                                                      torch.zeros(16, dtype=torch.long)).train()
        batch = batch_of(model, cfg.stage2.batch_size)
        step = time_step(model, batch, args.repeats)
        flops = step_flops(model, batch)
        floor = matmul_floor(flops, args.repeats)
        model.config = dataclasses.replace(m, scheduled_sampling=0.0)
        no_ss = time_step(model, batch, args.repeats)
        print(f"| {path} | {step:.2f} | {no_ss:.2f} | {flops / 1e9:.1f} | {floor:.2f} | {step / floor:.1f} |")


if __name__ == "__main__":
    main()
