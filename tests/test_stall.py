"""StallConfig: a larger guidance step cap for an environment whose commands stalled while its guide charges."""

from dataclasses import replace

import pytest
import torch

import radp_core.guidance as guidance_module
from radp_core import QueueSampler, SamplerConfig, StallConfig, make_sampler
from radp_guide import GuidanceStepConfig
from radp_guide.step import guidance_step
from tests.conftest import tiny_policy


def test_guidance_step_takes_a_cap_per_element():
    cost = torch.tensor([100.0, 100.0, 0.01])
    grad = torch.ones(3, 4)
    cfg = GuidanceStepConfig(eta=1.0, max_norm=0.3)
    caps = torch.tensor([0.3, 2.0, 2.0])
    res = guidance_step(cost, grad, cfg, max_norm=caps)
    norms = res.delta.norm(dim=1)
    assert torch.allclose(norms[:2], torch.tensor([0.3, 2.0]))
    # below its cap an element takes its Polyak step, eta f / ||g||, whatever the cap
    assert torch.allclose(norms[2], torch.tensor(0.01 / 2.0))
    # the config's cap for every element is the same as no override
    same = guidance_step(cost, grad, cfg, max_norm=torch.full((3,), 0.3))
    assert torch.equal(same.delta, guidance_step(cost, grad, cfg).delta)
    for bad in (torch.ones(2), torch.tensor([1.0, 0.0, 1.0]), torch.tensor([1.0, float("nan"), 1.0])):
        with pytest.raises(ValueError, match="max_norm"):
            guidance_step(cost, grad, cfg, max_norm=bad)


@pytest.mark.parametrize("field,value", [("window", 1), ("window", 2.5), ("hold", 0), ("min_motion", 0.0),
                                         ("min_cost", float("nan")), ("max_norm", -1.0), ("max_norm", True)])
def test_stall_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=f"StallConfig.{field}"):
        StallConfig(**{field: value})


def test_stall_is_an_option_of_the_queue_sampler_only():
    pol = tiny_policy()
    with pytest.raises(ValueError, match="stall"):
        make_sampler("dp", pol, config=SamplerConfig(stall=StallConfig()))
    with pytest.raises(ValueError, match="SamplerConfig.stall"):
        SamplerConfig(stall={"window": 40})
    s = make_sampler("radp", pol, guide=_guide, config=SamplerConfig(stall=StallConfig(window=5)))
    assert isinstance(s, QueueSampler) and s.stall == StallConfig(window=5)


def _guide(traj):
    return 10.0 + (traj ** 2).sum(dim=(1, 2))  # always above min_cost


class _Spy:
    """Wraps the guidance step as the Guidance module calls it, recording the per-row caps."""

    def __init__(self, monkeypatch):
        self.caps = []
        real = guidance_module.guidance_step

        def spy(cost, grad, config, max_norm=None):
            self.caps.append(None if max_norm is None else max_norm.clone())
            return real(cost, grad, config, max_norm)

        monkeypatch.setattr(guidance_module, "guidance_step", spy)


def _run(sampler, ticks, obs):
    sampler.reset(obs)
    return torch.stack([sampler.step(obs) for _ in range(ticks)], dim=1)


def test_held_commands_get_the_larger_cap_after_the_window(monkeypatch):
    spy = _Spy(monkeypatch)
    pol, obs = tiny_policy(), torch.zeros(2, 4)
    cfg = StallConfig(window=5, max_norm=1.5, hold=3)
    # environment 0 is held where it is (a filter that stops it), environment 1 moves 0.05 per tick
    t = [0]

    def hold_first(a):
        t[0] += 1
        out = a.clone()
        out[0] = 0.0
        out[1] = torch.clamp(torch.tensor(-0.9 + 0.05 * (t[0] % 36)), -1, 1)
        return out

    s = QueueSampler(pol, guide=_guide, step=GuidanceStepConfig(eta=1.0, max_norm=0.3), stall=cfg,
                     action_filter=hold_first)
    _run(s, 12, obs)
    # one guided call per tick (the reset's are unguided). No larger cap until the window holds 5 + 1 commands
    # (after the 6th tick); then environment 0's calls take 1.5 and environment 1's keep 0.3
    guided = spy.caps[-12:]
    assert [c is None for c in guided] == [True] * 6 + [False] * 6, guided
    assert all(torch.allclose(c, torch.tensor([1.5, 0.3])) for c in guided[6:])
    assert s.stalled.tolist() == [True, False]
    assert s.stats.stalled == 6
    # a new episode starts without a stall
    s.reset(obs)
    assert s.stalled is None


def test_a_stall_needs_the_guide_to_charge(monkeypatch):
    spy = _Spy(monkeypatch)
    s = QueueSampler(tiny_policy(), guide=lambda traj: 0.5 + 0 * traj.sum(dim=(1, 2)),
                     step=GuidanceStepConfig(max_norm=0.3), stall=StallConfig(window=3, min_cost=1.0),
                     action_filter=torch.zeros_like)
    _run(s, 10, torch.zeros(1, 4))
    assert all(c is None for c in spy.caps)
    assert s.stats.stalled == 0 and not bool(s.stalled.any())


def test_an_episode_that_never_stalls_is_unchanged():
    pol, obs = tiny_policy(), torch.randn(3, 4)
    t = [0]

    def ramp(a):  # every environment's command moves 0.04 per tick
        t[0] += 1
        return torch.full_like(a, -0.9 + 0.04 * (t[0] % 45))

    runs = []
    for stall in (None, StallConfig(window=4)):
        t[0] = 0
        s = QueueSampler(pol, guide=_guide, step=GuidanceStepConfig(max_norm=0.3), seed=3, stall=stall,
                         action_filter=ramp)
        s.reset(obs)
        runs.append(torch.stack([s.queue.clone()] + [(s.step(obs), s.queue.clone())[1] for _ in range(15)]))
    assert torch.equal(runs[0], runs[1])


def test_the_cap_scales_with_the_stride_as_the_step_config_does(monkeypatch):
    spy = _Spy(monkeypatch)
    s = QueueSampler(tiny_policy(), guide=_guide, step=GuidanceStepConfig(max_norm=0.3),
                     stall=StallConfig(window=4, max_norm=2.0), action_filter=torch.zeros_like)
    obs = torch.zeros(1, 4)
    s.reset(obs, stride=2)
    g = s.guidance
    g.step_config = replace(g.step_config, max_norm=0.6)  # what the real-time controller does for stride 2
    for _ in range(5):
        s.step_chunk(obs)
    assert torch.allclose(spy.caps[-1], torch.tensor([4.0]))
