import pytest
import torch
from conftest import IdentityDenoiser, tiny_policy

from radp_core import DiffusionPolicySampler, QueueSampler, SamplerConfig, make_sampler
from radp_guide.step import GuidanceStepConfig


def _policy(**kw):
    p = tiny_policy(action_low=(-0.5, -0.5), action_high=(0.5, 0.5), **kw)
    p.obs_normalizer.fit(torch.rand(100, 4) * 2 - 1)
    p.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    return p


class CountingNet(torch.nn.Module):
    """Wraps the network to record calls and whether autograd was active."""

    def __init__(self, net):
        super().__init__()
        self.net, self.calls, self.grad_modes = net, 0, []

    def forward(self, *a):
        self.calls += 1
        self.grad_modes.append(torch.is_grad_enabled() and not torch.is_inference_mode_enabled())
        return self.net(*a)


def _obs(B=3):
    return torch.rand(B, 4, generator=torch.Generator().manual_seed(B)) * 2 - 1


@pytest.mark.parametrize("name", ["radp", "dp"])
def test_actions_are_finite_inside_bounds_and_seeded(name):
    p = _policy()
    outs = []
    for _ in range(2):
        s = make_sampler(name, p, config=SamplerConfig(seed=7))
        obs = _obs()
        s.reset(obs)
        outs.append(torch.stack([s.step(obs) for _ in range(20)]))
    assert outs[0].shape == (20, 3, 2)
    assert torch.equal(outs[0], outs[1])
    assert torch.isfinite(outs[0]).all() and outs[0].abs().max() <= 0.5


def test_queue_reset_levels_and_one_network_call_per_tick_without_autograd():
    p = _policy()
    p.model = CountingNet(p.model)
    s = QueueSampler(p)
    obs = _obs()
    s.reset(obs)
    assert p.model.calls == p.config.horizon - 1
    assert s.levels.tolist()[0] == [4 * (h + 1) for h in range(8)]
    p.model.calls, p.model.grad_modes = 0, []
    for _ in range(5):
        s.step(obs)
    assert p.model.calls == 5 and not any(p.model.grad_modes)
    assert s.queue.shape == (3, 8, 2)


def test_queue_shifts_and_appends_fresh_noise():
    p = _policy()
    p.model = IdentityDenoiser()  # x0 = clip(x): slot h becomes c0_h * clip(x_h) + c1_h * x_h
    s = QueueSampler(p, seed=3)
    obs = _obs(1)
    s.reset(obs)
    before = s.queue.clone()
    s.step(obs)
    moved = s._c0[:, 1:] * before[:, 1:].clamp(-1, 1) + s._c1[:, 1:] * before[:, 1:]  # slots 1..H-1, updated
    torch.testing.assert_close(s.queue[:, :-1], moved, rtol=0, atol=1e-6)  # ... and shifted forward by one
    # the new slot H-1 is fresh noise, not any of the old entries
    assert not torch.isclose(s.queue[:, -1], before).all(-1).any()


def test_dp_replans_every_action_horizon_with_h_calls():
    p = _policy()
    p.model = CountingNet(p.model)
    s = DiffusionPolicySampler(p, action_horizon=4)
    obs = _obs()
    s.reset(obs)
    for _ in range(8):
        s.step(obs)
    assert p.model.calls == 2 * 8  # two plans of H=8 DDIM steps


def test_bad_inputs_raise_clear_errors():
    p = _policy()
    s = QueueSampler(p)
    with pytest.raises(RuntimeError, match="reset"):
        s.step(_obs())
    with pytest.raises(ValueError, match=r"obs must have shape \(B, obs_dim=4\)"):
        s.reset(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="batch dimension"):
        s.reset(torch.zeros(4))
    bad = _obs()
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf"):
        s.reset(bad)
    s.reset(_obs())
    with pytest.raises(ValueError, match="batch size"):
        s.step(_obs(2))
    with pytest.raises(ValueError, match="action_horizon"):
        DiffusionPolicySampler(p, action_horizon=9)
    with pytest.raises(ValueError, match="unknown sampler"):
        make_sampler("ddpm", p)
    with pytest.raises(ValueError, match="needs a guide"):
        make_sampler("guided-dp", p)
    with pytest.raises(ValueError, match="gradient must be"):
        QueueSampler(p, gradient="score")


def _run(s, n=6):
    obs = _obs()
    s.reset(obs)
    return torch.stack([s.step(obs) for _ in range(n)])


