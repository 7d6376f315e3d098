"""World states from the 2 Hz annotations (`data.annotation_states`): hand-computed cases on the real-layout
fixture, and agreement with the synthetic world's own 10 Hz sidecar where both exist."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fixtures import real_layout as rl
from tpsdrive.data.annotation_states import annotation_world_states, grid_times_us
from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.data.world import world_states as wst
from tpsdrive.data.world.writer import VERSION
from tpsdrive.errors import DatasetError
from tpsdrive.frames import wrap_angle


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    root = rl.build_real_layout(str(tmp_path_factory.mktemp("real")))
    reader = NuScenesReader(root, rl.VERSION, split="mini_train")
    return root, reader, annotation_world_states(reader, reader._scenes[0])


def test_the_grid_puts_every_keyframe_on_a_step():
    t = np.array([0, 500_000, 990_000, 1_510_000])  # real keyframes are 0.5 s +- ~10 ms apart
    g = grid_times_us(t)
    assert len(g) == 16 and np.array_equal(g[::5], t)
    assert np.array_equal(np.diff(g[5:12]), [98_000] * 5 + [104_000])


def test_hand_computed_states_on_the_real_layout(real):
    _, reader, ws = real
    n = rl.N_KEYFRAMES
    assert len(ws.timestamp_us) == 5 * (n - 1) + 1 and np.array_equal(ws.timestamp_us[::5], reader._scenes[0].timestamps)
    by_token = {t: a for a, t in enumerate(ws.instance_token)}
    assert set(by_token) == {"", "inst-car", "inst-ped", "inst-truck"}  # debris has no detection class
    assert list(ws.class_name[[by_token[t] for t in ("inst-car", "inst-ped", "inst-truck")]]) == ["car", "pedestrian", "truck"]
    assert np.allclose(ws.size[by_token["inst-car"]], (4.5, 1.9, 1.6))  # (l, w, h) from nuScenes' (w, l, h)

    # the ego: the keyframe steps are its keyframe poses; 5 m/s along the heading on the straight
    for k in range(n):
        gx, gy, gyaw = rl.to_global(*rl.ego_local_pose(k))
        assert (ws.x[5 * k, 0], ws.y[5 * k, 0]) == pytest.approx((gx, gy), abs=1e-9)
        assert wrap_angle(ws.yaw[5 * k, 0] - gyaw) == pytest.approx(0.0, abs=1e-9)
    assert ws.speed[:35, 0] == pytest.approx(np.full(35, rl.V_MPS), abs=1e-4)  # the tables hold float32-rounded poses

    # agents: straight-line motion is interpolated exactly; speed along the heading
    car, ped, truck = (by_token[t] for t in ("inst-car", "inst-ped", "inst-truck"))
    k, j = 3, 2  # t = 1.5 s + 0.2 s
    px, py, _ = rl.AGENTS["inst-car"]["pose"](k)
    gx, gy, _ = rl.to_global(px + 3.0 * j / 5, py)
    assert (ws.x[5 * k + j, car], ws.y[5 * k + j, car]) == pytest.approx((gx, gy), abs=1e-9)
    assert ws.speed[:, car] == pytest.approx(np.full(len(ws.timestamp_us), 6.0))
    assert ws.speed[:, ped] == pytest.approx(np.full(len(ws.timestamp_us), 1.2))  # walks along its heading (+y path)
    assert np.allclose(ws.speed[:, truck], 0.0) and ws.present.all()
    assert wrap_angle(ws.yaw[7, ped] - (math.pi / 2 + rl.YAW0)) == pytest.approx(0.0, abs=1e-9)


def test_a_gap_in_an_instance_track_is_absent_and_a_single_annotation_is_one_step(real, tmp_path):
    root = rl.build_real_layout(str(tmp_path / "gap"))
    drop = {"ann-inst-car-05", "ann-inst-ped-00", "ann-inst-ped-01", "ann-inst-ped-03", "ann-inst-ped-04"}
    rl.edit_table(root, "sample_annotation", lambda recs: recs.__setitem__(slice(None), [r for r in recs if r["token"] not in drop]))

    def unlink(recs):
        for r in recs:
            r["anns"] = [a for a in r.get("anns", []) if a not in drop]
    rl.edit_table(root, "sample", unlink)
    reader = NuScenesReader(root, rl.VERSION, split="mini_train")
    ws = annotation_world_states(reader, reader._scenes[0])
    a = {t: i for i, t in enumerate(ws.instance_token)}
    car, ped = a["inst-car"], a["inst-ped"]
    assert ws.present[:21, car].all() and ws.present[20, car]  # keyframe 4 is the end of the first run
    assert not ws.present[21:30, car].any() and ws.present[30:, car].all()  # 5 missing: steps 21..29 absent
    assert ws.speed[20, car] == pytest.approx(6.0)  # a run's last step keeps the speed into it
    assert np.flatnonzero(ws.present[:25, ped]).tolist() == [10]  # keyframe 2 alone: its own step only
    assert ws.speed[10, ped] == 0.0


def test_a_broken_lidar_chain_is_one_line(tmp_path):
    root = rl.build_real_layout(str(tmp_path / "broken"))

    def cut(recs):
        for r in recs:
            if r["token"] == rl.sd_token("LIDAR_TOP", 4):
                r["next"] = ""
    rl.edit_table(root, "sample_data", cut)
    reader = NuScenesReader(root, rl.VERSION, split="mini_train")
    with pytest.raises(DatasetError, match="ends before its last keyframe") as e:
        annotation_world_states(reader, reader._scenes[0])
    assert "\n" not in str(e.value) and "sample_data.json" in str(e.value)


def test_on_the_synthetic_world_they_agree_with_the_sidecar(world):
    """Keyframe steps: the annotated agents and the ego are the sidecar's states; between keyframes the linear
    interpolation stays close to the simulated 10 Hz motion."""
    reader = NuScenesReader(world.dataroot, VERSION, split="synthetic_val")
    gaps, speed_err = [], []
    for scene in reader._scenes:
        ws = annotation_world_states(reader, scene)
        side = wst.load_world_states(wst.world_states_path(reader, scene.name))
        s0 = side.step_of(int(scene.timestamps[0]))
        kf = s0 + 5 * np.arange(len(scene.timestamps))
        assert np.array_equal(side.timestamp_us[s0:kf[-1] + 1], ws.timestamp_us)  # the world's keyframes: 0.5 s apart
        assert np.allclose(ws.x[::5, 0], side.x[kf, 0]) and np.allclose(ws.y[::5, 0], side.y[kf, 0])
        col = {t: i for i, t in enumerate(side.instance_token) if t}
        for a, token in enumerate(ws.instance_token[1:], start=1):
            b = col[token]
            at_kf = ws.present[::5, a]
            assert side.present[kf[at_kf], b].all()
            assert np.allclose(ws.x[::5, a][at_kf], side.x[kf[at_kf], b], atol=1e-3)  # annotations: mm rounding
            both = ws.present[:, a] & side.present[s0:kf[-1] + 1, b]
            gaps.append(np.hypot(ws.x[both, a] - side.x[s0:kf[-1] + 1, b][both],
                                 ws.y[both, a] - side.y[s0:kf[-1] + 1, b][both]))
            speed_err.append(np.abs(ws.speed[both, a] - side.speed[s0:kf[-1] + 1, b][both]))
    gaps, speed_err = np.concatenate(gaps), np.concatenate(speed_err)
    assert len(gaps) > 1000
    assert np.percentile(gaps, 95) < 0.2 and np.median(speed_err) < 0.2, (np.percentile(gaps, 95), np.median(speed_err))
