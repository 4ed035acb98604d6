"""The scene distribution, the exact whole-arm check and the smoothness metrics (issue #10)."""

import math
import warnings

import numpy as np
import pytest

from radp_bench.envs import ReachObstacleEnv
from radp_bench.envs.scenes import SceneConfig
from radp_bench.rollout import ExpertController, jerk_stats, rollout
from radp_bench.task import get_task
from radp_guide.collision import RigidShapes, Shape

warnings.filterwarnings("ignore")


@pytest.fixture(scope="module")
def env():
    return ReachObstacleEnv("scene")


def test_scenes_are_seeded_and_follow_the_distribution(env):
    other = ReachObstacleEnv("scene")
    cfg = SceneConfig()
    counts, places, motions = set(), set(), set()
    for s in range(12):
        env.reset(seed=s)
        other.reset(seed=s)
        a, b = env.scene_draw, other.scene_draw
        np.testing.assert_array_equal(a.centers, b.centers)
        np.testing.assert_array_equal(a.radii, b.radii)
        assert cfg.n_min <= len(a.radii) <= cfg.n_max
        assert ((a.radii >= 0.03) & (a.radii <= 0.10)).all()
        # the goal stays reachable: every sphere's surface >= 3 cm from the goal at every step of the episode
        centres = a.positions(np.arange(501), env.dt)
        assert (np.linalg.norm(centres - env.goal, axis=-1) - a.radii).min() >= 0.03 - 1e-12
        info = env._info()
        assert info["clearance"] > 0.0 and not info["collision"] and not env.arm_clearance().collision
        counts.add(len(a.radii))
        places.update(a.placements)
        motions.update(a.motions)
    assert len(counts) >= 3 and places == {"path", "goal", "sweep"} and motions == {"static", "crossing", "oncoming",
                                                                                   "intruding"}


def test_intruding_spheres_stop_and_the_env_moves_spheres_as_drawn(env):
    for s in range(40):
        env.reset(seed=s)
        if "intruding" in env.scene_draw.motions:
            break
    k = env.scene_draw.motions.index("intruding")
    stop = env.scene_draw.stop_steps[k]
    hold = env.tcp
    for _ in range(int(math.ceil(stop)) + 5):
        env.step(hold)
    np.testing.assert_allclose(env.scene().centers, env.scene_draw.positions(env._steps, env.dt), atol=1e-9)
    assert np.all(env.scene().velocities[k] == 0.0)


def test_presets_are_single_spheres():
    for kind in ("static", "dynamic", "oncoming"):
        e = ReachObstacleEnv(kind)
        e.reset(seed=3)
        assert len(e.scene()) == 1 and e.scene().radii[0] == 0.05


def test_whole_arm_check_sees_fingers_the_capsules_miss():
    e = ReachObstacleEnv("none")
    e.reset(seed=0)
    pad = e.mujoco_env.data.body("rightpad").xpos.copy()
    e._set_spheres(pad[None], [0.01], np.zeros((1, 3)))
    assert e.arm_clearance().collision  # a 1 cm sphere on a finger pad
    arm = e.arm()
    from radp_guide.collision import arm_clearance
    assert not arm_clearance(arm.points, arm.radii, pad[None], [0.01]).collision  # the capsules end at the wrist
    e._set_spheres((pad + [0.0, 0.0, -0.5])[None], [0.01], np.zeros((1, 3)))
    c = e.arm_clearance()
    assert not c.collision and c.distance >= 0.1  # far: a lower bound of at least the cutoff


def test_rigid_shapes_match_analytic_distances():
    box = Shape("box", (np.array([0.1, 0.2, 0.3]),), bound=float(np.linalg.norm([0.1, 0.2, 0.3])))
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.05
    from scipy.spatial import ConvexHull
    hull = ConvexHull(cube)
    convex = Shape("convex", (cube, hull.simplices), bound=float(np.linalg.norm([0.05] * 3)))
    shapes = RigidShapes([box, convex])
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    rot = np.stack([np.eye(3)] * 2)
    c = shapes.clearance(pos, rot, [[0.0, 0.0, 0.5]], [0.05], cutoff=1.0)
    assert c.distance == pytest.approx(0.5 - 0.3 - 0.05, abs=1e-6) and c.pair == (0, 0)
    c = shapes.clearance(pos, rot, [[1.0, 0.15, 0.0]], [0.05], cutoff=1.0)
    assert c.distance == pytest.approx(0.15 - 0.05 - 0.05, abs=1e-5)  # GJK tolerance and c.pair == (1, 0)
    assert shapes.clearance(pos, rot, [[1.0, 0.0, 0.0]], [0.01]).collision


