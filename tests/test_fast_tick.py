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
