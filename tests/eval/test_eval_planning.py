"""Planning metrics (docs/metrics.md §1): a slow reference written here from the definition, hand cases, the CLI.

The reference loops over samples, steps, boxes and cells and tests cell centres against box
polygons with shapely (corners computed here), so it shares no geometry code with the
vectorised implementation.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely

from fixtures import real_layout as W
from tpsdrive.cli import main
from tpsdrive.constants import DETECTION_CLASSES
from tpsdrive.eval.planning import (ORIGIN_FOOTPRINT_I, ORIGIN_FOOTPRINT_J, PlanningInputs, build_occupancy,
                                    build_planning_npz, evaluate_planning, heading_from_waypoints, score)

CLS = {name: i for i, name in enumerate(DETECTION_CLASSES)}
VEHICLES = {"car", "bus", "construction_vehicle", "bicycle", "motorcycle", "truck", "trailer"}


# --- the reference, straight from metrics.md §1 ---


def _polygon(x, y, length, width, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(x + c * a * length / 2 - s * b * width / 2, y + s * a * length / 2 + c * b * width / 2)
           for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return shapely.Polygon(pts)


def _counts(protocol, cls, visible):
    name = DETECTION_CLASSES[cls]
    if protocol == "uniad":
        return name in VEHICLES
    return (name in VEHICLES and visible) or name == "pedestrian"


def _ref_f0():
    """Cells of the 0.5 m grid whose centres lie in the 4.084 x 1.85 rectangle centred at (0.5, 0)."""
    return [(i, j) for i in range(200) for j in range(200)
            if abs(i * 0.5 - 49.75 - 0.5) <= 4.084 / 2 and abs(j * 0.5 - 49.75) <= 1.85 / 2]


def _ref_collides_grid(x, y, polys):
    for i, j in _ref_f0():
        ci = min(max(math.trunc(i + x / 0.5), 0), 199)
        cj = min(max(math.trunc(j + y / 0.5), 0), 199)
        cx, cy = ci * 0.5 - 49.75, cj * 0.5 - 49.75
        if any(shapely.intersects_xy(p, cx, cy) for p in polys):  # intersects a point = covers it (boundary in)
            return True
    return False


def _ref_collides_heading(traj, k, polys):
    dx = traj[k][0] - (traj[k - 1][0] if k else 0.0)
    dy = traj[k][1] - (traj[k - 1][1] if k else 0.0)
    yaw = math.atan2(dy, dx) if math.hypot(dx, dy) >= 1.0 else 0.0
    x, y = traj[k]
    ego = _polygon(x + 0.5 * math.cos(yaw), y + 0.5 * math.sin(yaw), 4.084, 1.85, yaw)
    minx, miny, maxx, maxy = ego.bounds
    ii = np.arange(max(0, math.floor((minx + 50) / 0.1) - 2), min(1000, math.ceil((maxx + 50) / 0.1) + 2))
    jj = np.arange(max(0, math.floor((miny + 50) / 0.1) - 2), min(1000, math.ceil((maxy + 50) / 0.1) + 2))
    gx, gy = np.meshgrid((ii + 0.5) * 0.1 - 50, (jj + 0.5) * 0.1 - 50, indexing="ij")
    inside = shapely.intersects_xy(ego, gx, gy)
    return any(shapely.intersects_xy(p, gx[inside], gy[inside]).any() for p in polys)


def reference(d: dict, protocol: str) -> dict:
    n_all = len(d["pred"])
    valid = d.get("valid", np.ones(n_all, bool))
    l2 = [[0.0] * 6 for _ in range(n_all)]
    col = [[False] * 6 for _ in range(n_all)]
    for n in range(n_all):
        if not valid[n]:
            continue
        for k in range(6):
            l2[n][k] = math.hypot(d["pred"][n, k, 0] - d["gt"][n, k, 0], d["pred"][n, k, 1] - d["gt"][n, k, 1])
            polys = [_polygon(*d["boxes"][n, k, m]) for m in range(d["boxes"].shape[2])
                     if d["box_valid"][n, k, m] and _counts(protocol, d["box_class"][n, m], d["box_visible"][n, m])]
            if protocol == "heading":
                hit_pred = _ref_collides_heading(d["pred"][n], k, polys)
                hit_gt = _ref_collides_heading(d["gt"][n], k, polys)
            else:
                hit_pred = _ref_collides_grid(*d["pred"][n, k], polys)
                hit_gt = _ref_collides_grid(*d["gt"][n, k], polys)
            col[n][k] = hit_pred and not hit_gt
    idx = [n for n in range(n_all) if valid[n]]
    l2_step = [sum(l2[n][k] for n in idx) / len(idx) for k in range(6)]
    cr_step = [100.0 * sum(col[n][k] for n in idx) / len(idx) for k in range(6)]
    out = {"L2": {}, "CR": {}}
    for h, steps in (("1s", 2), ("2s", 4), ("3s", 6)):
        if protocol == "uniad":
            out["L2"][h], out["CR"][h] = l2_step[steps - 1], cr_step[steps - 1]
        else:
            out["L2"][h] = sum(l2_step[:steps]) / steps
            out["CR"][h] = sum(cr_step[:steps]) / steps if protocol == "stp3" else max(cr_step[:steps])
    for key in ("L2", "CR"):
        out[key]["avg"] = (out[key]["1s"] + out[key]["2s"] + out[key]["3s"]) / 3
    out["n"] = len(idx)
    return out


# --- random, collision-rich inputs ---


def random_inputs(rng: np.random.Generator, n: int = 24, m: int = 7) -> dict:
    speed = rng.uniform(0.0, 12.0, n)  # m/s; slow samples exercise the heading protocol's 1 m rule
    turn = rng.uniform(-0.3, 0.3, n)
    k = np.arange(1, 7) * 0.5
    gt = np.stack([speed[:, None] * k * np.cos(turn[:, None] * k), speed[:, None] * k * np.sin(turn[:, None] * k)], -1)
    gt[:3] += np.array([45.0, 0.0])  # near and past the grid border: the clamp
    gt[3, :, 1] -= 55.0
    pred = gt + rng.normal(0.0, 3.0, gt.shape)
    # boxes scattered around both trajectories so that many steps collide (pred and/or GT)
    anchor = np.where(rng.random((n, 1, m, 1)) < 0.6, pred[:, :, None, :], gt[:, :, None, :])  # (n, 6, m, 2)
    xy = anchor + rng.normal(0.0, 3.5, (n, 6, m, 2))
    sizes = rng.uniform([0.3, 0.3], [9.0, 2.8], (n, 1, m, 2)) * np.ones((1, 6, 1, 1))
    yaw = rng.uniform(-math.pi, math.pi, (n, 1, m, 1)) + rng.normal(0, 0.1, (n, 6, m, 1))
    boxes = np.concatenate([xy, sizes, yaw], -1)
    boxes[0, :, 0, :2] = [49.8, 0.3]  # a box on the grid border, where clamped footprints land
    return dict(
        pred=pred, gt=gt, boxes=boxes, box_valid=rng.random((n, 6, m)) < 0.8,
        box_class=rng.integers(0, len(DETECTION_CLASSES), (n, m)), box_visible=rng.random((n, m)) < 0.6,
        valid=rng.random(n) < 0.9,
    )


def _inputs(d: dict) -> PlanningInputs:
    return PlanningInputs(d["pred"], d["gt"], d["boxes"], d["box_valid"], d["box_class"], d["box_visible"], valid=d.get("valid"))


def _assert_matches(ours: dict, ref: dict) -> None:
    assert ours["n"] == ref["n"]
    for h in ("1s", "2s", "3s", "avg"):
        assert abs(ours["L2"][h] - ref["L2"][h]) < 1e-6
        assert ours["CR"][h] == pytest.approx(ref["CR"][h], abs=1e-9)  # same count of collisions


@pytest.mark.parametrize("protocol", ["stp3", "uniad"])
def test_matches_reference_grid_protocols(protocol):
    for seed in range(3):
        d = random_inputs(np.random.default_rng(seed))
        ours, ref = evaluate_planning(_inputs(d), protocol), reference(d, protocol)
        assert 0 < ours["CR"]["avg"] < 100  # collision-rich (about half the steps hit, pred or GT), not saturated
        _assert_matches(ours, ref)


def test_matches_reference_heading():
    d = random_inputs(np.random.default_rng(11), n=16, m=6)
    ours, ref = evaluate_planning(_inputs(d), "heading"), reference(d, "heading")
    assert ours["CR"]["3s"] > 0
    _assert_matches(ours, ref)


def test_occupancy_is_reusable_across_predictions():
    d = random_inputs(np.random.default_rng(5))
    inputs = _inputs(d)
    occ = build_occupancy(inputs, "stp3")
    other = _inputs({**d, "pred": d["pred"] + 1.0})
    assert score(other, "stp3", occ) == evaluate_planning(other, "stp3")


# --- hand-computed cases, one per rule ---

PROBE = (0.25, 0.25)  # a 0.2 m box here (relative to a waypoint on the 0.5 m lattice) covers exactly one cell
# centre of the footprint, that of cell (100, 100) of F0 shifted; on the 0.1 m grid it covers (0.25, 0.25).


def one_sample(pred, gt, boxes, classes, visible=None, steps=None):
    """One sample; boxes: list of (step 0..5, [x, y, l, w, yaw]) with their classes; one box slot each."""
    m = len(boxes)
    arr = np.zeros((1, 6, max(m, 1), 5))
    valid = np.zeros((1, 6, max(m, 1)), bool)
    for slot, (k, box) in enumerate(boxes):
        arr[0, k, slot] = box
        valid[0, k, slot] = True
    cls = np.array([[CLS[c] for c in classes] or [0]])
    vis = np.ones_like(cls, bool) if visible is None else np.array([visible or [True]])
    return PlanningInputs(np.asarray(pred, float)[None], np.asarray(gt, float)[None], arr, valid, cls, vis)


def probe_at(x, y, dx=PROBE[0], dy=PROBE[1], size=0.2):
    return [x + dx, y + dy, size, size, 0.0]


STRAIGHT = np.array([[2.0 * k, 0.0] for k in range(1, 7)])  # 4 m/s along +x, on the 0.5 m lattice
FAR = STRAIGHT + [0.0, -20.0]  # a GT path that meets none of the probes


def test_origin_footprint_is_the_32_documented_cells():
    cells = set(zip(ORIGIN_FOOTPRINT_I.tolist(), ORIGIN_FOOTPRINT_J.tolist()))
    assert cells == {(i, j) for i in range(97, 105) for j in range(98, 102)} == set(_ref_f0())
    # at the origin: the corner cells (104, 101) and (97, 98) collide, their outer neighbours do not
    still = np.zeros((6, 2))
    for (i, j), hit in (((104, 101), True), ((105, 101), False), ((104, 102), False), ((97, 98), True), ((96, 98), False)):
        box = [i * 0.5 - 49.75, j * 0.5 - 49.75, 0.1, 0.1, 0.0]
        r = evaluate_planning(one_sample(still, FAR, [(0, box)], ["car"]), "uniad")
        assert r["CR"]["1s"] == 0.0  # step 1 only: "1s" is step 2 under uniad
        r = evaluate_planning(one_sample(still, FAR, [(1, box)], ["car"]), "uniad")
        assert r["CR"]["1s"] == (100.0 if hit else 0.0), (i, j)


def test_footprint_clamps_at_the_grid_border():
    pred = STRAIGHT.copy()
    pred[1] = [60.0, 0.0]  # step 2 beyond the grid: every footprint row lands on i = 199
    on_border = [199 * 0.5 - 49.75, 100 * 0.5 - 49.75, 0.1, 0.1, 0.0]  # centre of cell (199, 100)
    where_ego_is = [60.5, 0.0, 4.0, 2.0, 0.0]  # the real ego box, off the grid: never occupies it
    assert evaluate_planning(one_sample(pred, FAR, [(1, on_border)], ["car"]), "uniad")["CR"]["1s"] == 100.0
    assert evaluate_planning(one_sample(pred, FAR, [(1, where_ego_is)], ["car"]), "uniad")["CR"]["1s"] == 0.0
    # negative side: trunc then clamp to 0
    pred[1] = [-70.0, -70.0]
    corner = [-49.75, -49.75, 0.1, 0.1, 0.0]
    assert evaluate_planning(one_sample(pred, FAR, [(1, corner)], ["car"]), "uniad")["CR"]["1s"] == 100.0


def test_step_where_gt_collides_is_not_counted_but_stays_in_the_denominator():
    box = probe_at(*STRAIGHT[1])
    both = one_sample(STRAIGHT, STRAIGHT, [(1, box)], ["car"])  # pred == gt: the GT itself collides at step 2
    assert evaluate_planning(both, "uniad")["CR"]["1s"] == 0.0
    alone = one_sample(STRAIGHT, FAR, [(1, box)], ["car"])
    two = PlanningInputs(*(np.concatenate([getattr(both, k), getattr(alone, k)]) for k in
                           ("pred", "gt", "boxes", "box_valid", "box_class", "box_visible")))
    r = evaluate_planning(two, "uniad")
    assert r["n"] == 2 and r["CR"]["1s"] == 50.0  # 1 of 2, not 1 of 1


def test_invisible_vehicle_pedestrian_and_cone_rules():
    box = [(1, probe_at(*STRAIGHT[1]))]  # meets the prediction at step 2 only
    invisible_car = one_sample(STRAIGHT, FAR, box, ["car"], visible=[False])
    assert evaluate_planning(invisible_car, "stp3")["CR"]["1s"] == 0.0
    assert evaluate_planning(invisible_car, "uniad")["CR"]["1s"] == 100.0
    visible_car = one_sample(STRAIGHT, FAR, box, ["car"], visible=[True])
    assert evaluate_planning(visible_car, "stp3")["CR"]["1s"] == 50.0  # mean of steps 1 (0 %) and 2 (100 %)
    for visible in (True, False):  # pedestrians: stp3 whatever the visibility, never uniad
        ped = one_sample(STRAIGHT, FAR, box, ["pedestrian"], visible=[visible])
        assert evaluate_planning(ped, "stp3")["CR"]["1s"] == 50.0
        assert evaluate_planning(ped, "uniad")["CR"]["1s"] == 0.0
        assert evaluate_planning(ped, "heading")["CR"]["1s"] == 100.0  # max over steps 1..2
    for name in ("traffic_cone", "barrier"):
        obj = one_sample(STRAIGHT, FAR, box, [name])
        assert all(evaluate_planning(obj, p)["CR"]["avg"] == 0.0 for p in ("stp3", "uniad", "heading"))


def test_avg_of_each_protocol():
    gt = STRAIGHT
    e = np.array([3.0, 4.0, 5.0, 6.0, 7.0, 8.0])  # per-step L2: pred is e_k to the left of the GT
    pred = gt + np.stack([np.zeros(6), e], -1)
    inputs = one_sample(pred, gt, [(1, probe_at(*pred[1])), (4, probe_at(*pred[4]))], ["car", "car"])
    # collisions at steps 2 and 5 only
    stp3, uniad, heading = (evaluate_planning(inputs, p) for p in ("stp3", "uniad", "heading"))
    assert stp3["L2"] == pytest.approx({"1s": 3.5, "2s": 4.5, "3s": 5.5, "avg": 4.5})
    assert stp3["CR"] == pytest.approx({"1s": 50.0, "2s": 25.0, "3s": 100 / 3, "avg": (50 + 25 + 100 / 3) / 3})
    assert uniad["L2"] == pytest.approx({"1s": 4.0, "2s": 6.0, "3s": 8.0, "avg": 6.0})
    assert uniad["CR"] == pytest.approx({"1s": 100.0, "2s": 0.0, "3s": 0.0, "avg": 100 / 3})
    assert heading["L2"] == stp3["L2"]
    assert heading["CR"] == pytest.approx({"1s": 100.0, "2s": 100.0, "3s": 100.0, "avg": 100.0})


def test_heading_protocol_rotates_the_ego_box():
    north = np.array([[0.0, 2.0 * k] for k in range(1, 7)])  # 4 m/s along +y: yaw 90 deg
    far = north + [-20.0, 0.0]
    side = [(1, probe_at(*north[1], dx=2.25, dy=0.25))]  # 2.25 m to the right of the path (+x)
    ahead = [(1, probe_at(*north[1], dx=0.25, dy=2.25))]  # 2.25 m ahead along +y
    hs = np.degrees(heading_from_waypoints(north[None]))[0]
    assert hs == pytest.approx([90.0] * 6)
    r = lambda tr, gt, b, p: evaluate_planning(one_sample(tr, gt, b, ["car"]), p)["CR"]["1s"]  # noqa: E731
    assert r(north, far, side, "uniad") == 100.0 and r(north, far, side, "heading") == 0.0
    assert r(north, far, ahead, "uniad") == 0.0 and r(north, far, ahead, "heading") == 100.0
    # below 1 m per step the yaw is 0: the box is not rotated, and the side probe is hit again
    slow = np.array([[0.0, 0.5 * k] for k in range(1, 7)])
    assert np.all(heading_from_waypoints(slow[None]) == 0.0)
    side_slow = [(1, probe_at(*slow[1], dx=2.25, dy=0.25))]
    assert r(slow, slow + [-20.0, 0.0], side_slow, "heading") == 100.0


def test_only_samples_with_all_steps_are_scored():
    d = random_inputs(np.random.default_rng(3))
    d["valid"][:] = True
    d["valid"][:5] = False
    r = evaluate_planning(_inputs(d), "stp3")
    kept = {k: v[5:] for k, v in d.items()}
    assert r["n"] == len(d["pred"]) - 5 and r["n_total"] == len(d["pred"])
    assert r["L2"] == evaluate_planning(_inputs(kept), "stp3")["L2"]


# --- CLI and file contract ---


def test_cli_writes_the_result_json(tmp_path, capsys):
    d = random_inputs(np.random.default_rng(2))
    path = tmp_path / "plan.npz"
    np.savez(path, **d)
    for protocol in ("stp3", "uniad", "heading"):
        out = tmp_path / f"{protocol}.json"
        assert main(["eval", "planning", str(path), "--protocol", protocol, "--out", str(out)]) == 0
        result = json.loads(out.read_text())
        assert result["protocol"] == protocol and result["n"] == int(d["valid"].sum())
        assert set(result["L2"]) == set(result["CR"]) == {"1s", "2s", "3s", "avg"}
        assert result == json.loads(json.dumps(evaluate_planning(_inputs(d), protocol)))
    assert "CR (%)" in capsys.readouterr().out


@pytest.mark.parametrize("change, words", [
    (lambda d: d.pop("box_class"), ["box_class", "missing"]),
    (lambda d: d.update(pred=d["pred"][:, :5]), ["pred", "(24, 5, 2)", "(*, 6, 2)"]),
    (lambda d: d.update(boxes=d["boxes"][..., :4]), ["boxes", "(24, 6, 7, 4)", "(24, 6, *, 5)"]),
    (lambda d: d["gt"].__setitem__((4, 2, 0), np.nan), ["gt", "NaN", "(4, 2, 0)"]),
    (lambda d: d.update(box_visible=d["box_visible"].astype(float)), ["box_visible", "bool"]),
    (lambda d: d["box_class"].__setitem__((0, 0), 10), ["box_class", "DETECTION_CLASSES"]),
])
def test_bad_input_is_one_line_naming_the_key(tmp_path, capsys, change, words):
    d = random_inputs(np.random.default_rng(2))
    change(d)
    path = tmp_path / "bad.npz"
    np.savez(path, **d)
    assert main(["eval", "planning", str(path), "--out", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and all(w in err for w in words), err
    assert not (tmp_path / "r.json").exists()


def test_nan_in_a_padded_box_slot_is_allowed():
    d = random_inputs(np.random.default_rng(2))
    d["boxes"][~d["box_valid"]] = np.nan
    ref = random_inputs(np.random.default_rng(2))
    assert evaluate_planning(_inputs(d), "stp3") == evaluate_planning(_inputs(ref), "stp3")


# --- building the file from a dataset (the hand-built real-layout fixture) ---


def test_build_planning_npz_from_reader(tmp_path):
    from tpsdrive.data.nuscenes import NuScenesReader

    root = W.build_real_layout(tmp_path / "nusc")
    W.edit_table(root, "sample_annotation",
                 lambda recs: [r.update(visibility_token="1") for r in recs if r["instance_token"] == "inst-truck"])
    reader = NuScenesReader(root, W.VERSION)
    out = tmp_path / "plan.npz"
    inputs = build_planning_npz(reader, out)
    loaded = PlanningInputs.load(out)
    assert loaded.n == W.N_KEYFRAMES and list(loaded.extra["tokens"]) == reader.sample_tokens
    assert loaded.valid.tolist() == [k + 6 < W.N_KEYFRAMES for k in range(W.N_KEYFRAMES)]
    np.testing.assert_array_equal(loaded.pred, loaded.gt)
    np.testing.assert_allclose(loaded.gt[0], [[2.5 * k, 0.0] for k in range(1, 7)], atol=1e-6)  # straight part

    # sample 0 (ego at the path origin, heading +x): boxes of keyframe k in the ego frame at 0
    names = [DETECTION_CLASSES[c] for c in inputs.box_class[0]]
    assert sorted(names) == ["car", "pedestrian", "truck"]  # debris has no detection class
    car, ped, truck = names.index("car"), names.index("pedestrian"), names.index("truck")
    for k in range(1, 7):
        x, y, yaw = W.AGENTS["inst-car"]["pose"](k)
        np.testing.assert_allclose(inputs.boxes[0, k - 1, car], [x, y, 4.5, 1.9, yaw], atol=1e-6)
        x, y, yaw = W.AGENTS["inst-ped"]["pose"](k)
        np.testing.assert_allclose(inputs.boxes[0, k - 1, ped], [x, y, 0.8, 0.7, yaw], atol=1e-6)
    assert inputs.box_valid[0].all()
    assert inputs.box_visible[0, [car, ped]].all() and not inputs.box_visible[0, truck]  # ped level 2 > 1
    # sample 2: ego 5 m ahead; the car at keyframe 2 + k is still given in the ego frame of keyframe 2
    car2 = [DETECTION_CLASSES[c] for c in inputs.box_class[2]].index("car")
    np.testing.assert_allclose(inputs.boxes[2, 0, car2, :2], [10.0 + 3.0 * 3 - 5.0, 3.5], atol=1e-6)
    # the GT baseline has L2 = 0 and CR = 0
    for protocol in ("stp3", "uniad", "heading"):
        r = evaluate_planning(loaded, protocol)
        assert r["n"] == 6 and r["L2"]["avg"] == 0.0 and r["CR"]["avg"] == 0.0
    # predictions by token, as a model would hand them over
    preds = {t: loaded.gt[i] + [0.0, 1.0] for i, t in enumerate(reader.sample_tokens)}
    moved = build_planning_npz(reader, None, predictions=preds)
    assert evaluate_planning(moved, "uniad")["L2"]["3s"] == pytest.approx(1.0)
