"""Point-cloud observations (issue #31): DP3's encoder, its normalisation, checkpoints, the samplers' use of it,
and MetaWorld's depth-camera observation mode."""

import numpy as np
import pytest
import torch

from radp_bench.perception import farthest_points, fixed_size
from radp_core import (
    DiffusionPolicySampler,
    PointCloudConfig,
    PointCloudEncoder,
    Policy,
    PolicyConfig,
    QueueSampler,
    ScheduleConfig,
    SequenceDataset,
    TrainConfig,
    UNetConfig,
    train,
)

P, OFF = 16, 3  # points per observation; index of the first point coordinate (3 state values before it)


def _config(**kw) -> PointCloudConfig:
    return PointCloudConfig(n_points=P, points_offset=OFF, state_dims=(0, 1), widths=(16, 32), out_dim=8,
                            state_hidden=8, state_out=8, **kw)


def _policy(noise_levels="mixed", obs_dim=OFF + 3 * P) -> Policy:
    pc = PolicyConfig(obs_dim=obs_dim, action_dim=2, horizon=8, n_obs_steps=2, noise_levels=noise_levels,
                      prediction="sample")
    unet = UNetConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16, cond_dim=16, kernel_size=3, points=_config())
    return Policy(pc, unet, ScheduleConfig(num_train_steps=32)).eval()


