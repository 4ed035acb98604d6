"""Real time (radp_core.realtime): the delay protocol, the action schedule, the stride queue, RTC, the async loop."""

import math
import time

import numpy as np
import pytest
import torch
from conftest import tiny_policy

from radp_bench.rollout import reaction_steps
from radp_core import DiffusionPolicySampler, QueueSampler
from radp_core.realtime import ActionSchedule, AsyncControlLoop, Chunker, LatencyController, Plan, delay_steps
from radp_guide import MatchPrefix, WorkspaceBox, prefix_weights

LO, HI = np.array([-0.5, -0.5]), np.array([0.5, 0.5])


def _policy(horizon=8):
    p = tiny_policy(horizon=horizon, action_low=tuple(LO), action_high=tuple(HI))
    p.obs_normalizer.fit(torch.rand(100, 4) * 2 - 1)
    p.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    return p


def _obs_seq(T, B=2, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (T, B, 4))


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class SlowChunker(Chunker):
    """A chunker whose every call takes exactly ``k`` periods on a fake clock (and records its ticks)."""

    def __init__(self, *a, clock, k, period, **kw):
        super().__init__(*a, **kw)
        self.clock, self.k, self.period, self.calls = clock, k, period, []

    def call(self, window, tick, schedule):
        self.calls.append(tick)
        self.clock.t += self.k * self.period
        return super().call(window, tick, schedule)


def test_delay_steps_is_ceil_of_periods_and_validates():
    assert delay_steps(0.0, 0.0125) == 0
    assert delay_steps(3 * 0.0125, 0.0125) == 3  # exactly k periods: k, not k + 1 by float error
    assert delay_steps(3 * 0.0125 + 1e-4, 0.0125) == 4
    with pytest.raises(ValueError, match="period"):
        delay_steps(0.1, 0.0)
    with pytest.raises(ValueError, match="seconds"):
        delay_steps(math.nan, 0.01)


def test_schedule_merges_plans_holds_clamps_and_rejects_non_finite():
    s = ActionSchedule(LO, HI)
    s.reset(Plan(0, np.zeros((2, 4, 2)) + 0.1), np.zeros((2, 2)))
    s.commit(Plan(2, np.full((2, 4, 2), 0.2)), now=1)  # ticks 0 forgotten, 1 kept, 2.. replaced
    assert np.allclose(s.window(1, 1), 0.1) and np.allclose(s.window(2, 4), 0.2)
    assert np.isnan(s.window(6, 1)).all()
    bad = np.full((2, 4, 2), 9.0)
    bad[1, 0, 0] = np.nan
    s.commit(Plan(3, bad), now=2)
    assert np.allclose(s.window(3, 1)[0], 0.5)  # clamped to the bounds
    assert np.allclose(s.window(3, 1)[1], 0.2) and s.rejected.tolist() == [0, 1]  # env 1 kept its old plan
    a = s.action(2)
    assert np.allclose(a, 0.2)
    held = s.action(100)  # nothing committed: the last executed action is held and counted
    assert np.allclose(held, s.last) and s.holds.tolist() == [1, 1]


@pytest.mark.parametrize("mode", ["queue", "chunk"])
def test_zero_delay_is_the_synchronous_sampler(mode):
    p = _policy()
    obs = _obs_seq(30)
    make = (lambda: QueueSampler(p, seed=3)) if mode == "queue" else (lambda: DiffusionPolicySampler(p, seed=3))
    sync = make()
    sync.reset(torch.as_tensor(obs[0], dtype=torch.float32))
    ref = [sync.step(torch.as_tensor(o, dtype=torch.float32)).numpy() for o in obs]
    c = LatencyController(Chunker(make(), mode), LO, HI, 0.01, latency=0)
    c.reset(obs[0])
    out = [c.step(o) for o in obs]
    np.testing.assert_allclose(np.stack(out), np.stack(ref), atol=1e-6)


