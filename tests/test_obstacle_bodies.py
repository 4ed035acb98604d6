"""Scene obstacles as MuJoCo bodies (issue #30): placed where the spheres are, seen by cameras, no physics."""

import mujoco
import numpy as np
import pytest

from radp_bench.envs.obstacle_bodies import PARKED, ObstacleBodies, add_slots
from radp_bench.perception import DepthConfig, DepthSensor
from radp_bench.task import get_task


def _sphere_geoms(env):
    m = env._mw.model
    return [int(m.body_geomadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)]) for n in env._bodies.body_names]


def test_the_bodies_follow_the_moving_spheres_and_unused_slots_are_parked():
    task = get_task("reach-v3")
    env = task.make_env("scene-v2")
    obs, _ = env.reset(seed=4)
    geoms = _sphere_geoms(env)
    d, m = env._mw.data, env._mw.model
    for _ in range(30):
        sc = env.scene()
        for i, g in enumerate(geoms):
            if i < len(sc):
                np.testing.assert_allclose(d.geom_xpos[g], sc.centers[i], atol=1e-12)
                assert m.geom_size[g][0] == pytest.approx(sc.radii[i])
                assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0  # perceived, never pushed against
            else:
                np.testing.assert_array_equal(d.geom_xpos[g], PARKED)
        obs, *_ = env.step(task.expert(obs[None])[0])


def test_the_bodies_change_no_physics():
    """The same episode with the spheres' bodies placed, and with them parked all along: the same robot motion,
    bit for bit (they do not collide, and placing them touches nothing else)."""
    task = get_task("reach-v3")
    runs = []
    for park in (False, True):
        env = task.make_env("scene-v2", terminate_on_success=False)
        if park:
            env._sync_bodies = lambda: None  # noqa: E731 - never placed: parked where the model puts them
        obs, _ = env.reset(seed=11)
        path = [obs.copy()]
        for _ in range(60):
            obs, *_ = env.step(task.expert(obs[None])[0])
            path.append(obs.copy())
        runs.append((np.array(path), env._mw.data.qpos.copy()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_cameras_see_the_spheres():
    task = get_task("reach-v3")
    env = task.make_env("static-v2")
    env.reset(seed=3)
    sc = env.scene()
    for backend in ("raycast", "render"):
        sensor = DepthSensor(env._mw.model, env._mw.data,
                             DepthConfig(backend=backend, keep=env._bodies.body_names, voxel=0.0, budget=10_000,
                                         width=128, height=96))
        pts = sensor.read().points
        sensor.close()
        assert len(pts) > 20
        err = np.abs(np.linalg.norm(pts - sc.centers[0], axis=1) - sc.radii[0])
        assert err.max() < (1e-6 if backend == "raycast" else 0.01)  # on the sphere's surface


def test_slots_of_every_kind_and_too_many_obstacles():
    spec = mujoco.MjSpec()
    add_slots(spec, {"sphere": 2, "box": 1, "capsule": 1, "cylinder": 1})
    model = spec.compile()
    data = mujoco.MjData(model)
    bodies = ObstacleBodies(model, data)
    assert bodies.slots == {"sphere": 2, "box": 1, "capsule": 1, "cylinder": 1}
    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])
    bodies.place("box", [[0.1, 0.2, 0.3]], [[0.05, 0.1, 0.2]], [q])
    mujoco.mj_forward(model, data)  # what the next step computes from the model agrees with what place wrote
    g = int(model.body_geomadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "obstacle_box_0")])
    np.testing.assert_allclose(data.geom_xpos[g], [0.1, 0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(model.geom_size[g], [0.05, 0.1, 0.2])
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, q)
    np.testing.assert_allclose(data.geom_xmat[g], R, atol=1e-12)
    with pytest.raises(ValueError, match="3 sphere obstacles but the model has 2 sphere slots"):
        bodies.place("sphere", np.zeros((3, 3)), np.full((3, 1), 0.1))
    with pytest.raises(ValueError, match="obstacle kind"):
        bodies.place("cone", np.zeros((1, 3)), np.ones((1, 1)))
    with pytest.raises(ValueError, match="no obstacle slots"):
        ObstacleBodies(mujoco.MjModel.from_xml_string("<mujoco/>"), mujoco.MjData(
            mujoco.MjModel.from_xml_string("<mujoco/>")))


def test_a_perceived_guide_reads_its_spheres_from_the_cameras_not_the_environment():
    from dataclasses import replace

    from radp_bench.perception import PerceptionConfig
    from radp_bench.presets import radp_scene
    from radp_guide import SphereScene

    task = get_task("reach-v3")
    envs = [task.make_env("static-v2"), task.make_env("static-v2")]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, (3, 5), strict=True)])
    config = PerceptionConfig(point_radius=0.015)
    spec = replace(radp_scene().guide, perception=config, level_weight="none")  # the published guide, with its filter
    guide = task.guide(spec, envs, None)
    assert guide.avoidance.M == config.depth.budget
    wrong = [SphereScene(np.array([[5.0, 5.0, 5.0]]), np.array([0.1]))] * 2  # what an oracle would hand it
    guide.update(wrong, obs)
    spheres = guide.avoidance.term.leaves()[0].spheres
    centers, radii = spheres.centers.numpy(), spheres.radii.numpy()
    for b, env in enumerate(envs):
        sc = env.scene()
        real = radii[b] == np.float32(0.015)  # the points; the rest is the far padding
        assert 8 < real.sum() <= config.depth.budget
        gap = np.linalg.norm(centers[b][real] - sc.centers[0], axis=1) - sc.radii[0]
        assert np.abs(gap).max() < 0.02  # on the true sphere's surface, within a voxel
        assert np.linalg.norm(centers[b] - [5.0, 5.0, 5.0], axis=1).min() > 1.0  # the oracle scene is not used
    np.testing.assert_array_equal(guide.shield.spheres.centers.numpy(), centers)  # the safety filter's too


def test_perception_config_round_trips_and_checks():
    from radp_bench.guides import GuideSpec
    from radp_bench.perception import PerceptionConfig
    from radp_core.config_io import from_json_object, to_json_object

    spec = GuideSpec(perception=PerceptionConfig(point_radius=0.03, velocity_window=0))
    assert from_json_object(GuideSpec, to_json_object(spec), "x") == spec
    with pytest.raises(ValueError, match="point_radius"):
        PerceptionConfig(point_radius=0.0)
    with pytest.raises(ValueError, match="velocity_window"):
        PerceptionConfig(velocity_window=2)


def test_the_depth_example_runs_an_episode_from_the_cameras_alone():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import depth_avoid

    ok, steps = depth_avoid.main(seed=70003)  # the episode of docs/img/depth_avoid.gif
    assert ok and 20 < steps < 500