def _permute_points(obs: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
    out = obs.clone()
    pts = obs[..., OFF : OFF + 3 * P].unflatten(-1, (P, 3))
    out[..., OFF : OFF + 3 * P] = pts[..., perm, :].flatten(-2)
    return out


def test_the_encoder_is_invariant_to_the_order_of_the_points_and_sees_them():
    torch.manual_seed(0)
    enc = PointCloudEncoder(_config()).eval()
    obs = torch.randn(5, 2, OFF + 3 * P)
    ref = enc(obs)
    assert ref.shape == (5, 2, 16)
    for seed in range(3):
        perm = torch.randperm(P, generator=torch.Generator().manual_seed(seed))
        torch.testing.assert_close(enc(_permute_points(obs, perm)), ref, rtol=0, atol=1e-6)
    moved = obs.clone()
    moved[..., OFF] += 0.5  # one point's x: the feature changes (the points are really read)
    assert (enc(moved) - ref).abs().max() > 1e-3
    state = obs.clone()
    state[..., 2] += 1.0  # obs[2] is neither a point nor in state_dims: ignored
    torch.testing.assert_close(enc(state), ref, rtol=0, atol=0)


def test_the_whole_network_is_invariant_to_point_order_and_to_padding_with_copies():
    torch.manual_seed(1)
    p = _policy()
    x, levels = torch.randn(3, 8, 2), torch.randint(0, 33, (3, 8))
    obs = torch.randn(3, 2, OFF + 3 * P)
    with torch.no_grad():
        ref = p.model(x, levels, obs)
        perm = torch.randperm(P)
        torch.testing.assert_close(p.model(x, levels, _permute_points(obs, perm)), ref, rtol=0, atol=1e-5)
        # a cloud of 5 distinct points padded to 16 by fixed_size encodes like any other padding of the same points
        cloud = np.random.default_rng(0).normal(size=(5, 3))
        a, b = obs.clone(), obs.clone()
        a[..., OFF:] = torch.as_tensor(fixed_size(cloud, P).reshape(-1), dtype=torch.float32)
        b[..., OFF:] = torch.as_tensor(cloud[np.r_[np.arange(5), np.zeros(P - 5, int)]].reshape(-1),
                                       dtype=torch.float32)
        torch.testing.assert_close(p.model(x, levels, a), p.model(x, levels, b), rtol=0, atol=1e-5)


def test_point_coordinates_share_one_range_per_axis_and_other_features_keep_their_own():
    p = _policy()
    obs = torch.randn(200, OFF + 3 * P) * torch.linspace(0.1, 3.0, OFF + 3 * P)
    p.fit_normalizers(obs, torch.randn(200, 2))
    lo, hi = p.obs_normalizer.low, p.obs_normalizer.high
    pts = obs[:, OFF:].view(200, P, 3)
    for axis in range(3):
        torch.testing.assert_close(lo[OFF + axis :: 3], pts[..., axis].min().expand(P))
        torch.testing.assert_close(hi[OFF + axis :: 3], pts[..., axis].max().expand(P))
    torch.testing.assert_close(lo[:OFF], obs[:, :OFF].min(0).values)
    # so a permuted cloud normalises to the permuted normalised cloud
    o = obs[:2]
    perm = torch.randperm(P)
    torch.testing.assert_close(p.obs_normalizer.normalize(_permute_points(o, perm)),
                               _permute_points(p.obs_normalizer.normalize(o), perm))


def test_bad_layouts_are_value_errors_naming_the_field():
    with pytest.raises(ValueError, match="obs_dim=20 is too small"):
        _policy(obs_dim=20)
    with pytest.raises(ValueError, match="state_dims"):
        PointCloudConfig(n_points=4, points_offset=0, state_dims=(2,))  # inside the points
    with pytest.raises(ValueError, match="n_points"):
        PointCloudConfig(n_points=0)
    with pytest.raises(ValueError, match="widths"):
        PointCloudConfig(widths=())


def test_a_point_cloud_checkpoint_round_trips_strictly(tmp_path):
    torch.manual_seed(2)
    p = _policy()
    p.fit_normalizers(torch.randn(50, OFF + 3 * P), torch.randn(50, 2))
    p.save_pretrained(tmp_path / "ckpt")
    q = Policy.from_pretrained(tmp_path / "ckpt")
    assert q.unet_config.points == p.unet_config.points
    x, levels, obs = torch.randn(2, 8, 2), torch.randint(0, 33, (2, 8)), torch.randn(2, 2, OFF + 3 * P)
    with torch.no_grad():
        torch.testing.assert_close(q.model(x, levels, obs), p.model(x, levels, obs), rtol=0, atol=0)
    # the state-only network of the same dims does not load these weights
    import json

    cfg = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    assert cfg["unet"]["points"]["n_points"] == P


class _Count:
    """Calls of a module and the observations they encoded."""

    def __init__(self, module):
        self.n, self.obs = 0, 0
        module.register_forward_hook(self._hook)

    def _hook(self, _, args, out):
        self.n += 1
        self.obs += args[0].shape[0] * args[0].shape[1]


def test_dp_encodes_each_observation_once_per_plan_and_radp_once_per_tick():
    torch.manual_seed(3)
    dp = _policy("shared")
    dp.fit_normalizers(torch.randn(50, OFF + 3 * P), torch.rand(50, 2) * 2 - 1)
    calls = _Count(dp.model.obs_encoder)
    s = DiffusionPolicySampler(dp, action_horizon=4, seed=0)
    obs = torch.randn(2, OFF + 3 * P)
    s.reset(obs)
    for t in range(8):
        s.step(obs + 0.01 * t)
    assert s.stats.network_calls == 2 * 8  # two plans of H = 8 denoising steps
    assert calls.n == 2 and calls.obs == 2 * 2 * 2  # ... and one encoding of the (B, N) history per plan
    rp = _policy("mixed")
    rp.fit_normalizers(torch.randn(50, OFF + 3 * P), torch.rand(50, 2) * 2 - 1)
    calls = _Count(rp.model.obs_encoder)
    q = QueueSampler(rp, seed=0)
    q.reset(obs)
    n0, o0 = calls.n, calls.obs
    for t in range(5):
        q.step(obs + 0.01 * t)
    assert calls.n - n0 == 5 and calls.obs - o0 == 5 * 2  # only the newest observation of each of B = 2 envs


def test_encoding_only_the_newest_observation_gives_the_full_encoding():
    torch.manual_seed(7)
    p = _policy()
    x, levels = torch.randn(2, 8, 2), torch.randint(0, 33, (2, 8))
    seq = torch.randn(2, 6, OFF + 3 * P)
    with torch.no_grad():
        for t in range(5):
            hist = seq[:, t : t + 2].clone()  # a new tensor each tick, the previous one moved on by one
            fast = p.model(x, levels, hist)
            p.model._memo = None
            torch.testing.assert_close(fast, p.model(x, levels, hist), rtol=0, atol=1e-6)
        p.model(x, levels, seq[:, :2].clone())
        other = seq[:, 3:5].clone()  # not a shift of the last one: encoded whole
        fast = p.model(x, levels, other)
        p.model._memo = None
        torch.testing.assert_close(fast, p.model(x, levels, other), rtol=0, atol=1e-6)


def test_the_cached_encoding_follows_new_weights_and_new_observations():
    torch.manual_seed(4)
    p = _policy()
    x, levels, obs = torch.randn(2, 8, 2), torch.randint(0, 33, (2, 8)), torch.randn(2, 2, OFF + 3 * P)
    with torch.no_grad():
        a = p.model(x, levels, obs)
        obs.add_(0.3)  # modified in place: not the cached observation any more
        b = p.model(x, levels, obs)
        assert (a - b).abs().max() > 1e-4
        other = _policy()
        p.load_state_dict(other.state_dict())  # new weights: re-encoded
        torch.testing.assert_close(p.model(x, levels, obs), other.model(x, levels, obs), rtol=0, atol=0)


def test_farthest_points_spreads_and_fixed_size_pads_with_the_clouds_own_points():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(0, 0.01, (200, 3)), [[1.0, 0, 0], [0, 1.0, 0]]])
    idx = farthest_points(pts, 4)
    assert len(set(idx.tolist())) == 4 and {200, 201} <= set(idx.tolist())  # both outliers are picked
    out = fixed_size(pts[:3], 7)
    assert out.shape == (7, 3) and {tuple(r) for r in out} == {tuple(r) for r in pts[:3]}
    assert fixed_size(pts, 5).shape == (5, 3)
    np.testing.assert_array_equal(fixed_size(np.zeros((0, 3)), 4, np.array([0.0, 0.7, 0.0])),
                                  np.tile([0.0, 0.7, 0.0], (4, 1)))


