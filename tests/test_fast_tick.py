"""The fast control tick (issue #13): the same numbers as the reference path, to 1e-5."""

import warnings

import pytest
import torch
from conftest import tiny_policy

from radp_core import QueueSampler
from radp_guide import WorkspaceBox


def _policy():
    p = tiny_policy(action_low=(-0.5, -0.5), action_high=(0.5, 0.5))
    p.obs_normalizer.fit(torch.rand(100, 4) * 2 - 1)
    p.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    return p


def test_level_features_reproduce_the_network():
    p = _policy()
    x, obs = torch.randn(3, 8, 2), torch.randn(3, 2, 4)
    levels = torch.randint(0, p.K + 1, (3, 8))
    ref = p.model(x, levels, obs)
    with torch.no_grad():
        feats = p.model.level_features(levels)
    torch.testing.assert_close(p.model(x, levels, obs, feats), ref, rtol=0, atol=1e-6)


@pytest.mark.parametrize("guided", [False, True])
@pytest.mark.parametrize("gradient", ["network", "x0"])
def test_cached_queue_ticks_equal_the_reference_ticks(guided, gradient):
    p = _policy()
    guide = WorkspaceBox([-0.2, -0.2], [0.2, 0.2]) if guided else None
    fast, ref = (QueueSampler(p, guide=guide, seed=5, gradient=gradient, cache_levels=c) for c in (True, False))
    obs = torch.rand(2, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    for t in range(12):
        o = torch.rand(2, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
        torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
    torch.testing.assert_close(fast.queue, ref.queue, rtol=0, atol=1e-5)
    if guided:
        assert fast.stats.guided == ref.stats.guided > 0


@pytest.mark.parametrize("guided", [False, True])
def test_jit_ticks_equal_the_eager_ticks(guided):
    p = _policy()
    guide = WorkspaceBox([-0.2, -0.2], [0.2, 0.2]) if guided else None
    fast, ref = (QueueSampler(p, guide=guide, seed=5, gradient="x0", jit=j) for j in (True, False))
    assert fast.jit and not ref.jit
    for B in (2, 3):  # the frozen copy serves every batch size
        obs = torch.rand(B, 4) * 2 - 1
        for s in (fast, ref):
            s.reset(obs)
        assert fast.denoiser.frozen is not None
        for t in range(6):
            o = torch.rand(B, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
            torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="cache_levels"):
        QueueSampler(p, jit=True, cache_levels=False)
    assert not QueueSampler(p, guide=WorkspaceBox([-0.2, -0.2], [0.2, 0.2]), jit=True).jit  # network gradient


@pytest.mark.parametrize("cin,cout,k,stride,pad,T", [(3, 8, 5, 1, 2, 16), (8, 4, 3, 1, 1, 4), (6, 6, 3, 1, 0, 7),
                                                    (5, 7, 3, 2, 1, 16), (4, 6, 3, 2, 0, 9), (5, 3, 1, 1, 0, 6)])
def test_gemm_conv_equals_conv1d_in_value_and_input_gradient(cin, cout, k, stride, pad, T):
    from radp_core.fast import GemmConv1d

    conv = torch.nn.Conv1d(cin, cout, k, stride=stride, padding=pad).double()
    _check_same_map(GemmConv1d(conv), conv, torch.randn(2, cin, T, dtype=torch.float64, requires_grad=True))
    with pytest.raises(ValueError, match="undilated"):
        GemmConv1d(torch.nn.Conv1d(cin, cout, 3, dilation=2))


@pytest.mark.parametrize("cin,cout,k,stride,pad,out_pad,T", [(6, 6, 4, 2, 1, 0, 8), (5, 7, 3, 2, 1, 1, 5),
                                                             (4, 3, 5, 3, 2, 0, 4), (4, 4, 3, 1, 1, 0, 6)])
def test_gemm_conv_transpose_equals_conv_transpose1d(cin, cout, k, stride, pad, out_pad, T):
    from radp_core.fast import GemmConvTranspose1d

    conv = torch.nn.ConvTranspose1d(cin, cout, k, stride, pad, output_padding=out_pad).double()
    _check_same_map(GemmConvTranspose1d(conv), conv, torch.randn(2, cin, T, dtype=torch.float64,
                                                                 requires_grad=True))
    with pytest.raises(ValueError, match="undilated"):
        GemmConvTranspose1d(torch.nn.ConvTranspose1d(cin, cout, 3, groups=1, dilation=2))


def _check_same_map(gemm, conv, x):
    """gemm equals conv in value and input gradient (float64), and its gradient passes gradcheck."""
    torch.testing.assert_close(gemm(x), conv(x), rtol=0, atol=1e-12)
    torch.autograd.gradcheck(gemm, (x,))
    g = torch.randn_like(conv(x))
    (ref,) = torch.autograd.grad(conv(x), x, g)
    (got,) = torch.autograd.grad(gemm(x), x, g)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)


def test_gemm_network_replaces_the_convolutions_and_keeps_outputs_and_gradients():
    from radp_core.fast import GemmConv1d, gemm_network

    p = _policy()
    g = gemm_network(p.model)
    assert any(isinstance(m, GemmConv1d) for m in g.modules())
    assert not any(isinstance(m, (torch.nn.Conv1d, torch.nn.ConvTranspose1d)) for m in g.modules())
    assert all(not q.requires_grad for q in g.parameters()) and any(q.requires_grad for q in p.model.parameters())
    x, obs = torch.randn(3, 8, 2, requires_grad=True), torch.randn(3, 2, 4)
    levels = torch.randint(0, p.K + 1, (3, 8))
    ref, got = p.model(x, levels, obs), g(x, levels, obs)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-5)
    w = torch.randn_like(ref)
    torch.testing.assert_close(torch.autograd.grad(got, x, w)[0], torch.autograd.grad(ref, x, w)[0], rtol=0,
                               atol=1e-5)