@pytest.mark.parametrize("mode,k", [("queue", 1), ("queue", 2), ("queue", 4), ("chunk", 3), ("chunk", 8)])
def test_a_policy_taking_k_periods_gets_exactly_k_stale_steps(mode, k):
    p, period, clock = _policy(), 0.0125, FakeClock()
    sampler = QueueSampler(p, seed=0) if mode == "queue" else DiffusionPolicySampler(p, seed=0, action_horizon=4)
    ch = SlowChunker(sampler, mode, clock=clock, k=k, period=period)
    c = LatencyController(ch, LO, HI, period, latency="measured", clock=clock)
    obs = _obs_seq(60)
    c.reset(obs[0])
    ch.calls.clear()
    fresh = []
    for t, o in enumerate(obs):
        c.step(o)
        if c.new_plan.all():
            fresh.append(t)
    assert set(c.delays[1:]) == {k}  # every call measured at exactly k periods
    # each plan takes over exactly k ticks after the call that made it
    assert [t + k for t in ch.calls if t + k < len(obs)] == [t for t in fresh if t > 0]
    if mode == "queue":  # stride k: one call per k ticks, nothing held
        assert np.diff(ch.calls).tolist() == [max(k, 1)] * (len(ch.calls) - 1)
        assert int(c.schedule.holds.sum()) == 0


def test_chunk_with_delay_at_least_the_horizon_holds_its_last_action():
    p = _policy()
    c = LatencyController(Chunker(DiffusionPolicySampler(p, seed=0), "chunk"), LO, HI, 0.01, latency=8)
    obs = _obs_seq(40)
    c.reset(obs[0])
    acts = np.stack([c.step(o) for o in obs])
    assert np.isfinite(acts).all() and (acts >= LO).all() and (acts <= HI).all()
    assert int(c.schedule.holds.min()) > 20  # every new chunk arrives stale: the robot holds


def test_stride_queue_levels_chunks_and_validation():
    p = _policy(horizon=8)
    q = QueueSampler(p, seed=0, stride=4)
    q.reset(torch.rand(2, 4))
    tau = p.tau
    assert q.levels[0].tolist() == [4 * tau] * 4 + [8 * tau] * 4
    a = q.step_chunk(torch.rand(2, 4))
    assert a.shape == (2, 4, 2) and torch.isfinite(a).all()
    with pytest.raises(RuntimeError, match="step_chunk"):
        q.step(torch.rand(2, 4))
    with pytest.raises(ValueError, match="stride"):
        QueueSampler(p, stride=3)
    with pytest.raises(ValueError, match="offset"):
        q.step_chunk(torch.rand(2, 4), offset=8)
    q.reset(torch.rand(2, 4), stride=1)
    assert q.levels[0].tolist() == [tau * (h + 1) for h in range(8)]


def test_implied_x0_is_x0_for_an_unguided_step_and_x_prev_when_clean():
    p = _policy()
    noise = p.noise
    x = torch.randn(2, 8, 2, dtype=torch.float64)
    x0 = torch.rand(2, 8, 2, dtype=torch.float64) * 1.8 - 0.9  # inside the clip range of ddim_step
    k = (p.tau * torch.arange(1, 9)).expand(2, 8)
    prev = noise.ddim_step(x, x0, k, k - p.tau)
    est = noise.implied_x0(x, x0, prev, k, k - p.tau)
    torch.testing.assert_close(est[:, 1:], x0[:, 1:])
    torch.testing.assert_close(est[:, 0], prev[:, 0])  # slot 0 reached level 0: it is the clean action


def test_prefix_weights_follow_rtc():
    w = prefix_weights(16, 3, 8)
    assert w[:3].tolist() == [1.0, 1.0, 1.0]
    assert (w[8:] == 0).all() and (torch.diff(w) <= 1e-12).all() and (w[3:8] > 0).all() and (w[3:8] < 1).all()
    assert prefix_weights(16, 16, 16).tolist() == [1.0] * 16
    with pytest.raises(ValueError, match="delay"):
        prefix_weights(16, 17, 8)


