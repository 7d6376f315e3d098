"""The generator's own ground truth, scored by the official nuScenes detection evaluation.

If the writer, `boxes_to_results` and the devkit agree on every convention (size order,
quaternion, frames, class names, attributes), submitting the simulator's boxes as
predictions scores a perfect mAP with ~zero TP errors. A negative control (boxes shifted by
3 m) proves the evaluation used here can fail.
"""

from __future__ import annotations

import os

import numpy as np

from tpsdrive.constants import DETECTION_CLASSES
from tpsdrive.data.world.generate import scene_name
from tpsdrive.data.world.writer import token
from tpsdrive.eval.nuscenes_results import boxes_to_results, write_results


SPLIT = "synthetic_all"


def _gt_results(world, shift_x_m: float = 0.0) -> dict[str, list[dict]]:
    """sample token -> results records of the simulator's boxes (global frame), every keyframe of every scene."""
    results = {}
    for res in world.results:
        name = scene_name(res.index)
        for k, cap in enumerate(res.captures):
            # The devkit drops GT boxes with no lidar (or radar) points (filter_eval_boxes), but never
            # predictions: a point-less GT box submitted as a prediction would be a false positive.
            boxes = cap.boxes.select(cap.boxes.num_lidar_pts > 0)
            records = boxes_to_results(boxes, cap.ego_pose, token(name, "sample", k))
            for r in records:
                r["translation"][0] += shift_x_m  # global x
            results[token(name, "sample", k)] = records  # every sample, even one without boxes
    return results


def _evaluate(world, world_nusc, tmp_path, results):
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    path = os.path.join(tmp_path, "results.json")
    write_results(path, results, modality="privileged")
    ev = DetectionEval(world_nusc, config_factory("detection_cvpr_2019"), path, eval_set=SPLIT,
                       output_dir=os.path.join(tmp_path, "eval"), verbose=False)
    metrics, _ = ev.evaluate()
    return metrics


def test_results_cover_the_whole_split(world, world_nusc):
    from nuscenes.eval.common.loaders import get_samples_of_custom_split

    split_tokens = set(get_samples_of_custom_split(SPLIT, world_nusc))
    assert split_tokens == set(_gt_results(world))
    assert len(split_tokens) == sum(len(r.captures) for r in world.results)


def test_generator_gt_scores_perfect_map(world, world_nusc, tmp_path):
    metrics = _evaluate(world, world_nusc, tmp_path, _gt_results(world))
    summary = metrics.serialize()
    print(f"mAP={metrics.mean_ap:.6f} NDS={metrics.nd_score:.6f} tp_errors={summary['tp_errors']}")
    assert abs(metrics.mean_ap - 1.0) < 1e-9, summary["mean_dist_aps"]
    per_class = summary["mean_dist_aps"]
    assert set(per_class) == set(DETECTION_CLASSES)
    for cls in DETECTION_CLASSES:  # AP 1.0 for a class means it had GT boxes and was evaluated
        assert abs(per_class[cls] - 1.0) < 1e-9, (cls, per_class[cls])
    tp = summary["tp_errors"]
    for err in ("trans_err", "scale_err", "orient_err", "attr_err"):
        assert np.isfinite(tp[err]) and tp[err] < 0.01, (err, tp[err], summary["label_tp_errors"])
    # The devkit derives GT velocity by finite differences of the annotation centres between the
    # previous and next keyframe (nusc.box_velocity, central over 1 s), while the predictions carry
    # the simulator's instantaneous velocity: braking, accelerating and turning make them differ, so
    # mAVE is small but not zero.
    mave = tp["vel_err"]
    print(f"mAVE={mave:.4f} m/s")
    assert np.isfinite(mave) and mave < 0.5, summary["label_tp_errors"]


def test_shifted_boxes_fail(world, world_nusc, tmp_path):
    """Negative control: a 3 m error matches only under the 4 m threshold, so mAP drops to ~0.25."""
    metrics = _evaluate(world, world_nusc, tmp_path, _gt_results(world, shift_x_m=3.0))
    print(f"shifted mAP={metrics.mean_ap:.4f}")
    assert metrics.mean_ap < 0.5
