"""Depth perception (issue #30): MetaWorld's own wall perceived by two depth cameras, segmented by geom id (ground
truth), the robot's own points removed, downsampled; both backends agree; the points feed RepelPoints."""

import numpy as np
import pytest
import torch

from radp_bench.perception import DepthConfig, DepthSensor, farthest_points, padded, voxel_downsample
from radp_bench.task import get_task
from radp_guide.shapes import RepelPoints, box_sdf


@pytest.fixture(scope="module")
def wall_scene():
    env = get_task("mw-reach-wall-v3").make_env("none")
    env.reset(seed=0)
    m, d = env._mw.model, env._mw.data
    g = next(g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name == "wall")
    box = (torch.tensor(d.geom_xpos[g])[None, None], torch.tensor(m.geom_size[g])[None, None],
           torch.tensor(d.geom_xmat[g].reshape(3, 3))[None, None])
    return m, d, box


def _wall_sdf(points, box):
    return box_sdf(torch.tensor(points[None]), *box)[0, :, 0].numpy()


@pytest.mark.parametrize("backend", ["raycast", "render"])
def test_the_wall_is_seen_where_it_is(wall_scene, backend):
    m, d, box = wall_scene
    s = DepthSensor(m, d, DepthConfig(backend=backend, keep=("wall",), cull=False))
    cloud = s.read()
    s.close()
    assert len(cloud.points) >= 15 and s.last_raw > 1000
    assert {m.body(m.geom_bodyid[g]).name for g in cloud.geoms} == {"wall"}
    # raycast hits lie on the box exactly; rendered depth is float32 (mm)
    assert np.abs(_wall_sdf(cloud.points, box)).max() < (1e-9 if backend == "raycast" else 5e-3)


def test_backends_see_the_same_scene(wall_scene):
    m, d, box = wall_scene
    clouds = {}
    for backend in ("raycast", "render"):
        s = DepthSensor(m, d, DepthConfig(backend=backend, voxel=0.0, budget=10**6))
        clouds[backend] = s.raw()
        s.close()
    a, b = clouds["raycast"], clouds["render"]
    assert abs(len(a.points) - len(b.points)) < 0.15 * len(a.points)
    # every rendered wall point is within a pixel's footprint of a ray-cast one
    wa, wb = a.points[_wall_sdf(a.points, box) < 1e-6], b.points[np.abs(_wall_sdf(b.points, box)) < 5e-3]
    near = np.sqrt(((wb[:, None] - wa[None]) ** 2).sum(-1)).min(1)
    assert len(wb) > 20 and np.median(near) < 0.01


def test_robot_table_and_ignored_bodies_are_removed_and_the_budget_holds(wall_scene):
    m, d, _ = wall_scene
    s = DepthSensor(m, d, DepthConfig(budget=12))
    raw, cloud = s.raw(), s.read()
    assert s.robot_geom[raw.geoms].any()  # the cameras see the arm ...
    bodies = {m.body(m.geom_bodyid[g]).name for g in cloud.geoms}
    assert not s.robot_geom[cloud.geoms].any() and not bodies & {"tablelink", "world", "RetainingWall"}
    assert len(cloud.points) == 12 and "wall" in bodies  # ... the cloud does not


@pytest.mark.parametrize("backend", ["raycast", "render"])
def test_skipped_geom_groups_are_transparent(wall_scene, backend):
    m, d, box = wall_scene
    s = DepthSensor(m, d, DepthConfig(backend=backend, skip_groups=(1,)))
    raw = s.raw()
    s.close()
    assert len(raw.points) > 100 and not (m.geom_group[raw.geoms] == 1).any()  # the arm and the table: see-through
    wall = np.abs(_wall_sdf(raw.points, box)) < 5e-3
    assert wall.sum() > 20  # the wall is still seen


def test_points_in_the_robot_base_frame(wall_scene):
    m, d, _ = wall_scene
    world = DepthSensor(m, d, DepthConfig(keep=("wall",))).read().points
    base = DepthSensor(m, d, DepthConfig(keep=("wall",), frame="right_arm_base_link")).read().points
    b = next(i for i in range(m.nbody) if m.body(i).name == "right_arm_base_link")
    np.testing.assert_allclose(base @ d.xmat[b].reshape(3, 3).T + d.xpos[b], world, atol=1e-12)


def test_perceived_points_guide_a_path_off_the_wall(wall_scene):
    m, d, box = wall_scene
    cloud = DepthSensor(m, d, DepthConfig(keep=("wall",))).read()
    pts, valid = padded([cloud.points, cloud.points[:5]], size=64)
    term = RepelPoints(torch.tensor(pts), torch.tensor(valid), radius=0.01, margin=0.05)
    centre = box[0][0, 0]
    through = torch.stack([centre + torch.tensor([0.0, t, 0.0], dtype=torch.float64) for t in (-0.1, 0.0, 0.1)])
    far = through + torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
    cost = term.per_step(torch.stack([through, far]))
    assert cost[0, 1] > 0.5 and (cost[1] == 0).all()