def test_match_prefix_gradcheck_float64_and_zero_on_the_prefix():
    prefix = torch.randn(2, 6, 3, dtype=torch.float64)
    w = prefix_weights(6, 2, 3).to(torch.float64)
    term = MatchPrefix(prefix, w, scale=0.1)
    assert torch.allclose(term(prefix), torch.zeros(2, dtype=torch.float64))
    x = torch.randn(2, 6, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(term, (x,))
    with pytest.raises(ValueError, match="weights"):
        MatchPrefix(prefix, torch.ones(5))
    (g,) = torch.autograd.grad(term(x).sum(), x)
    assert (g[:, 3:] == 0).all()  # zero weight: the plan is free there


def test_rtc_chunker_sets_the_committed_prefix_and_its_availability():
    p = _policy()
    prefix = MatchPrefix(torch.zeros(2, 8, 2), torch.zeros(8))
    guide = WorkspaceBox([-0.4, -0.4], [0.4, 0.4]) + prefix
    s = DiffusionPolicySampler(p, guide=guide, seed=0, action_horizon=4)
    ch = Chunker(s, "rtc", prefix)
    c = LatencyController(ch, LO, HI, 0.01, latency=2)
    obs = _obs_seq(12)
    c.reset(obs[0])
    for o in obs[:5]:
        c.step(o)  # the call at tick 4 saw the first plan's ticks 4..7 committed, nothing after
    assert prefix.weights.shape == (2, 8)
    assert (prefix.weights[:, :2] == 1).all() and (prefix.weights[:, 4:] == 0).all()
    np.testing.assert_allclose(prefix.prefix[:, :4].numpy(), c.schedule.window(4, 4), atol=1e-6)


def test_chunker_validates_its_sampler_and_mode():
    p = _policy()
    with pytest.raises(ValueError, match="mode"):
        Chunker(QueueSampler(p), "chunk")
    with pytest.raises(ValueError, match="prefix_term"):
        Chunker(DiffusionPolicySampler(p), "rtc")
    with pytest.raises(ValueError, match="latency"):
        LatencyController(Chunker(QueueSampler(p), "queue"), LO, HI, 0.01, latency=-1)


class _Robot:
    def __init__(self, fail_at=None):
        self.t, self.sent, self.fail_at = 0, [], fail_at

    def obs(self):
        self.t += 1
        return np.full(4, 0.01 * self.t)

    def send(self, a):
        if self.fail_at is not None and len(self.sent) == self.fail_at:
            raise OSError("link down")
        self.sent.append(np.array(a))


def test_async_loop_with_a_slow_guide_holds_rate_and_counts_late_plans():
    p = _policy()

    def slow_guide(traj):  # ~3 periods per call: late for an expected delay of 1
        time.sleep(0.03)
        return traj.sum(dim=(1, 2)) * 0.0

    robot = _Robot()
    s = QueueSampler(p, guide=slow_guide, seed=0)
    loop = AsyncControlLoop(Chunker(s, "queue"), robot.obs, robot.send, LO, HI, period=0.01, delay=1)
    st = loop.run(40)
    sent = np.stack(robot.sent)
    assert st.ticks == 40 == len(sent) and st.invalid == 0
    assert np.isfinite(sent).all() and (sent >= LO).all() and (sent <= HI).all()
    assert st.late_plans >= 3 and st.holds >= 10 and st.calls >= 5
    assert st.summary()["jitter_ms_p99"] < 50


def test_async_loop_hold_policy_discards_late_plans():
    p = _policy()

    def slow_guide(traj):
        time.sleep(0.025)
        return traj.sum(dim=(1, 2)) * 0.0

    robot = _Robot()
    loop = AsyncControlLoop(Chunker(QueueSampler(p, guide=slow_guide, seed=0), "queue"), robot.obs, robot.send,
                            LO, HI, period=0.01, delay=1, overrun="hold")
    st = loop.run(30)
    assert st.late_plans >= 2 and st.invalid == 0
    sent = np.stack(robot.sent)
    assert np.isfinite(sent).all()


def test_async_loop_propagates_a_worker_exception_after_holding():
    p = _policy()
    calls = {"n": 0}

    def failing_guide(traj):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt  # not caught by the guidance fallback: the worker dies
        return traj.sum(dim=(1, 2)) * 0.0

    robot = _Robot()
    loop = AsyncControlLoop(Chunker(QueueSampler(p, guide=failing_guide, seed=0), "queue"), robot.obs, robot.send,
                            LO, HI, period=0.005, delay=1)
    with pytest.raises(RuntimeError, match="control loop stopped"):
        loop.run(200)
    sent = np.stack(robot.sent)
    assert len(sent) < 200 and np.isfinite(sent).all()
    np.testing.assert_allclose(sent[-1], sent[-2])  # the held action was sent once more


def test_async_loop_propagates_a_send_error_and_validates():
    p = _policy()
    robot = _Robot(fail_at=5)
    loop = AsyncControlLoop(Chunker(QueueSampler(p, seed=0), "queue"), robot.obs, robot.send, LO, HI, period=0.002,
                            delay=0)
    with pytest.raises(RuntimeError, match="OSError"):
        loop.run(20)
    with pytest.raises(ValueError, match="overrun"):
        AsyncControlLoop(Chunker(QueueSampler(p), "queue"), robot.obs, robot.send, LO, HI, 0.01, overrun="skip")


def test_reaction_steps_counts_from_margin_entry_to_deviation():
    cmds = [np.array([0.01 * t, 0.0, 0.0]) for t in range(20)]
    for t in range(13, 20):
        cmds[t] = cmds[t] + np.array([0.0, 0.01 * (t - 12), 0.0])  # swerves from step 13 on
    clear = [1.0] * 10 + [0.01] * 10  # a sphere within the margin from step 10
    assert reaction_steps(cmds, clear, 0.05, 0.005) == 3.0
    assert math.isnan(reaction_steps(cmds, [1.0] * 20, 0.05, 0.005))


def test_evaluation_runs_every_method_under_a_latency():
    from toy_point import PointTask  # noqa: F401 - registers point-reach

    from radp_bench.evaluate import EvalConfig, RunConfig, run_episodes, summarize

    policy = tiny_policy(obs_dim=4, action_dim=2, action_low=(-1.5, -1.5), action_high=(1.5, 1.5))
    for method in ("radp-unguided", "dp", "guided-dp-rtc"):
        rs = run_episodes(method, policy, [0, 1], run=RunConfig(batch=2, latency=2, reference=False),
                          task="point-reach")
        s = summarize(rs)
        assert s["error_failures"] == 0.0 and s["delay_steps_mean"] == 2.0, (method, [r.failure for r in rs])
    with pytest.raises(ValueError, match="latency"):
        RunConfig(latency=-1)
    with pytest.raises(ValueError, match="guided-dp-rtc needs a latency"):
        run_episodes("guided-dp-rtc", policy, [0], run=RunConfig(batch=1), task="point-reach")
    with pytest.raises(ValueError, match="latency"):
        RunConfig(latency="fast")
    assert EvalConfig(run=RunConfig(latency="measured"), methods=("expert",)).run.latency == "measured"
    with pytest.raises(ValueError, match="guided-dp-rtc needs --run.latency"):
        EvalConfig(methods=("guided-dp-rtc",))


def test_stride_scales_the_guidance_step_per_executed_action():
    from radp_guide import GuidanceStepConfig

    p = _policy()
    s = QueueSampler(p, guide=WorkspaceBox([-0.4, -0.4], [0.4, 0.4]), step=GuidanceStepConfig(eta=0.5, max_norm=1.0))
    ch = Chunker(s, "queue")
    obs = _obs_seq(1)[0]
    for d, factor in ((4, 4), (2, 2), (0, 1)):  # never compounding over resets
        ch.reset(obs, d)
        assert s.guidance.step_config.eta == 0.5 * factor and s.guidance.step_config.max_norm == 1.0 * factor


def test_evade_steps_counts_until_the_command_points_away():
    from radp_bench.rollout import evade_steps

    # (tcp, command) distances to the sphere surface: the tcp enters the 5 cm margin at step 2, the command
    # stays closer than the tcp for two more steps and points away from step 5 on
    pairs = [(0.2, 0.19), (0.1, 0.09), (0.04, 0.03), (0.03, 0.025), (0.02, 0.021), (0.02, 0.04)]
    assert evade_steps(pairs, 0.05) == 3.0
    assert math.isnan(evade_steps([(0.2, 0.1)], 0.05)) and math.isnan(evade_steps([], 0.05))


def test_async_loop_on_a_fake_clock_ticks_exactly_on_its_grid():
    clock = FakeClock()

    def sleep(dt):
        clock.t += dt

    p = _policy()
    robot = _Robot()
    loop = AsyncControlLoop(Chunker(QueueSampler(p, seed=0), "queue"), robot.obs, robot.send, LO, HI, period=0.01,
                            delay=0, clock=clock, sleep=sleep)
    st = loop.run(25)
    assert st.ticks == 25 and st.calls == 24 and st.late_plans == 0 and st.holds == 0  # tick 0 is reset's plan
    assert max(abs(j) for j in st.jitter_s) < 1e-12 and st.overruns == 0
    assert abs(clock.t - 0.24) < 1e-9  # the last tick starts at 24 periods, nothing slept beyond the grid


class _Guard:
    """Records (tick obs, action) and pulls every action halfway to 0; optionally misbehaves at given calls."""

    def __init__(self, bad_at=(), bad=None):
        self.seen, self.resets, self.bad_at, self.bad = [], 0, set(bad_at), bad

    def reset(self):
        self.resets += 1

    def __call__(self, action, obs):
        self.seen.append((obs.copy(), action.copy()))
        if len(self.seen) - 1 in self.bad_at:
            if self.bad == "raise":
                raise RuntimeError("guard down")
            return np.full_like(action, self.bad)
        return 0.5 * action


@pytest.mark.parametrize("mode,k", [("queue", 2), ("chunk", 3)])
def test_the_guard_filters_every_tick_with_that_ticks_observation(mode, k):
    """The guard sits in the control loop: every executed action, with the observation of its own tick, whatever
    the delay (a chunk computed k ticks ago is filtered with today's state); a guard that raises, or returns NaN or
    an action outside the bounds, is bypassed for that tick and counted."""
    p = _policy()
    seq = _obs_seq(12)
    for bad in ("raise", np.nan, 7.0):
        sampler = QueueSampler(p, seed=0) if mode == "queue" else DiffusionPolicySampler(p, seed=0)
        plain = LatencyController(Chunker(sampler, mode), LO, HI, 0.0125, latency=k)
        sampler2 = QueueSampler(p, seed=0) if mode == "queue" else DiffusionPolicySampler(p, seed=0)
        guard = _Guard(bad_at=(4,), bad=bad)
        ctl = LatencyController(Chunker(sampler2, mode), LO, HI, 0.0125, latency=k, guard=guard)
        plain.reset(seq[0])
        ctl.reset(seq[0])
        assert guard.resets == 1
        for t in range(12):
            a0, a = plain.step(seq[t]), ctl.step(seq[t])
            obs_t, asked = guard.seen[t]
            assert np.array_equal(obs_t, seq[t])  # this tick's observation
            assert np.allclose(a, asked if t == 4 else 0.5 * asked)
            if t < 8:  # the committed actions are the unguarded controller's (later, holds repeat what executed)
                assert np.allclose(asked, a0)
        assert ctl.guard_failures == 1
    with pytest.raises(ValueError, match="guard must be"):
        LatencyController(Chunker(QueueSampler(p), "queue"), LO, HI, 0.0125, guard=3)


def test_async_loop_guards_every_sent_command_on_the_control_thread():
    p = _policy()
    robot, guard = _Robot(), _Guard(bad_at=(3,), bad="raise")
    loop = AsyncControlLoop(Chunker(QueueSampler(p, seed=0), "queue"), robot.obs, robot.send, LO, HI, period=0.01,
                            delay=1, guard=guard)
    st = loop.run(30)
    sent = np.stack(robot.sent)
    assert st.ticks == 30 == len(guard.seen) and st.guard_failures == 1 and st.invalid == 0
    assert np.allclose(sent[[t for t in range(30) if t != 3]], 0.5 * np.stack([a for _, a in guard.seen])[
        [t for t in range(30) if t != 3], 0])
    assert np.allclose(sent[3], guard.seen[3][1][0])  # the bypassed tick: the unguarded command
    assert all(o[0, 0] == pytest.approx(0.01 * (t + 2)) for t, (o, _) in enumerate(guard.seen))  # its own tick
    assert len(st.guard_s) == 30 and "guard_ms_p99" in st.summary()


def test_the_safety_filter_runs_in_the_loop_under_latency_and_in_the_sampler_without():
    from radp_bench.guides import GuideSpec
    from radp_bench.methods import MethodConfig, RunConfig, run_episodes
    from radp_guide import AvoidConfig, ShieldConfig

    spec = GuideSpec(avoid=AvoidConfig(sight=None, shield=ShieldConfig(margin=0.3, gamma=0.05)), level_weight="none")
    policy = tiny_policy(obs_dim=6, action_dim=3)
    for latency in (None, 2):
        rs = run_episodes("radp", policy, [0, 1], "static", MethodConfig(guide=spec),
                          RunConfig(batch=2, latency=latency, reference=False))
        assert all(not r.failure.startswith("error") for r in rs), [r.failure for r in rs]
        assert sum(r.shield_steps for r in rs) > 0  # counted where it acts, at the ticks it changed


def test_measured_latency_is_a_batch_1_call_and_sets_every_batch_delay():
    """radp eval's "measured" latency times one environment's calls (guide update included), not the batch's."""
    from toy_point import PointTask  # noqa: F401 - registers point-reach

    from radp_bench.methods import Method, MethodConfig, RunConfig, measure_latency, run_episodes
    from radp_bench.task import get_task

    policy = tiny_policy(obs_dim=4, action_dim=2, action_low=(-1.5, -1.5), action_high=(1.5, 1.5))
    task = get_task("point-reach")
    ms, d = measure_latency(task, Method.RADP_UNGUIDED, policy, 0, "none", MethodConfig(), RunConfig())
    dt = task.make_env().dt
    assert 0 < ms < 1e3 and d == math.ceil(ms / (1e3 * dt) - 1e-9)
    rs = run_episodes("radp-unguided", policy, [0, 1, 2], run=RunConfig(batch=3, latency="measured", reference=False),
                      task="point-reach")
    assert all(math.isfinite(r.call_ms) and r.call_ms > 0 for r in rs)
    assert all(r.delay_steps_mean == math.ceil(r.call_ms / (1e3 * dt) - 1e-9) for r in rs)


def test_a_predicting_queue_conditions_on_the_state_its_plan_will_act_in():
    """predict_obs: a call at tick t rolls the history through the actions committed for t .. t + d - 1 and plans
    for tick t + d: its plan starts there, with the queue's clean slots (offset 0), not its noisy slots d.."""
    p = _policy()
    seen = []

    def predict(obs, action):  # a position-target robot: the first two entries reach the command
        seen.append((obs.copy(), action.copy()))
        out = obs.copy()
        out[:, :2] = action
        return out

    k, seq = 2, _obs_seq(10)
    ch = Chunker(QueueSampler(p, seed=0), "queue", predict_obs=predict)
    ctl = LatencyController(ch, LO, HI, 0.0125, latency=k)
    ctl.reset(seq[0])
    assert ch._offset == 0 and ch.interval() == 2
    plans = []
    call = ch.call

    def spy(window, tick, schedule):
        committed = schedule.window(tick, k)
        before = len(seen)
        plan = call(window, tick, schedule)
        plans.append((tick, plan.start))
        assert len(seen) - before == k  # rolled through each committed action, in order
        assert np.allclose(np.stack([a for _, a in seen[before:]], 1), committed)
        return plan

    ch.call = spy
    for t in range(10):
        a = ctl.step(seq[t])
        assert np.isfinite(a).all()
    assert plans and all(start == tick + k for tick, start in plans)
    assert ctl.schedule.holds.sum() == 0  # the plans tile the ticks
    with pytest.raises(ValueError, match="predict_obs"):
        Chunker(DiffusionPolicySampler(p), "chunk", predict_obs=predict)
    window = np.repeat(seq[0][:, None], 2, axis=1)
    assert ch.predicted(window, 0, ctl.schedule).shape == window.shape


def test_reach_predicts_the_tcp_at_its_target_and_the_guide_leads_the_spheres():
    from radp_bench.guides import GuideSpec, SceneGuide
    from radp_bench.task import get_task
    from radp_guide import AvoidConfig, ShieldConfig

    task = get_task("reach-v3")
    obs = np.array([[0.0, 0.6, 0.2, 0.1, 0.8, 0.2]])
    assert np.allclose(task.predict_obs(obs, np.array([[0.01, 0.61, 0.2]])), [[0.01, 0.61, 0.2, 0.1, 0.8, 0.2]])
    env = task.make_env("dynamic")
    o, _ = env.reset(seed=3)
    spec = GuideSpec(avoid=AvoidConfig(sight=None, shield=ShieldConfig()), level_weight="none")
    g = SceneGuide(spec, task, [env.scene()], env.dt, env.max_speed)
    g.lead = 0.1
    g.update([env.scene()], o[None])
    sc = env.scene()
    repel = g.term.leaves()[0]
    assert torch.allclose(repel.spheres.centers[0, 0], torch.tensor(sc.centers[0] + 0.1 * sc.velocities[0],
                                                                      dtype=torch.float32))
    assert torch.allclose(g.shield.spheres.centers[0, 0], torch.tensor(sc.centers[0], dtype=torch.float32))


def test_substeps_refine_every_slot_by_one_level_per_network_call():
    p = _policy(horizon=8)
    obs = torch.tensor(_obs_seq(1)[0], dtype=torch.float32)
    plain, sub = QueueSampler(p, seed=3), QueueSampler(p, seed=3, substeps=True)
    for s in (plain, sub):
        s.reset(obs, stride=1)
    assert torch.equal(plain.step(obs), sub.step(obs))  # stride 1: nothing to split
    for s in (plain, sub):
        s.reset(obs, stride=4)
    calls = sub.denoiser.stats.network_calls
    a = sub.step_chunk(obs)
    assert sub.denoiser.stats.network_calls - calls == 4  # four one-level steps
    assert a.shape == (2, 4, 2) and torch.isfinite(a).all()
    assert [lv[0, 0].item() for lv, *_ in sub._substeps] == [4 * p.K // 8 - i * p.K // 8 for i in range(4)]
    assert not torch.allclose(a, plain.step_chunk(obs))
    with pytest.raises(ValueError, match="offset 0"):
        sub.step_chunk(obs, offset=1)
    with pytest.raises(ValueError, match="substeps"):
        Chunker(QueueSampler(p), "queue", substeps=True)


def test_the_loop_slew_limit_acts_on_what_was_executed():
    from radp_bench.guides import ShieldGuard
    from radp_bench.task import get_task
    from radp_guide import SafetyFilter, Spheres

    task = get_task("reach-v3")
    far = Spheres(torch.tensor([[[5.0, 5.0, 5.0]]]), torch.tensor([[0.05]]), dt=0.0125)  # nothing to filter
    guard = ShieldGuard(SafetyFilter(far, current=torch.zeros(1, 3)), task, max_change=0.02)
    obs = np.zeros((1, 6))
    a0 = guard(np.array([[0.0, 0.6, 0.2]]), obs)
    a1 = guard(np.array([[0.05, 0.6, 0.2]]), obs)  # 5 cm away from the executed one: cut to 2 cm
    assert np.allclose(a0, [[0.0, 0.6, 0.2]]) and np.allclose(a1, [[0.02, 0.6, 0.2]], atol=1e-6)
    guard.reset()
    assert np.allclose(guard(np.array([[0.05, 0.6, 0.2]]), obs), [[0.05, 0.6, 0.2]], atol=1e-6)  # a new episode


@pytest.mark.parametrize("latency", [0, 1, "measured"])
def test_min_delay_holds_a_faster_plan_and_equals_a_run_at_that_delay(latency):
    """A policy back in fewer than min_delay periods gives exactly the episode of a fixed delay of min_delay: the
    same calls, the same plans taking over at the same ticks, the same actions (the chunker plans for the floor)."""
    p, period = _policy(), 0.0125

    def run(lat, floor):
        clock = FakeClock()
        ch = SlowChunker(QueueSampler(p, seed=0), "queue", clock=clock, k=0,
                         period=period, predict_obs=lambda o, a: o)
        c = LatencyController(ch, LO, HI, period, latency=lat, clock=clock, min_delay=floor)
        obs = _obs_seq(40)
        c.reset(obs[0])
        ch.calls.clear()
        acts = np.stack([c.step(o) for o in obs])
        return acts, list(ch.calls), c.delays

    a_floor, calls_floor, delays = run(latency, 2)
    a_fixed, calls_fixed, _ = run(2, 0)
    assert set(delays) == {2} and calls_floor == calls_fixed
    if latency != "measured":  # (a measured run's timed trial call at reset draws noise of its own)
        np.testing.assert_array_equal(a_floor, a_fixed)
    a_none, calls_none, _ = run(latency, 0)
    assert calls_none != calls_fixed and not np.array_equal(a_none, a_fixed)  # without the floor: another episode
    with pytest.raises(ValueError, match="min_delay"):
        LatencyController(Chunker(QueueSampler(p, seed=0), "queue"), LO, HI, period, min_delay=-1)