@pytest.mark.parametrize("gradient", ["network", "x0"])
@pytest.mark.parametrize("name", ["radp", "guided-dp"])
def test_guidance_moves_actions_towards_lower_cost(name, gradient):
    p = _policy()
    p.model = IdentityDenoiser()
    target = torch.tensor([0.4, -0.4])

    def guide(traj):  # pull every action towards target
        return (traj - target).pow(2).sum((-1, -2))

    free = _run(make_sampler("radp" if name == "radp" else "dp", p, config=SamplerConfig(seed=1)))
    guided_s = make_sampler(name, p, guide=guide, config=SamplerConfig(
        step=GuidanceStepConfig(eta=1.0, max_norm=10.0), seed=1, gradient=gradient))
    guided = _run(guided_s)
    d_free = (free - target).norm(dim=-1).mean()
    d_guided = (guided - target).norm(dim=-1).mean()
    assert d_guided < 0.85 * d_free
    assert guided_s.stats.guided > 0


@pytest.mark.parametrize("bad", ["nan", "inf_grad", "zero", "raises", "wrong_shape"])
@pytest.mark.parametrize("name", ["radp", "guided-dp"])
def test_bad_guides_fall_back_to_unguided_update(name, bad):
    p = _policy()

    def guide(traj):
        if bad == "nan":
            return traj.sum((-1, -2)) * float("nan")
        if bad == "inf_grad":
            return (traj.sum((-1, -2)) * 1e30) ** 20
        if bad == "zero":
            return 0 * traj.sum((-1, -2))
        if bad == "raises":
            raise RuntimeError("guide bug")
        return traj.sum()

    base = _run(make_sampler("radp" if name == "radp" else "dp", p, config=SamplerConfig(seed=2)))
    s = make_sampler(name, p, guide=guide, config=SamplerConfig(seed=2))
    with pytest.warns(RuntimeWarning) if bad in ("raises", "wrong_shape") else _nullcontext():
        out = _run(s)
    assert torch.isfinite(out).all() and out.abs().max() <= 0.5
    torch.testing.assert_close(out, base)  # the unguided update, exactly
    assert s.stats.guided == 0 and sum(s.stats.skipped.values()) > 0


def test_guide_receives_levels_when_it_asks_for_them():
    p = _policy()
    seen = []

    def guide(traj, levels):
        seen.append(levels.clone())
        return traj.pow(2).sum((-1, -2))

    s = QueueSampler(p, guide=guide)
    _run(s, 2)
    assert seen and seen[0][0].tolist() == [4 * (h + 1) for h in range(8)]


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def test_signal_rate_weight_is_inert_for_guided_dp_but_reweights_the_queue():
    """Weighting the cost by sqrt(alpha_bar(level)): DP's shared level makes it a constant factor, which the
    Polyak step ignores; RA-DP's staircase of levels makes it shift the correction to the executed end."""
    p = _policy()
    p.model = IdentityDenoiser()
    target = torch.tensor([0.4, -0.4])

    def wp(traj):
        return (traj - target).pow(2).sum((-1, -2))

    def weighted(traj, levels):
        return ((traj - target).pow(2).sum(-1) * p.noise.signal_rate(levels)).sum(-1)

    step = GuidanceStepConfig(eta=0.5, max_norm=10.0)
    for name, same in (("guided-dp", True), ("radp", False)):
        a = _run(make_sampler(name, p, guide=wp, config=SamplerConfig(step=step, seed=2)), n=6)
        b = _run(make_sampler(name, p, guide=weighted, config=SamplerConfig(step=step, seed=2)), n=6)
        assert torch.allclose(a, b, atol=1e-5) == same, name