def test_compiled_guided_ticks_equal_the_eager_ticks():
    p = _policy()
    guides = [WorkspaceBox([-0.2, -0.2], [0.2, 0.2]) for _ in range(2)]
    fast, ref = (QueueSampler(p, guide=g, seed=5, compile=c) for g, c in zip(guides, (True, False), strict=True))
    assert fast.compile and not ref.compile
    obs = torch.rand(2, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    assert fast.guidance.fused is not None and ref.guidance.fused is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback to the eager path
        for t in range(8):
            if t == 4:  # the guide's data changed between ticks: the compiled tick must follow it
                for g in guides:
                    g.update(lo=[-0.05, -0.3], hi=[0.1, 0.05])
            o = torch.rand(2, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
            torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
    assert fast.guidance.fused_calls == 7  # every tick after the first (eager: it fills the lazy caches)
    assert fast.stats.guided == ref.stats.guided > 0
    assert fast.stats.network_calls == ref.stats.network_calls
    torch.testing.assert_close(fast.stats.last_cost, ref.stats.last_cost, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="cache_levels"):
        QueueSampler(p, guide=guides[0], compile=True, cache_levels=False)


@pytest.mark.parametrize("gradient", [None, "x0"])
def test_compiled_unguided_and_x0_gradient_ticks_equal_the_eager_ticks(gradient):
    p = _policy()
    kw = {} if gradient is None else {"guide": WorkspaceBox([-0.2, -0.2], [0.2, 0.2]), "gradient": gradient}
    fast, ref = (QueueSampler(p, seed=5, compile=c, **kw) for c in (True, False))
    obs = torch.rand(2, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    assert fast.denoiser.compiled is not None and (fast.guidance is None or fast.guidance.fused is None)
    calls = []
    compiled = fast.denoiser.compiled
    fast.denoiser.compiled = lambda *a: calls.append(1) or compiled(*a)
    for t in range(5):
        o = torch.rand(2, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
        torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
    assert len(calls) == 5  # every tick's network call went through the compiled copy


def test_a_guide_the_compiled_tick_cannot_take_falls_back_to_the_eager_path():
    p = _policy()

    def guide(traj):  # raises at run time: the eager path skips the tick, the compiled one falls back first
        if float(traj.detach().abs().max()) > -1.0:
            raise RuntimeError("not today")
        return traj.sum((1, 2))

    fast, ref = (QueueSampler(p, guide=guide, seed=5, compile=c) for c in (True, False))
    obs = torch.rand(2, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    with pytest.warns(RuntimeWarning, match="compiled guided tick failed"):
        for _ in range(2):  # the first tick is eager, the second tries the compiled function
            torch.testing.assert_close(fast.step(obs), ref.step(obs), rtol=0, atol=1e-5)
    assert fast.guidance.fused is None and fast.guidance.fused_calls == 0
    assert fast.stats.skipped == ref.stats.skipped
    torch.testing.assert_close(fast.step(obs), ref.step(obs), rtol=0, atol=1e-5)


def test_compiled_ticks_of_two_networks_keep_their_own_graphs():
    """The compiled graphs skip guards on modules, so each sampler's must be its own: a second network of another
    architecture and one with other weights get their own numbers."""
    from radp_core import Policy, PolicyConfig, ScheduleConfig, UNetConfig

    p1 = _policy()
    pc = PolicyConfig(obs_dim=4, action_dim=2, horizon=8, n_obs_steps=2, noise_levels="mixed", prediction="sample")
    p2 = Policy(pc, UNetConfig(down_dims=(8, 16), n_groups=4, step_embed_dim=16, cond_dim=16, kernel_size=3),
                ScheduleConfig(num_train_steps=32))
    p2.obs_normalizer.fit(torch.rand(100, 4) * 2 - 1)
    p2.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    p3 = _policy()
    with torch.no_grad():
        for q in p3.model.parameters():
            q.add_(0.05 * torch.randn_like(q))
    obs = torch.rand(2, 4) * 2 - 1
    pairs = [tuple(QueueSampler(p, guide=WorkspaceBox([-0.2, -0.2], [0.2, 0.2]), seed=5, compile=c)
                   for c in (True, False)) for p in (p1, p2, p3)]
    for pair in pairs:
        for s in pair:
            s.reset(obs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for t in range(3):
            for fast, ref in pairs:
                # the first tick to 1e-5 (here ~5e-7); the queues then carry those differences on, and through the
                # normalised guidance step they grow to ~1.5e-5 by the third tick on an AVX2 CPU. A graph of another
                # network would be off by ~1e-1.
                torch.testing.assert_close(fast.step(obs), ref.step(obs), rtol=0, atol=1e-5 if t == 0 else 1e-4)
