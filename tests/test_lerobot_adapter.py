"""A LeRobot DiffusionPolicy's network under radp's samplers (issue #32), tested without lerobot installed: a radp
network called in LeRobot's convention (timestep = level - 1, flattened global conditioning, a sequence that starts
at the oldest observation) must give radp's own plans, and DDIM must match diffusers' DDIMScheduler."""

import sys

import pytest
import torch
from conftest import tiny_policy

from radp_core import ScheduleConfig, make_sampler
from radp_core.lerobot import LeRobotDiffusion, normalizer_bounds


class InLeRobotConvention(torch.nn.Module):
    """A radp network behind LeRobot's U-Net call: unet(x, timestep (B,), global_cond=(B, N * Do))."""

    def __init__(self, net, n_obs, obs_dim):
        super().__init__()
        self.net, self.n_obs, self.obs_dim = net, n_obs, obs_dim

    def forward(self, x, timestep, global_cond):
        levels = (timestep + 1)[:, None].expand(x.shape[0], x.shape[1])
        return self.net(x, levels, global_cond.reshape(x.shape[0], self.n_obs, self.obs_dim))


def condition(batch):  # LeRobot's _prepare_global_conditioning for state + environment state
    return torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1).flatten(1)


def _pair(K=32, prediction="epsilon", adapter_K=None):
    p = tiny_policy(noise_levels="shared", prediction=prediction, K=K, action_low=(-1.0, -2.0), action_high=(1.0, 2.0))
    p.obs_normalizer.fit(torch.randn(100, 4) * 0.3 + 0.5)
    p.action_normalizer.fit(torch.randn(100, 2))
    schedule = p.schedule_config if adapter_K is None else ScheduleConfig(num_train_steps=adapter_K)
    a = LeRobotDiffusion(InLeRobotConvention(p.model, 2, 4), condition, schedule, obs_dim=4,
                         state_index=[0, 1], env_index=[2, 3], obs_low=p.obs_normalizer.low,
                         obs_high=p.obs_normalizer.high, action_norm_low=p.action_normalizer.low,
                         action_norm_high=p.action_normalizer.high, action_low=(-1.0, -2.0), action_high=(1.0, 2.0),
                         horizon=8, n_obs_steps=2, prediction=prediction)
    return p, a


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_adapter_plans_what_radp_plans_from_the_current_tick_on(prediction):
    p, a = _pair(prediction=prediction)
    assert a.action_offset == 1
    obs = torch.rand(3, 4)
    ours, theirs = make_sampler("dp", p, action_horizon=4), make_sampler("dp", a, action_horizon=4)
    ours.reset(obs)
    theirs.reset(obs)
    full, chunk = ours.plan_chunk(obs), theirs.plan_chunk(obs)
    assert chunk.shape == (3, 7, 2)  # H - (n_obs_steps - 1): the first action lies in the past
    torch.testing.assert_close(chunk, full[:, 1:], rtol=1e-5, atol=1e-6)
    ours.reset(obs)
    theirs.reset(obs)
    torch.testing.assert_close(theirs.step(obs), ours.plan_chunk(obs)[:, 1])  # executes the current tick's action


def test_ddim_matches_diffusers_ddim_scheduler_in_lerobots_sampling_loop():
    from diffusers import DDIMScheduler

    p, a = _pair(K=32)
    obs = torch.rand(2, 4)
    s = make_sampler("dp", a, action_horizon=4)
    s.reset(obs)
    g = s.generator.get_state()
    plan = s.plan_chunk(obs)
    # LeRobot's conditional_sample with a DDIM scheduler of H steps on the same noise and conditioning
    sched = DDIMScheduler(num_train_timesteps=32, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          clip_sample_range=1.0, prediction_type="epsilon", timestep_spacing="trailing")
    sched.set_timesteps(8)
    x = torch.randn(2, 8, 2, generator=torch.Generator().set_state(g))
    hist = s.history.value
    cond = condition({"observation.state": hist[..., :2], "observation.environment_state": hist[..., 2:]})
    unet = a.model.unet
    with torch.no_grad():
        for t in sched.timesteps:
            eps = unet(x, torch.full((2,), int(t)), global_cond=cond)
            # radp's DDIM re-derives eps from the clipped x0: diffusers' use_clipped_model_output=True
            x = sched.step(eps, t, x, use_clipped_model_output=True).prev_sample
    ref = a.action_normalizer.unnormalize(x)[:, 1:].clamp(torch.tensor([-1.0, -2.0]), torch.tensor([1.0, 2.0]))
    torch.testing.assert_close(plan, ref, rtol=1e-4, atol=1e-5)


