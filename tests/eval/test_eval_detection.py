"""The token-subset devkit evaluation equals DetectionEval on a whole split, and scores subsets."""

import numpy as np
import pytest

from tpsdrive.data.world.writer import token
from tpsdrive.eval.detection import evaluate_split, evaluate_tokens


def _noisy_predictions(world, rng):
    """The generator's GT boxes with position noise and random scores, for every keyframe."""
    preds, poses = {}, {}
    for r in world.results:
        for k, cap in enumerate(r.captures):
            tok = token(r.scenario.name, "sample", k)
            boxes = cap.boxes.select(cap.boxes.num_lidar_pts > 0)
            boxes.center = boxes.center + rng.normal(0.0, 0.4, boxes.center.shape)
            preds[tok] = (boxes, rng.uniform(0.05, 1.0, len(boxes)))
            poses[tok] = cap.ego_pose
    return preds, poses


def test_token_subset_equals_detection_eval_on_a_whole_split(world, world_nusc, tmp_path):
    preds, poses = _noisy_predictions(world, np.random.default_rng(0))
    full = evaluate_split(world_nusc, "synthetic_all", preds, poses, tmp_path / "split")
    subset = evaluate_tokens(world_nusc, preds, poses, tmp_path / "tokens")
    assert 0.2 < full["map"] < 0.99, "noisy predictions: a non-trivial score"
    for key in ("nds", "map", "trans_err", "scale_err", "orient_err", "vel_err", "attr_err"):
        assert subset[key] == pytest.approx(full[key], abs=1e-12), key


def test_token_subset_scores_only_the_given_keyframes(world, world_nusc, tmp_path):
    preds, poses = _noisy_predictions(world, np.random.default_rng(1))
    later = {t: p for t, p in preds.items() if not world_nusc.get("sample", t)["prev"] == ""}  # keyframes with a past
    assert len(later) < len(preds)
    sub = evaluate_tokens(world_nusc, later, poses, tmp_path / "later")
    assert 0.2 < sub["map"] < 0.99
    with pytest.raises(ValueError, match="do not cover split 'synthetic_all'"):  # a split needs all its keyframes
        evaluate_split(world_nusc, "synthetic_all", later, poses, tmp_path / "split")
