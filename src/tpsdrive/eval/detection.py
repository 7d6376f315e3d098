"""Detection metrics through the nuScenes devkit's own `DetectionEval` (never re-implemented).

`evaluate_split` scores ego-frame boxes of every keyframe of a split: they are written with
`nuscenes_results.boxes_to_results` (global frame, the keyframe's ego pose) and evaluated with
config `detection_cvpr_2019`. Returns NDS, mAP, the five TP errors and per-class AP.

`evaluate_tokens` scores an arbitrary set of keyframes — e.g. the future-frame (t+Δt)
evaluation, which covers only keyframes that have a forecast. `DetectionEval` asserts that
predictions cover a whole split, so `token_subset_eval` builds the same state from the
devkit's own pieces (`load_prediction_of_sample_tokens`, `load_gt_of_sample_tokens`,
`add_center_dist`, `filter_eval_boxes`) and inherits the devkit's `evaluate()` unchanged (the
accumulate / calc_ap / calc_tp loop); on a whole split both give identical metrics (a test).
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


def token_subset_eval(nusc, config, result_path: str, sample_tokens: list[str], output_dir: str):
    """A devkit `DetectionEval` whose state is built, with the devkit's own loaders, for a token subset.

    Its `evaluate()` is the devkit's, unchanged; only the choice of samples differs from
    `DetectionEval.__init__` (which insists on a whole split).
    """
    from nuscenes.eval.common.loaders import (add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens,
                                              load_prediction_of_sample_tokens)
    from nuscenes.eval.detection.data_classes import DetectionBox
    from nuscenes.eval.detection.evaluate import DetectionEval

    ev = DetectionEval.__new__(DetectionEval)
    ev.nusc, ev.result_path, ev.eval_set, ev.output_dir, ev.verbose, ev.cfg = (
        nusc, result_path, "token_subset", output_dir, False, config)
    ev.plot_dir = str(Path(output_dir) / "plots")
    Path(ev.plot_dir).mkdir(parents=True, exist_ok=True)
    ev.pred_boxes, ev.meta = load_prediction_of_sample_tokens(result_path, config.max_boxes_per_sample, DetectionBox,
                                                              sample_tokens=list(sample_tokens))
    ev.gt_boxes = load_gt_of_sample_tokens(nusc, list(sample_tokens), DetectionBox)
    ev.pred_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, ev.pred_boxes), config.class_range)
    ev.gt_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, ev.gt_boxes), config.class_range)
    ev.sample_tokens = ev.gt_boxes.sample_tokens
    return ev


def _summary(metrics) -> dict:
    m = metrics.serialize()
    return {"nds": float(m["nd_score"]), "map": float(m["mean_ap"]),
            **{k: float(v) for k, v in m["tp_errors"].items()},
            "class_ap": {k: float(v) for k, v in m["mean_dist_aps"].items()}}


def _write(predictions, ego_poses, out_dir: Path) -> Path:
    results = {tok: boxes_to_results(boxes, ego_poses[tok], tok, scores) for tok, (boxes, scores) in predictions.items()}
    path = out_dir / "results.json"
    write_results(str(path), results, modality="privileged")
    return path


def evaluate_tokens(nusc, predictions: dict[str, tuple[Boxes, np.ndarray]], ego_poses: dict[str, Pose],
                    out_dir: str | Path) -> dict:
    """Devkit metrics over exactly the keyframes in `predictions` (sample token -> (ego-frame boxes, scores))."""
    from nuscenes.eval.detection.config import config_factory

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = _write(predictions, ego_poses, out_dir)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        ev = token_subset_eval(nusc, config_factory("detection_cvpr_2019"), str(path), list(predictions), str(out_dir))
        metrics, _ = ev.evaluate()
    summary = _summary(metrics)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def evaluate_split(nusc, split: str, predictions: dict[str, tuple[Boxes, np.ndarray]], ego_poses: dict[str, Pose],
                   out_dir: str | Path) -> dict:
    """predictions: sample token -> (boxes in that keyframe's ego frame, scores); every token of the split."""
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = _write(predictions, ego_poses, out_dir)
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        try:
            ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), split, str(out_dir), verbose=False)
        except (KeyError, AssertionError) as e:
            raise ValueError(f"predictions for {len(predictions)} keyframes do not cover split {split!r} "
                             f"({type(e).__name__}: {e}); score a subset with evaluate_tokens") from None
        metrics, _ = ev.evaluate()
    summary = _summary(metrics)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary
