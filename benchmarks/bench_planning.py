"""Planning-metric speed (L2 / CR, docs/metrics.md §1) at nuScenes-val size, against the slow reference.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_planning.py [--samples 6019] [--ref-samples 20]

Inputs are random: 6019 samples (the nuScenes val size), 20 GT boxes per sample of mixed classes
with typical sizes, 14 anywhere on the grid and 6 near the GT path, pred = GT + noise. Prints the
time to build the occupancy (GT only, cacheable) and to score once it is built, per protocol.
The reference (tests/test_eval_planning.py: Python loops and shapely per cell) is timed on a
subset of ``--ref-samples`` samples and EXTRAPOLATED linearly to the full size (it says so).
Target from the issue: scoring < 1 s on one core for stp3 / uniad once the occupancy is built.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from synthetic_sample import TYPICAL_SIZES  # noqa: E402
from test_eval_planning import reference  # noqa: E402

from tpsdrive.constants import DETECTION_CLASSES  # noqa: E402
from tpsdrive.eval.planning import PlanningInputs, build_occupancy, score  # noqa: E402

CLASS_PROBS = np.array([0.45, 0.08, 0.03, 0.03, 0.03, 0.2, 0.04, 0.04, 0.05, 0.05])  # DETECTION_CLASSES order


def random_val(n: int, m: int, rng: np.random.Generator) -> dict:
    speed = rng.uniform(0.0, 12.0, (n, 1))
    turn = rng.uniform(-0.2, 0.2, (n, 1))
    k = np.arange(1, 7) * 0.5
    gt = np.stack([speed * k * np.cos(turn * k), speed * k * np.sin(turn * k)], -1)  # (n, 6, 2)
    pred = gt + rng.normal(0.0, 1.0, gt.shape)
    near = 6
    xy = rng.uniform(-50.0, 50.0, (n, 1, m, 2)) + rng.normal(0.0, 0.3, (n, 6, m, 2))  # slowly moving agents
    xy[:, :, :near] = gt[:, :, None] + rng.normal(0.0, 4.0, (n, 6, near, 2))
    cls = rng.choice(len(DETECTION_CLASSES), size=(n, m), p=CLASS_PROBS)
    lw = np.array([TYPICAL_SIZES[c][:2] for c in DETECTION_CLASSES])[cls]  # (n, m, 2)
    yaw = rng.uniform(-np.pi, np.pi, (n, 1, m, 1)) * np.ones((1, 6, 1, 1))
    boxes = np.concatenate([xy, np.broadcast_to(lw[:, None], (n, 6, m, 2)), yaw], -1)
    return dict(pred=pred, gt=gt, boxes=boxes, box_valid=rng.random((n, 6, m)) < 0.9, box_class=cls,
                box_visible=rng.random((n, m)) < 0.7, valid=np.ones(n, bool))


def timed(fn, repeats: int = 3):
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=6019)
    ap.add_argument("--boxes", type=int, default=20)
    ap.add_argument("--ref-samples", type=int, default=20)
    args = ap.parse_args()
    d = random_val(args.samples, args.boxes, np.random.default_rng(0))
    inputs = PlanningInputs(d["pred"], d["gt"], d["boxes"], d["box_valid"], d["box_class"], d["box_visible"], valid=d["valid"])
    sub = {k: v[: args.ref_samples] for k, v in d.items()}
    print(f"{args.samples} samples x 6 steps, {args.boxes} boxes each")
    for protocol in ("stp3", "uniad", "heading"):
        t_occ, occ = timed(lambda: build_occupancy(inputs, protocol), repeats=1 if protocol != "heading" else 3)
        t_score, res = timed(lambda: score(inputs, protocol, occ), repeats=3 if protocol != "heading" else 1)
        n_ref = args.ref_samples if protocol != "heading" else max(1, args.ref_samples // 2)
        t0 = time.perf_counter()
        reference({k: v[:n_ref] for k, v in sub.items()}, protocol)
        t_ref = (time.perf_counter() - t0) * args.samples / n_ref
        extra = f", {len(occ.cells) / 1e6:.1f} M occupied cells" if hasattr(occ, "cells") else ""
        print(f"{protocol:8s} occupancy {t_occ:7.3f} s{extra} | score {t_score:7.3f} s | "
              f"reference ~{t_ref:8.1f} s (timed on {n_ref} samples, extrapolated) | "
              f"ratio {t_ref / (t_occ + t_score):7.0f}x | CR avg {res['CR']['avg']:.2f} %")


if __name__ == "__main__":
    main()