def test_jerk_of_a_cubic_is_six_and_the_rollout_reports_smoothness_and_strict_failures():
    dt = 0.1
    t = np.arange(10) * dt
    path = np.stack([t**3, np.zeros_like(t), np.zeros_like(t)], axis=1)
    mean, p95 = jerk_stats(path, dt)
    assert mean == pytest.approx(6.0) and p95 == pytest.approx(6.0)
    assert all(math.isnan(x) for x in jerk_stats(path[:3], dt))
    task = get_task("reach-v3")
    envs = [task.make_env("static") for _ in range(2)]
    res = rollout(task, envs, [0, 1], ExpertController(task))
    for r in res:  # the expert drives straight through the sphere on its path
        assert r.strict_failure == "tcp collision" and not r.strict_success
        assert 50 < r.jerk_mean < 500 and 0 < r.max_target_change <= 0.02


def test_scene_config_rejects_bad_sweep_window_and_segments():
    import pytest

    from radp_bench.envs.scenes import SceneConfig

    with pytest.raises(ValueError, match="sweep_window"):
        SceneConfig(sweep_window=(0.6, 0.4))
    with pytest.raises(ValueError, match="sweep_segments"):
        SceneConfig(sweep_segments=(3, 1))
    SceneConfig(sweep_window=(0.25, 0.75), sweep_segments=(2, 4))


def test_goal_pose_clearance_is_the_arm_at_the_goal_against_the_spheres():
    from radp_bench.envs.reach_obstacle import ReachObstacleEnv

    env = ReachObstacleEnv("static")
    env.reset(seed=3)
    env._set_spheres(env.goal[None], [0.05], np.zeros((1, 3)))  # around the tcp and the claws at the goal
    assert env.goal_pose_clearance() == -1.0
    env._set_spheres(env.goal[None] + [0.0, 0.0, 1.5], [0.03], np.zeros((1, 3)))  # far above the whole arm
    assert env.goal_pose_clearance() > 0.3


def _shoulder_gap(e: ReachObstacleEnv) -> float:
    """Metres between the shoulder column's spheres (at the reset) and the scene's spheres over 500 steps."""
    sc, sr = e.shoulder_spheres()
    p = e.scene_draw.positions(np.arange(501), e.dt)  # (S, M, 3)
    return float((np.linalg.norm(p[:, :, None] - sc[None, None], axis=-1) - sr - e.scene_draw.radii[None, :, None])
                 .min())


def test_v2_scenes_keep_spheres_off_the_shoulder_column():
    from radp_bench.envs.reach_obstacle import SHOULDER_BODIES, SHOULDER_CLEARANCE

    v1, v2 = ReachObstacleEnv("scene"), ReachObstacleEnv("scene-v2")
    v1_gaps = []
    for s in range(6):
        v1.reset(seed=s)
        v2.reset(seed=s)
        v1_gaps.append(_shoulder_gap(v1))
        assert _shoulder_gap(v2) >= SHOULDER_CLEARANCE
        assert not v2.arm_clearance().collision
    assert min(v1_gaps) < 0.0  # the first version lets a sphere run through the shoulder (seed 0: -7.7 cm)
    # the column is the fitted arm spheres (tested to cover every geom's surface) of exactly those bodies
    m = v2._mw.model
    sc, sr = v2.shoulder_spheres()
    lin = v2.arm_linearization(spheres="fitted")
    geoms = v2._arm_spheres["fitted"][2]
    names = np.array([m.body(int(m.geom_bodyid[g])).name for g in geoms])
    keep = np.isin(names, SHOULDER_BODIES)
    np.testing.assert_allclose(sc, lin.centers[keep])
    np.testing.assert_allclose(sr, lin.radii[keep])
    assert set(names[keep]) == set(SHOULDER_BODIES) and {"right_l2", "right_hand"} <= set(names[~keep])


def test_v2_presets_redraw_a_sphere_touching_the_arm_and_keep_clear_draws():
    from radp_bench.envs.reach_obstacle import PRESET_START_CLEARANCE, expert_path

    for kind in ("static", "dynamic"):
        v1, v2 = ReachObstacleEnv(kind), ReachObstacleEnv(kind + "-v2")
        touched = 0
        for s in (1, 11, 12, 21):  # 11, 12, 21: the static preset's sphere touches the arm at the reset
            v1.reset(seed=s)
            v2.reset(seed=s)
            c = v2.arm_clearance(cutoff=1.0)
            assert not c.collision and c.distance >= PRESET_START_CLEARANCE - 1e-9
            a, b = v1.scene(), v2.scene()
            if v1.arm_clearance(cutoff=1.0).distance >= PRESET_START_CLEARANCE and not v1.arm_clearance().collision:
                np.testing.assert_array_equal(a.centers, b.centers)  # a clear first draw is kept
            else:
                touched += 1
                assert not np.array_equal(a.centers, b.centers)
            assert b.radii[0] == 0.05 and np.allclose(np.linalg.norm(b.velocities[0]), np.linalg.norm(a.velocities[0]))
            if kind == "static":  # still on the expert's path (2 cm lateral jitter at most)
                path = expert_path(v2.tcp, v2.goal)
                assert np.linalg.norm(path - b.centers[0], axis=1).min() <= 0.02 + 1e-9
        assert touched >= (3 if kind == "static" else 0)