def test_guided_dp_guides_it_on_the_actions_from_now_on():
    _, a = _pair()
    seen = []

    def guide(traj):
        seen.append(traj.shape)
        return ((traj - torch.tensor([0.9, 1.8])) ** 2).sum((1, 2))

    obs = torch.rand(2, 4)
    free, guided = make_sampler("dp", a, action_horizon=4), make_sampler("guided-dp", a, guide=guide, action_horizon=4)
    for s in (free, guided):
        s.reset(obs)
    f, g = free.plan_chunk(obs), guided.plan_chunk(obs)
    assert seen and all(shape == (2, 7, 2) for shape in seen)
    assert guided.stats.guided > 0 and not torch.allclose(f, g)


def test_levels_grid_when_the_horizon_does_not_divide_k():
    _, a = _pair(adapter_K=100)  # LeRobot's default K = 100 with H = 8: levels floor(m K / H)
    s = make_sampler("dp", a, action_horizon=4)
    s.reset(torch.rand(1, 4))
    assert [int(k[0, 0]) for k, *_ in s._coef] == [100 * m // 8 for m in range(8, 0, -1)]
    assert torch.isfinite(s.plan_chunk(torch.rand(1, 4))).all()


def test_the_queue_and_per_action_levels_are_refused():
    _, a = _pair()
    with pytest.raises(ValueError, match="one noise level per sequence"):
        make_sampler("radp", a)
    with pytest.raises(ValueError, match="one noise level per sequence"):
        a.predict_x0(torch.zeros(1, 8, 2), torch.arange(1, 9)[None], torch.zeros(1, 2, 4))
    with pytest.raises(ValueError, match="save the LeRobot policy itself"):
        a.save_pretrained("x")


def test_normalizer_bounds_equal_lerobots_normalisation():
    x = torch.randn(50, 3, dtype=torch.float64)
    stats = {"min": x.min(0).values, "max": x.max(0).values, "mean": x.mean(0), "std": x.std(0)}
    from radp_core.normalizer import MinMaxNormalizer

    eps = 1e-8
    for mode, want in (("MIN_MAX", (x - stats["min"]) / (stats["max"] - stats["min"] + eps) * 2 - 1),
                       ("MEAN_STD", (x - stats["mean"]) / (stats["std"] + eps)), ("IDENTITY", x)):
        n = MinMaxNormalizer(3)
        lo, hi = normalizer_bounds(mode, stats, eps, 3)
        n.low.copy_(lo)
        n.high.copy_(hi)
        torch.testing.assert_close(n.normalize(x.float()), want.float(), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="QUANTILES"):
        normalizer_bounds("QUANTILES", stats, eps, 3)


def test_from_lerobot_without_lerobot_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "lerobot", None)  # `import lerobot...` raises ImportError
    with pytest.raises(ValueError, match=r"needs lerobot \(>= 0.4\).*pip install lerobot"):
        LeRobotDiffusion.from_lerobot("x", obs_dim=6, state_index=[0, 1, 2], action_low=[0] * 3, action_high=[1] * 3)


def test_radp_never_imports_lerobot():
    import subprocess

    code = ("import sys, radp_core, radp_guide, radp_bench, radp_core.lerobot, radp_bench.lerobot_data; "
            "print(any(m == 'lerobot' or m.startswith('lerobot.') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_adapter_runs_under_the_delay_protocol_and_the_async_loop():
    import numpy as np

    from radp_core import DiffusionPolicySampler
    from radp_core.realtime import AsyncControlLoop, Chunker, LatencyController

    _, a = _pair()
    lo, hi = np.array([-1.0, -2.0]), np.array([1.0, 2.0])
    # the delay protocol: a call every 4 ticks, each committed 2 ticks after its observation
    ctrl = LatencyController(Chunker(DiffusionPolicySampler(a, action_horizon=4), "chunk"), lo, hi, 0.0125, 2)
    obs = np.random.default_rng(0).uniform(0, 1, (30, 2, 4))
    ctrl.reset(obs[0])
    acts = np.stack([ctrl.step(o) for o in obs])
    assert acts.shape == (30, 2, 2) and np.isfinite(acts).all() and (acts >= lo).all() and (acts <= hi).all()
    # the chunker plans the H - action_offset = 7 actions from the call's tick on
    ch = Chunker(DiffusionPolicySampler(a, action_horizon=4), "chunk")
    assert ch.H == 7 and ch.reset(obs[0], 2).actions.shape == (2, 7, 2)
    # the asynchronous control loop, one robot
    sent = []
    loop = AsyncControlLoop(Chunker(DiffusionPolicySampler(a, action_horizon=4), "chunk"),
                            lambda: np.full(4, 0.5), sent.append, lo, hi, period=0.01, delay=1)
    st = loop.run(30)
    assert st.ticks == 30 == len(sent) and st.invalid == 0 and np.isfinite(np.stack(sent)).all()