def test_voxels_fps_and_padding():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 0.1, (500, 3))
    ids = np.arange(500)
    q, first = voxel_downsample(p, 0.05, ids)
    assert len(q) <= 8 and set(np.floor(q / 0.05).astype(int).reshape(-1).tolist()) <= {0, 1}
    np.testing.assert_array_equal(np.floor(p[first] / 0.05), np.floor(q / 0.05))  # one cell, one point
    idx = farthest_points(p, 10)
    assert len(set(idx.tolist())) == 10 and np.array_equal(idx, farthest_points(p, 10))
    gaps = np.sqrt(((p[idx][:, None] - p[idx][None]) ** 2).sum(-1)) + np.eye(10)
    assert gaps.min() > 0.02  # spread out: no two of 10 within 2 cm in a 10 cm cube
    pts, valid = padded([p[:3], p[:0]])
    assert pts.shape == (2, 3, 3) and valid.sum(1).tolist() == [3, 0]


@pytest.mark.parametrize("coarse", [2, 3])
def test_coarse_blocks_cast_fewer_rays_and_see_the_wall(wall_scene, coarse):
    m, d, _ = wall_scene
    full = DepthSensor(m, d, DepthConfig(keep=("wall",), voxel=0.0, budget=10**6, cull=False))
    part = DepthSensor(m, d, DepthConfig(keep=("wall",), voxel=0.0, budget=10**6, coarse=coarse, cull=False))
    a, b = full.read(), part.read()
    assert part.last_rays < 0.6 * full.last_rays == 0.6 * 2 * 64 * 48
    assert len(a.points) > 25 and len(b.points) > 0.5 * len(a.points)
    # every point is one the full image has (the same ray, the same hit) ...
    gap = np.sqrt(((b.points[:, None] - a.points[None]) ** 2).sum(-1)).min(1)
    assert gap.max() < 1e-12
    if coarse == 2:  # ... and with 2 x 2 blocks the wall's band spans enough blocks that none of its pixels is missed
        assert np.array_equal(a.geoms, b.geoms)
        np.testing.assert_allclose(b.points, a.points, atol=1e-12)


def _same_clouds(a, b):
    return np.array_equal(a.points, b.points) and np.array_equal(a.geoms, b.geoms)


@pytest.mark.parametrize("coarse", [1, 2])
def test_culled_rays_give_exactly_every_pixels_points(wall_scene, coarse):
    m, d, _ = wall_scene
    for keep in (("wall",), None):  # the wall alone; every body but the robot's and the ignored ones
        cfg = DepthConfig(keep=keep, voxel=0.0, budget=10**6, coarse=coarse)
        culled, full = DepthSensor(m, d, cfg), DepthSensor(m, d, DepthConfig(**{**cfg.__dict__, "cull": False}))
        a, b = culled.read(), full.read()
        assert len(b.points) > 25 and _same_clouds(a, b)
        assert culled.last_rays < 0.1 * full.last_rays  # the wall fills a small part of either image


def test_culling_follows_moving_obstacles_and_stays_exact_in_the_scene_distribution():
    """The reach scenes' spheres and the grasp-and-lift's boxes, capsules and cylinders, over 40 expert ticks each:
    the culled read equals every pixel's, tick by tick, with the defaults of the perceived guides."""
    from dataclasses import replace

    from radp_bench.perception import PerceptionConfig

    for name, kind in (("reach-v3", "scene-v2"), ("mw-pick-place-obstacles", "mixed")):
        task = get_task(name)
        env = task.make_env(kind, terminate_on_success=False)
        obs, _ = env.reset(seed=1)
        mw = env.mujoco_env
        cfg = replace(PerceptionConfig().depth, keep=tuple(env.obstacle_bodies.body_names))
        culled, full = DepthSensor(mw.model, mw.data, cfg), DepthSensor(mw.model, mw.data, replace(cfg, cull=False))
        seen = 0
        for _ in range(40):
            obs, *_ = env.step(task.expert(obs[None])[0])
            a, b = culled.read(), full.read()
            assert _same_clouds(a, b)
            seen += len(b.points) > 0
            assert culled.last_rays < full.last_rays
        assert seen > 0


