"""L2 error of a TPS-Drive run's plans at each 0.5-s step, next to constant velocity's, on one split.

    .venv/bin/python scripts/per_horizon_l2.py RUN/stage2 DATAROOT [SPLIT]

Every keyframe of SPLIT (default synthetic_val) with all 8 future poses valid is planned once with
`TPSDrive.plan` (greedy, the run's decoding); constant velocity rolls the keyframe's velocity out
in a straight line. Printed: the mean L2 (m) at 0.5 ... 3 s for both, over the keyframes, and the
same for the keyframes with at least 1 s of history (their scene's third keyframe on). Used in the
README (*Does it learn?*) to see where the variant without ego status loses to constant velocity.
"""
import sys
from collections import defaultdict

import numpy as np

from tpsdrive.constants import KEYFRAME_DT_S
from tpsdrive.vlm.inference import TPSDrive, reader_of_run, run_config_of

STEPS = 6  # 0.5 ... 3 s


def main() -> None:
    run, dataroot = sys.argv[1], sys.argv[2]
    split = sys.argv[3] if len(sys.argv) > 3 else "synthetic_val"
    tp = TPSDrive.from_pretrained(f"{run}/model")
    reader = reader_of_run(run_config_of(f"{run}/model"), dataroot, split)
    t = np.arange(1, STEPS + 1)[:, None] * KEYFRAME_DT_S  # (6, 1) s
    errors = {"model": [], "cv": []}
    history, seen = [], defaultdict(int)
    for b in range(0, len(reader), 16):
        items = [reader[i] for i in range(b, min(len(reader), b + 16))]
        for (sample, target), out in zip(items, tp.plan([s for s, _ in items])):
            k = seen[sample.scene_token]
            seen[sample.scene_token] += 1
            if not np.asarray(target.trajectory.valid).all():
                continue
            gt = np.asarray(target.trajectory.poses)[:STEPS, :2]
            cv = np.asarray(sample.kinematics.velocity, float)[None, :2] * t
            errors["model"].append(np.linalg.norm(np.asarray(out.trajectory)[:STEPS, :2] - gt, axis=1))
            errors["cv"].append(np.linalg.norm(cv - gt, axis=1))
            history.append(k >= 2)
    history = np.array(history)
    print(f"{split}: {len(history)} keyframes with a full future ({history.sum()} with >= 1 s of history)")
    print("horizon (s)       " + " ".join(f"{h:5.1f}" for h in t[:, 0]))
    for name, e in errors.items():
        e = np.stack(e)
        print(f"{name:5s} all       " + " ".join(f"{x:5.2f}" for x in e.mean(0)))
        print(f"{name:5s} >= 1 s    " + " ".join(f"{x:5.2f}" for x in e[history].mean(0)))


if __name__ == "__main__":
    main()
