"""The fast control tick (issue #13): the same numbers as the reference path, to 1e-5."""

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


@pytest.mark.parametrize("cin,cout,k,pad,T", [(3, 8, 5, 2, 16), (8, 4, 3, 1, 4), (6, 6, 3, 0, 7)])
def test_gemm_conv_equals_conv1d_in_value_and_input_gradient(cin, cout, k, pad, T):
    from radp_core.fast import GemmConv1d

    conv = torch.nn.Conv1d(cin, cout, k, padding=pad).double()
    gemm = GemmConv1d(conv)
    x = torch.randn(2, cin, T, dtype=torch.float64, requires_grad=True)
    torch.testing.assert_close(gemm(x), conv(x), rtol=0, atol=1e-12)
    torch.autograd.gradcheck(gemm, (x,))
    g = torch.randn_like(conv(x))
    (ref,) = torch.autograd.grad(conv(x), x, g)
    (got,) = torch.autograd.grad(gemm(x), x, g)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="stride-1"):
        GemmConv1d(torch.nn.Conv1d(cin, cout, 3, stride=2, padding=1))


def test_gemm_network_replaces_the_convolutions_and_keeps_outputs_and_gradients():
    from radp_core.fast import GemmConv1d, gemm_network

    p = _policy()
    g = gemm_network(p.model)
    assert any(isinstance(m, GemmConv1d) for m in g.modules())
    assert not any(isinstance(m, torch.nn.Conv1d) and m.kernel_size[0] > 1 and m.stride == (1,) for m in g.modules())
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
    guide = WorkspaceBox([-0.2, -0.2], [0.2, 0.2])
    fast, ref = (QueueSampler(p, guide=guide, seed=5, compile=c) for c in (True, False))
    assert fast.compile and not ref.compile
    obs = torch.rand(2, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    assert fast.denoiser.compiled is not None and ref.denoiser.compiled is None
    for t in range(6):
        o = torch.rand(2, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
        torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
    assert fast.stats.guided == ref.stats.guided > 0
    with pytest.raises(ValueError, match="cache_levels"):
        QueueSampler(p, guide=guide, compile=True, cache_levels=False)
    assert not QueueSampler(p, compile=True).compile  # nothing to differentiate without a guide
    assert not QueueSampler(p, guide=guide, gradient="x0", compile=True).compile
