"""The ego vehicle in the PDM scorer (tpsdrive/vehicle.py, PDMEgo.vehicle): NAVSIM's Pacifica against the nuScenes car
in the box the scorer checks, the tracker's wheelbase, PDM-Closed's clearance and the scene file."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pdm_scenes import agent, make_scene, score, stop_at
from tpsdrive.eval.pdm.evaluate import pdm_closed_plan, simulate
from tpsdrive.eval.pdm.scene import PDMScene, SceneFormatError
from tpsdrive.eval.pdm.tracker import StateIndex, initial_state
from tpsdrive.vehicle import NUSCENES_CAR, PACIFICA


def with_vehicle(scene: PDMScene, vehicle) -> PDMScene:
    return dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, vehicle=vehicle))


def test_the_pacificas_box_from_nuplans_parameters():
    assert PACIFICA.front == pytest.approx(4.049) and PACIFICA.rear == pytest.approx(1.127)
    assert PACIFICA.rear_axle_to_centre == pytest.approx(1.461) and PACIFICA.length == pytest.approx(5.176)
    corners = PACIFICA.footprint(0.0, 0.0, 0.0)
    np.testing.assert_allclose(corners[:, 0].min(), -1.127)
    np.testing.assert_allclose(corners[:, 0].max(), 4.049)
    np.testing.assert_allclose(np.abs(corners[:, 1]), 2.297 / 2)
    assert NUSCENES_CAR.front == pytest.approx(0.5 + 4.084 / 2)


def test_the_longer_nose_collides_where_the_nuscenes_car_stops_short():
    """A stopping plan; a car stands with its rear 3.3 m beyond where the tracked rear axle comes to rest: the
    nuScenes car's bumper (2.54 m ahead of the axle) stops short of it, the Pacifica's (4.05 m) does not."""
    plan = stop_at(20.0)
    rest = float(simulate(plan[None], make_scene().ego)[0, :, StateIndex.X].max())
    scene = make_scene(agents=[agent("parked", rest + 3.3 + 2.25, 0.0, 0.0)])
    assert score(scene, plan)["nc"] == 1.0
    assert score(with_vehicle(scene, PACIFICA), plan)["nc"] == 0.0


def test_pdm_closed_keeps_its_gap_from_the_front_bumper():
    """PDM-Closed behind a stopped car: with the Pacifica its rear axle stops ~1.5 m (the difference of the front
    overhangs) further back."""
    scene = make_scene(v0=5.0, agents=[agent("parked", 15.0, 0.0, 0.0)])  # both at rest within the 4 s
    car = pdm_closed_plan(scene)[-1, 0]
    pacifica = pdm_closed_plan(with_vehicle(scene, PACIFICA))[-1, 0]
    assert car - pacifica == pytest.approx(PACIFICA.front - NUSCENES_CAR.front, abs=0.3)


def test_the_tracker_starts_from_the_vehicles_wheelbase():
    ego = make_scene(v0=10.0).ego
    ego = dataclasses.replace(ego, yaw_rate=0.1)
    for vehicle in (NUSCENES_CAR, PACIFICA):
        row = initial_state(dataclasses.replace(ego, vehicle=vehicle))
        assert row[StateIndex.STEER] == pytest.approx(math.atan(vehicle.wheelbase * 0.1 / 10.0))
        assert row[StateIndex.YAW_RATE] == pytest.approx(0.1)


def test_the_scene_file_names_the_vehicle():
    scene = with_vehicle(make_scene(), PACIFICA)
    doc = scene.to_json()
    assert doc["ego"]["vehicle"] == "pacifica" and "vehicle" not in make_scene().to_json()["ego"]
    assert PDMScene.from_json(doc).ego.vehicle == PACIFICA
    doc["ego"]["vehicle"] = "minivan"
    with pytest.raises(SceneFormatError, match="ego.vehicle='minivan', expected one of"):
        PDMScene.from_json(doc)