def test_a_kept_plane_or_a_camera_inside_a_bound_casts_every_ray():
    import mujoco

    m = mujoco.MjModel.from_xml_string(_MOVING)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rays = 2 * 16 * 12
    s = DepthSensor(m, d, DepthConfig(cameras=("top", "side"), width=16, height=12, robot_root="robot", ignore=()))
    s.read()
    assert s.last_rays == rays  # the floor is kept: a plane has no bounding sphere
    s = DepthSensor(m, d, DepthConfig(cameras=("top", "side"), width=16, height=12, robot_root="robot",
                                      ignore=("world",)))
    s.read()
    assert 0 < s.last_rays < rays
    d.mocap_pos[0] = d.cam_xpos[0]  # the crate around the top camera: every ray of that camera is a candidate
    mujoco.mj_forward(m, d)
    s.read()
    assert s.last_rays >= rays / 2


def test_coarse_blocks_refine_only_next_to_a_kept_hit():
    from radp_bench.perception import _Blocks

    b = _Blocks(W=7, H=5, c=2)  # 4 x 3 blocks, the last row and column partial
    assert b.shape == (3, 4) and len(b.middles) == 12 and b.middles[0] == 1 * 7 + 1 and b.middles[-1] == 4 * 7 + 6
    hit = np.zeros(12, dtype=bool)
    assert len(b.rest(hit)) == 0
    hit[0] = True  # the top-left block: it and its three neighbours (rows 0-3, columns 0-3), middles excluded
    rest = b.rest(hit)
    rows, cols = rest // 7, rest % 7
    assert rows.max() == 3 and cols.max() == 3 and len(rest) == 16 - 4
    assert not np.isin(rest, b.middles).any()


def test_config_and_model_errors(wall_scene):
    m, d, _ = wall_scene
    with pytest.raises(ValueError, match="has no camera 'nope'.*corner"):
        DepthSensor(m, d, DepthConfig(cameras=("nope",)))
    with pytest.raises(ValueError, match="DepthConfig.keep: the model has no body 'shelf'"):
        DepthSensor(m, d, DepthConfig(keep=("shelf",)))
    with pytest.raises(ValueError, match="backend must be 'raycast' or 'render'"):
        DepthConfig(backend="lidar")
    with pytest.raises(ValueError, match="width and height must be >= 2"):
        DepthConfig(width=1)
    with pytest.raises(ValueError, match="coarse must be an int >= 1"):
        DepthConfig(coarse=0)
    with pytest.raises(ValueError, match="coarse > 1 needs backend='raycast'"):
        DepthConfig(coarse=2, backend="render")


_MOVING = """<mujoco><worldbody>
  <camera name="top" pos="0 0 2"/><camera name="side" pos="0 -2 0.5" xyaxes="1 0 0 0 0.25 1"/>
  <geom name="floor" type="plane" size="2 2 0.1"/>
  <body name="robot" pos="0.8 0.8 0.1"><geom type="sphere" size="0.05"/></body>
  <body name="crate" mocap="true" pos="0 0 0.4"><geom type="box" size="0.1 0.08 0.06"/></body>
</worldbody></mujoco>"""


def test_a_moving_obstacles_velocity_is_estimated_from_successive_clouds():
    import mujoco

    from radp_bench.perception import CloudVelocity

    m = mujoco.MjModel.from_xml_string(_MOVING)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    s = DepthSensor(m, d, DepthConfig(cameras=("top", "side"), robot_root="robot", ignore=("world",)))
    dt, v = 0.0125, np.array([0.3, -0.2, 0.0])
    track = CloudVelocity(dt, window=12)
    for t in range(24):
        d.mocap_pos[0] = np.array([0.0, 0.0, 0.4]) + v * dt * t
        mujoco.mj_forward(m, d)
        cloud = s.read()
        est = track(cloud)
        assert {m.body(m.geom_bodyid[g]).name for g in cloud.geoms} == {"crate"}
    # the centroid of each visible face moves with the crate: the estimate is the true velocity
    err = np.linalg.norm(est - v, axis=1)
    assert np.median(err) < 0.05 and err.max() < 0.1, err  # m/s, with 64 x 48 pixels of ~3 cm at 2 m
    for _ in range(12):
        still = track(cloud)  # the same cloud again and again: standing still
    assert np.abs(still).max() < 1e-9


def test_repel_points_extrapolates_moving_points_like_spheres():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 5, 3, generator=g, dtype=torch.float64) * 0.05
    vel = torch.randn(2, 5, 3, generator=g, dtype=torch.float64) * 0.5
    x = (torch.randn(2, 4, 3, generator=g, dtype=torch.float64) * 0.05).requires_grad_(True)
    moving = RepelPoints(pts, velocities=vel, dt=0.1, margin=0.1)
    assert torch.autograd.gradcheck(lambda t: moving.per_step(t), (x,), eps=1e-6, atol=1e-5)
    for h in range(4):
        still = RepelPoints(pts + vel * 0.1 * (h + 1), margin=0.1)
        torch.testing.assert_close(moving.per_step(x)[:, h], still.per_step(x)[:, h])
    with pytest.raises(ValueError, match="need dt"):
        RepelPoints(pts, velocities=vel)
