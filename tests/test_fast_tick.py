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
    """The network through its compiled copy, and with an x0-gradient guide the guide's correction through its own
    compiled function (every tick after the first, which fills the lazy caches eagerly)."""
    p = _policy()
    kw = {} if gradient is None else {"guide": WorkspaceBox([-0.2, -0.2], [0.2, 0.2]), "gradient": gradient}
    fast, ref = (QueueSampler(p, seed=5, compile=c, **kw) for c in (True, False))
    obs = torch.rand(2, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    assert fast.denoiser.compiled is not None and (gradient is None) == (fast.guidance is None)
    calls = []
    compiled = fast.denoiser.compiled
    fast.denoiser.compiled = lambda *a: calls.append(1) or compiled(*a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback to the eager path
        for t in range(5):
            o = torch.rand(2, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
            torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
    assert len(calls) == 5  # every tick's network call went through the compiled copy
    assert fast.stats.network_calls == ref.stats.network_calls
    if gradient is not None:
        assert fast.guidance.fused_calls == 4 and fast.stats.guided == ref.stats.guided > 0
        torch.testing.assert_close(fast.stats.last_cost, ref.stats.last_cost, rtol=1e-5, atol=1e-6)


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
    # the x0 gradient: each sampler's compiled network forward and guide correction (the network-gradient graphs,
    # forward and backward, cost minutes of C++ compilation each on a cold cache, and are tested above)
    pairs = [tuple(QueueSampler(p, guide=WorkspaceBox([-0.2, -0.2], [0.2, 0.2]), seed=5, compile=c, gradient="x0")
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


def test_a_level_weighted_guide_compiles_into_one_graph_and_equals_the_eager_ticks():
    """A weight that is a function of the noise levels (the scene guides' signal-rate weighting) is checked in the
    eager path only: its data-dependent check would split the compiled correction into pieces run one by one."""
    p = _policy()

    def weight(levels):
        return p.noise.signal_rate(levels)

    guides = [WorkspaceBox([-0.2, -0.2], [0.2, 0.2]) * weight for _ in range(2)]
    for gradient in ("network", "x0"):
        fast, ref = (QueueSampler(p, guide=g, seed=5, gradient=gradient, compile=c)
                     for g, c in zip(guides, (True, False), strict=True))
        obs = torch.rand(2, 4) * 2 - 1
        for s in (fast, ref):
            s.reset(obs)
        # the cost as dynamo traces it (inside torch.func.grad a break makes the whole correction run eagerly)
        explained = torch._dynamo.explain(fast.guidance.cost)(fast.queue.clone().requires_grad_(True), fast.levels)
        assert explained.graph_break_count == 0 and explained.graph_count == 1, explained.break_reasons
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            for t in range(4):
                o = torch.rand(2, 4, generator=torch.Generator().manual_seed(t)) * 2 - 1
                torch.testing.assert_close(fast.step(o), ref.step(o), rtol=0, atol=1e-5)
        assert fast.guidance.fused_calls == 3 and fast.stats.guided == ref.stats.guided > 0
    with pytest.raises(ValueError, match="weight of .* NaN"):  # the eager path still checks the weight
        (WorkspaceBox([-0.2, -0.2], [0.2, 0.2]) * (lambda lv: torch.full(lv.shape, float("nan"))))(
            torch.zeros(1, 8, 2), levels=torch.ones(1, 8, dtype=torch.long))


def test_compile_auto_compiles_a_single_queue_where_a_compiler_exists(monkeypatch):
    import radp_core.fast as fast_mod

    p = _policy()
    s = QueueSampler(p, guide=WorkspaceBox([-0.2, -0.2], [0.2, 0.2]), seed=5, gradient="x0", compile="auto")
    s.reset(torch.zeros(2, 4))  # a batch of two queues: eager
    assert s.denoiser.compiled is None and s.guidance.fused is None
    s.reset(torch.zeros(1, 4))  # one queue, a robot's tick: compiled (this machine has a C++ compiler)
    assert fast_mod.compile_available()
    assert s.denoiser.compiled is not None and s.guidance.fused is not None
    s.step(torch.zeros(1, 4))
    s.reset(torch.zeros(3, 4))  # back to a batch: eager again
    assert s.denoiser.compiled is None and s.guidance.fused is None
    monkeypatch.setattr(fast_mod, "compile_available", lambda: False)
    s2 = QueueSampler(p, seed=5, compile="auto")
    s2.reset(torch.zeros(1, 4))
    assert s2.denoiser.compiled is None
    with pytest.raises(ValueError, match="compile must be True, False or 'auto'"):
        QueueSampler(p, compile="always")


def test_compile_available_needs_a_cpp_compiler(monkeypatch, tmp_path):
    from radp_core.fast import compile_available

    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.delenv("CXX", raising=False)
    assert not compile_available()
    cxx = tmp_path / "c++"
    cxx.write_text("#!/bin/sh\n")
    cxx.chmod(0o755)
    assert compile_available()


def test_a_compiled_network_that_fails_falls_back_to_the_eager_network_for_good():
    """A broken compiler toolchain (or any failure of the compiled network) must not stop a control loop: one
    warning, the eager network's numbers, and no second try at the next reset."""
    p = _policy()
    fast, ref = (QueueSampler(p, seed=5, compile=c) for c in ("auto", False))
    obs = torch.rand(1, 4) * 2 - 1
    for s in (fast, ref):
        s.reset(obs)
    assert fast.denoiser.compiled is not None

    def broken(*_):
        raise RuntimeError("no compiler today")

    fast.denoiser.compiled = broken
    with pytest.warns(RuntimeWarning, match="compiled network failed"):
        torch.testing.assert_close(fast.step(obs), ref.step(obs), rtol=0, atol=1e-6)
    assert fast.denoiser.compiled is None and fast.denoiser.compile_failed
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for s in (fast, ref):
            s.reset(obs)
        assert fast.denoiser.compiled is None
        torch.testing.assert_close(fast.step(obs), ref.step(obs), rtol=0, atol=1e-6)
