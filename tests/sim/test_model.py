"""Model smoke tests in the Menagerie style: load, step, and fail on any MuJoCo warning."""

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest

from skyline_sim.terrain import WorldConfig, build_scene

SIM = Path(__file__).resolve().parents[2] / "skyline_sim"


def _no_warnings(m, d, steps=2000):
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    for _ in range(steps):
        mujoco.mj_step(m, d)
    counts = {mujoco.mjtWarning(i).name: int(d.warning[i].number) for i in range(len(d.warning))}
    assert not any(counts.values()), counts
    assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.sensordata))


def test_robot_file_follows_the_menagerie_rules():
    root = ET.parse(SIM / "mujoco_gimbal.xml").getroot()
    assert root.find("compiler").get("angle") == "radian"
    classes = {c.get("class") for c in root.iter("default")}
    assert {"visual", "collision"} <= classes
    bodies = [b for b in root.iter("body")]
    assert all(b.find("inertial") is not None for b in bodies), "explicit inertials"
    acts = {a.get("name"): a for a in root.find("actuator")}
    assert {"roll", "pitch"} <= set(acts) and acts["roll"].tag == "position"
    sensors = {s.tag for s in root.find("sensor")}
    assert {"gyro", "accelerometer", "framequat"} <= sensors
    assert root.find("keyframe/key").get("name") == "home"


@pytest.mark.parametrize("scene", ["scene.xml", "procedural"])
def test_model_loads_and_steps_without_warnings(scene, sim_cache):
    if scene == "procedural":
        path, h, _ = build_scene(WorldConfig(terrain="mountains", water=True), sim_cache)
        m = mujoco.MjModel.from_xml_path(str(path))
        m.hfield_data[:] = h.ravel().astype(np.float32)
    else:
        m = mujoco.MjModel.from_xml_path(str(SIM / scene))
    d = mujoco.MjData(m)
    _no_warnings(m, d)
    # Gimbal joints: ±45°, XM430 stall torque as forcerange.
    for j in ("roll", "pitch"):
        np.testing.assert_allclose(
            m.jnt_range[m.joint(j).id], [-math.pi / 4, math.pi / 4], atol=1e-6
        )
        np.testing.assert_allclose(m.actuator_forcerange[m.actuator(j).id], [-4.1, 4.1])


def test_imu_reads_gravity_at_rest(sim_cache):
    m = mujoco.MjModel.from_xml_path(str(SIM / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    for _ in range(500):
        mujoco.mj_step(m, d)
    acc = d.sensor("imu_accel").data
    assert acc[2] == pytest.approx(9.80665, abs=0.01) and np.linalg.norm(acc[:2]) < 0.05


def test_procedural_scene_renders_sky_and_ground(sim_cache):
    path, h, _ = build_scene(WorldConfig(), sim_cache)
    m = mujoco.MjModel.from_xml_path(str(path))
    m.hfield_data[:] = h.ravel().astype(np.float32)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qpos[2] = 400.0
    mujoco.mj_forward(m, d)
    r = mujoco.Renderer(m, 60, 80)
    r.update_scene(d, camera="cam")
    img = r.render()
    r.enable_segmentation_rendering()
    r.update_scene(d, camera="cam")
    sky = r.render()[..., 0] < 0
    r.close()
    assert 0.2 < sky.mean() < 0.8  # a horizon in view
    assert sky[0].all() and not sky[-1].any()  # sky on top, ground at the bottom
    assert img[sky].mean(axis=0)[2] > img[~sky].mean(axis=0)[2]  # the sky is bluer
