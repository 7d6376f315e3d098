"""Detection metrics through the nuScenes devkit's own `DetectionEval` (never re-implemented).

`evaluate_split` scores ego-frame boxes of every keyframe of a split: they are written with
`nuscenes_results.boxes_to_results` (global frame, the keyframe's ego pose) and evaluated with
config `detection_cvpr_2019`. Returns NDS, mAP, the five TP errors and per-class AP.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np

from ..frames import Pose
from ..types import Boxes
from .nuscenes_results import boxes_to_results, write_results


def evaluate_split(nusc, split: str, predictions: dict[str, tuple[Boxes, np.ndarray]], ego_poses: dict[str, Pose],
                   out_dir: str | Path) -> dict:
    """predictions: sample token -> (boxes in that keyframe's ego frame, scores); every token of the split."""
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {tok: boxes_to_results(boxes, ego_poses[tok], tok, scores) for tok, (boxes, scores) in predictions.items()}
    path = out_dir / "results.json"
    write_results(str(path), results, modality="privileged")
    with contextlib.redirect_stdout(io.StringIO()):
        ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), split, str(out_dir), verbose=False)
        metrics, _ = ev.evaluate()
    m = metrics.serialize()
    summary = {"nds": float(m["nd_score"]), "map": float(m["mean_ap"]),
               **{k: float(v) for k, v in m["tp_errors"].items()},
               "class_ap": {k: float(v) for k, v in m["mean_dist_aps"].items()}}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