def test_gradient_modes_differ_through_a_real_network():
    """'network' back-propagates through the network's Jacobian, 'x0' does not: with a real (non-identity)
    network the two corrections differ, and each equals its formula computed by hand."""
    from radp_core.denoiser import Denoiser
    from radp_core.guidance import Guidance
    from radp_core.sampling import SamplerStats

    torch.manual_seed(0)
    p = _policy().eval().requires_grad_(False)
    target = torch.tensor([0.4, -0.4])

    def guide(traj):
        return (traj - target).pow(2).sum((-1, -2))

    B, H, D = 2, p.config.horizon, p.config.action_dim
    x = torch.randn(B, H, D)
    levels = (p.tau * torch.arange(1, H + 1)).expand(B, H)
    hist = torch.randn(B, p.config.n_obs_steps, p.config.obs_dim)
    c0, _ = p.noise.ddim_coefficients(levels, levels - p.tau, x)
    actions = p.action_normalizer.frozen()
    cfg = GuidanceStepConfig(eta=0.5, max_norm=100.0)
    deltas = {}
    for mode in ("network", "x0"):
        stats = SamplerStats()
        _, deltas[mode] = Guidance(guide, cfg, mode, actions, stats).correction(Denoiser(p, stats), x, levels, hist, c0)
    # by hand: f and its gradient w.r.t. x (through the network) and w.r.t. x0
    xg = x.clone().requires_grad_(True)
    with torch.enable_grad():
        x0 = p.predict_x0(xg, levels, hist)
        f = guide(actions.unnormalize(x0))
        g_x, g_x0 = torch.autograd.grad(f.sum(), (xg, x0))

    def polyak(g):
        n = g.flatten(1).norm(dim=1).view(B, 1, 1)
        return 0.5 * f.detach().view(B, 1, 1) / n**2 * g

    torch.testing.assert_close(deltas["network"], polyak(g_x), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(deltas["x0"], c0 * polyak(g_x0), rtol=1e-4, atol=1e-6)
    assert not torch.allclose(deltas["network"], deltas["x0"], atol=1e-3)


def _correction(p, guide, cfg, mode, B=2, seed=0):
    from radp_core.denoiser import Denoiser
    from radp_core.guidance import Guidance
    from radp_core.sampling import SamplerStats

    g = torch.Generator().manual_seed(seed)
    H, D = p.config.horizon, p.config.action_dim
    x = torch.randn(B, H, D, generator=g)
    levels = (p.tau * torch.arange(1, H + 1)).expand(B, H)
    hist = torch.randn(B, p.config.n_obs_steps, p.config.obs_dim, generator=g)
    c0, _ = p.noise.ddim_coefficients(levels, levels - p.tau, x)
    stats = SamplerStats()
    x0, delta = Guidance(guide, cfg, mode, p.action_normalizer.frozen(), stats).correction(
        Denoiser(p, stats), x, levels, hist, c0)
    return x, x0, delta, c0, stats


def test_guide_iters_repeat_the_step_where_the_previous_one_moved_the_plan():
    """iters=k in x0 mode is k Polyak steps, each from the cost and gradient at the point the previous ones
    reached (computed by hand); the last cost is the unguided prediction's; iters=1 is the single step."""
    from radp_guide.step import guidance_step

    torch.manual_seed(0)
    p = _policy().eval().requires_grad_(False)
    actions = p.action_normalizer.frozen()
    wall = 0.3  # a compact-support cost: every action's first coordinate pushed below 0.3 m

    def guide(traj):
        return torch.relu(traj[..., 0] - wall).pow(2).sum(-1)

    one = GuidanceStepConfig(eta=1.0, max_norm=100.0)
    x, x0, d1, c0, _ = _correction(p, guide, one, "x0")
    _, _, d3, _, stats = _correction(p, guide, GuidanceStepConfig(eta=1.0, max_norm=100.0, iters=3), "x0")
    y, total = x0.clone(), torch.zeros_like(x0)
    for i in range(3):
        yg = y.clone().requires_grad_(True)
        with torch.enable_grad():
            f = guide(actions.unnormalize(yg))
            (g,) = torch.autograd.grad(f.sum(), yg)
        step = guidance_step(f.detach(), g, one).delta
        if i == 0:
            torch.testing.assert_close(d1, c0 * step)
            torch.testing.assert_close(stats.last_cost, f.detach())
        total, y = total + step, y - step
    torch.testing.assert_close(d3, c0 * total)
    # more steps: the corrected prediction is closer to the cost's zero set than after one step
    cost = lambda d: guide(actions.unnormalize(x0 - d / c0)).sum()  # noqa: E731
    assert cost(d3) < 0.5 * cost(d1) and cost(d1) < guide(actions.unnormalize(x0)).sum()
    assert stats.guided == int((stats.last_cost > 0).sum()) >= 1  # the first step counts, once per element


def test_guide_iters_through_the_network_cost_one_pass_each_and_validate():
    p = _policy()
    p.model = CountingNet(p.model)
    target = torch.tensor([0.4, -0.4])

    def guide(traj):
        return (traj - target).pow(2).sum((-1, -2))

    _, _, d, _, _ = _correction(p, guide, GuidanceStepConfig(eta=0.5, iters=4), "network")
    assert p.model.calls == 4 and all(p.model.grad_modes) and torch.isfinite(d).all()
    s = make_sampler("radp", p, guide=guide, config=SamplerConfig(step=GuidanceStepConfig(eta=0.5, iters=2)))
    out = _run(s, n=3)
    assert torch.isfinite(out).all() and out.abs().max() <= 0.5
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="iters must be an (int >= 1|integer)"):
            GuidanceStepConfig(iters=bad)