def test_the_encoder_learns_a_goal_seen_only_as_points(tmp_path):
    """A toy task whose action is the 2-D centre of a cloud of 16 points in random order (the state holds no
    goal): after a short training the policy's actions follow the cloud, and an untrained one's do not."""
    torch.manual_seed(5)
    rng = np.random.default_rng(5)
    T, E = 16, 64

    def episode(goal):
        obs = np.zeros((T, OFF + 3 * P), np.float32)
        for t in range(T):
            pts = goal + rng.normal(0, 0.03, (P, 3))
            obs[t, OFF:] = pts[rng.permutation(P)].reshape(-1)
        return obs, np.tile(goal[:2], (T, 1)).astype(np.float32)

    goals = rng.uniform(-1, 1, (E, 3))
    eps = [episode(g) for g in goals]
    obs = np.concatenate([o for o, _ in eps])
    act = np.concatenate([a for _, a in eps])
    ends = np.arange(1, E + 1) * T
    policy = _policy("mixed")
    train(policy, SequenceDataset(obs, act, ends, 8, 2),
          TrainConfig(steps=500, batch_size=32, lr=2e-3, out_dir=str(tmp_path / "run"), progress=False,
                      checkpoint_every=0, snapshot_every=0))
    test_goals = rng.uniform(-0.8, 0.8, (32, 3))

    def error(p):
        s = QueueSampler(p, seed=0)
        o0 = torch.as_tensor(np.stack([episode(g)[0][0] for g in test_goals]))
        s.reset(o0)
        for _ in range(10):
            a = s.step(o0)
        return float((a - torch.as_tensor(test_goals[:, :2], dtype=torch.float32)).norm(dim=1).mean())

    untrained = _policy("mixed")
    untrained.obs_normalizer.load_state_dict(policy.obs_normalizer.state_dict())
    untrained.action_normalizer.load_state_dict(policy.action_normalizer.state_dict())
    trained_err, untrained_err = error(policy), error(untrained)
    print(f"action error: trained {trained_err:.3f}, untrained {untrained_err:.3f}")
    assert trained_err < 0.2 and trained_err < 0.3 * untrained_err


def test_metaworld_point_cloud_observations_are_the_scene_without_the_robot():
    from radp_bench.task import get_task

    t = get_task("mw-pc-drawer-open-v3")
    env = t.make_env()
    obs, _ = env.reset(seed=2)
    assert obs.shape == (39 + 3 * 256,) and env.observation_space.shape == obs.shape
    pts = obs[39:].reshape(-1, 3)
    hand = obs[:3]
    assert np.linalg.norm(pts - hand, axis=1).min() > 0.02  # the gripper's own points are removed
    assert pts[:, 2].min() > -0.01  # the table (and the floor below it) are removed
    drawer = env._mw.data.body("drawer").xpos
    assert np.linalg.norm(pts - drawer, axis=1).min() < 0.15  # the drawer is seen
    again, _ = t.make_env().reset(seed=2)
    np.testing.assert_array_equal(again, obs)  # deterministic: demos may be re-rendered
    o2, *_ = env.step(t.expert(obs[None])[0])
    assert o2.shape == obs.shape and np.isfinite(o2).all()
    enc = t.point_encoder()
    assert enc.points_offset == 39 and enc.n_points == 256 and enc.state_dims == (0, 1, 2, 3)


def test_the_frozen_tick_of_a_point_cloud_policy_equals_the_eager_tick():
    torch.manual_seed(6)
    p = _policy()
    p.fit_normalizers(torch.randn(50, OFF + 3 * P), torch.rand(50, 2) * 2 - 1)
    fast, ref = (QueueSampler(p, seed=5, jit=j) for j in (True, False))
    assert fast.jit
    obs = torch.randn(2, OFF + 3 * P)
    for s in (fast, ref):
        s.reset(obs)
    for t in range(4):
        o = obs + 0.05 * torch.randn(2, OFF + 3 * P, generator=torch.Generator().manual_seed(t))
        torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)


def test_version_1_checkpoints_load_as_state_networks_and_unknown_versions_do_not(tmp_path):
    import json
    import shutil

    p = Policy.from_pretrained("checkpoints/reach-v3-radp")  # saved as version 1, before point clouds
    assert json.loads(open("checkpoints/reach-v3-radp/config.json").read())["version"] == 1
    assert p.unet_config.points is None and p.model.obs_encoder is None
    d = tmp_path / "ckpt"
    p.save_pretrained(d)
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["version"] == 2 and cfg["unet"]["points"] is None
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    cfg["version"] = 3
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"version 3; this radp reads versions \[1, 2\]"):
        Policy.from_pretrained(bad)
