"""Real time: policies whose calls take control periods, what executes meanwhile, and the asynchronous loop.

A robot does not wait for its policy. A call that starts at control tick t on the observation of tick t and
takes d periods returns at tick t + d; the ticks t .. t + d - 1 execute what was committed before. This module
is that protocol, shared by the simulated evaluation (:class:`LatencyController`, a fixed or measured d, the world
stepped by the rollout loop) and deployment (:class:`AsyncControlLoop`, a control thread and a wall clock): both
drive the same :class:`Chunker` (how a sampler turns one call into a :class:`Plan`) and the same
:class:`ActionSchedule` (what executes at each tick).

The methods (:class:`Chunker` ``mode``):

- ``"queue"`` (RA-DP): the queue sampler with stride ``s = max(d, 1)`` (:class:`~radp_core.queue.QueueSampler`):
  a call at tick t denoises one step of ``s tau`` and returns s clean actions for ticks ``t + d .. t + d + s - 1``;
  the next call starts at ``t + s``, so during a call the previous call's actions execute. d = 0 is the paper's
  sampler, one action per tick. With stride s every action is refined by H / s guided calls instead of H, so the
  guidance step's ``eta`` and ``max_norm`` are multiplied by s (the same guidance per executed action).
- ``"chunk"`` (DP / Guided-DP, naive asynchronous): a call at tick t plans H actions for ticks ``t .. t + H - 1``;
  the first d are in the past when it returns and are dropped; the next call starts at ``t + max(Ha, d)``.
- ``"rtc"`` (real-time chunking, Black et al. 2025): as ``"chunk"``, but the plan is guided to match the previous
  plan where it overlaps: a :class:`radp_guide.targets.MatchPrefix` term, weighted by
  :func:`radp_guide.targets.prefix_weights` (1 on the d actions that execute during the call, decaying over the
  rest of the overlap, 0 where nothing was committed), added to the sampler's guide.

When no committed action exists for a tick (a call overran, or d >= H for a chunked method) the schedule holds
the last executed action (for position targets: stand still). Every executed action is finite and inside the
action bounds: a plan with a non-finite entry is rejected for that environment (counted) and the old plan kept.

A **guard** (e.g. a safety filter) belongs in the control loop, not in the policy call: both controllers take
``guard(action (B, D), obs (B, Do)) -> action (B, D)`` and apply it at every control tick to the action about to
execute, with that tick's measurement, whatever the policy's latency (:func:`guarded`: a guard that raises or
returns a non-finite or out-of-bounds action is bypassed for that tick and counted). A guard with a ``reset()``
is reset with each episode.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from concurrent.futures import wait as wait_for
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import torch

from radp_guide.targets import MatchPrefix, prefix_weights

__all__ = ["Plan", "ActionSchedule", "Chunker", "ChunkMode", "CHUNK_MODES", "LatencyController", "delay_steps",
           "AsyncControlLoop", "LoopStats", "OverrunPolicy", "Guard", "guarded"]

#: a per-tick guard of the executed action: ``guard(action (B, D), obs (B, Do)) -> (B, D)``, environment units
Guard = Callable[[np.ndarray, np.ndarray], np.ndarray]


def guarded(guard: Guard | None, action: np.ndarray, obs: np.ndarray, low: np.ndarray,
            high: np.ndarray) -> tuple[np.ndarray, bool]:
    """``(guard(action, obs), True)``, or ``(action, False)`` when there is no guard or it raised or returned
    anything but a finite (B, D) action inside ``[low, high]`` (the unguarded action is then executed: it is
    itself finite and inside the bounds)."""
    if guard is None:
        return action, True
    try:
        out = np.asarray(guard(action, obs), dtype=np.float64)
    except Exception:  # noqa: BLE001 - a failing guard must not stop the robot mid-episode; counted by the caller
        return action, False
    if out.shape != action.shape or not (np.isfinite(out).all() and (out >= low).all() and (out <= high).all()):
        return action, False
    return out, True


def _reset_guard(guard) -> None:
    reset = getattr(guard, "reset", None)
    if callable(reset):
        reset()

ChunkMode = Literal["queue", "chunk", "rtc"]
CHUNK_MODES = ("queue", "chunk", "rtc")
OverrunPolicy = Literal["continue", "hold"]


def delay_steps(seconds: float, period: float) -> int:
    """Control periods a call of ``seconds`` occupies: ``ceil(seconds / period)`` (0 for an instant call).

    A float tolerance of 1e-9 s keeps a call of exactly k periods at k."""
    if not (math.isfinite(seconds) and seconds >= 0):
        raise ValueError(f"seconds must be a finite duration >= 0 s, got {seconds}")
    if not (math.isfinite(period) and period > 0):
        raise ValueError(f"period must be a finite control period > 0 s, got {period}")
    return max(0, math.ceil(seconds / period - 1e-9))


@dataclass(frozen=True)
class Plan:
    """Actions for consecutive control ticks: ``actions[:, i]`` executes at tick ``start + i``.

    Attributes:
        start: absolute control tick of the first action; actions: (B, L, D) environment units.
    """

    start: int
    actions: np.ndarray

    def __post_init__(self) -> None:
        a = np.asarray(self.actions, dtype=np.float64)
        if a.ndim != 3 or a.shape[1] < 1:
            raise ValueError(f"a plan's actions must be (B, L >= 1, D) environment units, got {a.shape}")
        object.__setattr__(self, "actions", a)


class ActionSchedule:
    """The actions committed for B environments by absolute control tick, and what executes at each tick.

    Args:
        low, high: (D,) action bounds, environment units; every executed action is clamped into them.

    Attributes:
        holds: (B,) ticks per environment that had no committed action (the last executed one was held);
        rejected: (B,) plans rejected for a non-finite entry; last: (B, D) the last executed actions.
    """

    def __init__(self, low, high):
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        if self.low.shape != self.high.shape or not (self.low <= self.high).all():
            raise ValueError(f"low and high must be (D,) action bounds with low <= high, got {self.low}, {self.high}")
        self.start = 0
        self.actions: np.ndarray | None = None  # (B, L, D), NaN where nothing is committed
        self.last: np.ndarray | None = None
        self.holds = np.zeros(0, dtype=np.int64)
        self.rejected = np.zeros(0, dtype=np.int64)

    def reset(self, plan: Plan, last: np.ndarray) -> None:
        """A new episode: ``plan`` committed, ``last`` (B, D) the action held when nothing is committed."""
        last = np.clip(np.asarray(last, dtype=np.float64), self.low, self.high)
        if not np.isfinite(last).all():
            raise ValueError("last: the initial hold action (B, D) must be finite (environment units)")
        self.last = last
        self.holds = np.zeros(len(last), dtype=np.int64)
        self.rejected = np.zeros(len(last), dtype=np.int64)
        self.actions, self.start = None, plan.start
        self.commit(plan, plan.start)

    def commit(self, plan: Plan, now: int) -> None:
        """Commit ``plan`` at tick ``now``: its actions replace the committed ones from ``plan.start`` on; those
        before ``plan.start`` stay; ticks before ``now`` are forgotten. An environment whose plan has a non-finite
        entry keeps its old actions (counted in ``rejected``)."""
        if self.last is None:
            raise RuntimeError("call reset(plan, last) before commit(plan, now)")
        a = plan.actions
        if a.shape[0] != len(self.last) or a.shape[2] != self.low.size:
            raise ValueError(f"plan actions must be (B={len(self.last)}, L, D={self.low.size}), got {a.shape}")
        ok = np.isfinite(a).all(axis=(1, 2))
        self.rejected += ~ok
        end = plan.start + a.shape[1]
        if self.actions is not None:
            end = max(end, self.start + self.actions.shape[1])
        begin = min(now, plan.start)
        merged = self.window(begin, end - begin)
        new = np.clip(a, self.low, self.high)
        i = plan.start - begin
        merged[ok, i : i + a.shape[1]] = new[ok]
        keep = max(now - begin, 0)
        self.actions, self.start = merged[:, keep:], begin + keep

    def window(self, start: int, length: int) -> np.ndarray:
        """The committed actions for ticks ``start .. start + length - 1``: (B, length, D), NaN where none."""
        out = np.full((len(self.last), max(length, 0), self.low.size), np.nan)
        if self.actions is not None:
            lo, hi = max(start, self.start), min(start + length, self.start + self.actions.shape[1])
            if lo < hi:
                out[:, lo - start : hi - start] = self.actions[:, lo - self.start : hi - self.start]
        return out

    def action(self, tick: int) -> np.ndarray:
        """The action (B, D) executed at ``tick``: the committed one, else the last executed (counted)."""
        a = self.window(tick, 1)[:, 0]
        missing = np.isnan(a).any(axis=1)
        self.holds += missing
        a = np.where(missing[:, None], self.last, a)
        self.last = a
        return a.copy()


class Chunker:
    """How one policy call becomes a :class:`Plan` under a delay of d control periods (module docstring).

    Args:
        sampler: a :class:`~radp_core.queue.QueueSampler` (mode ``"queue"``) or
            :class:`~radp_core.baselines.DiffusionPolicySampler` (``"chunk"``, ``"rtc"``).
        mode: ``"queue"``, ``"chunk"`` or ``"rtc"``.
        prefix_term: mode ``"rtc"``: the :class:`~radp_guide.targets.MatchPrefix` term inside the sampler's guide
            (its slots are set before every call).
        prepare: optional ``prepare(window, tick)`` run at the start of every call, on the thread that makes it
            (e.g. refresh the guide's obstacle slots from the latest scene snapshot in :class:`AsyncControlLoop`).
        predict_obs: mode ``"queue"`` only, optional ``predict_obs(obs (B, Do), action (B, D)) -> (B, Do)``: the
            observation one tick after executing ``action`` from ``obs`` (e.g. a position-target robot: the tcp
            reaches its target). With it, a call at tick t conditions on the history predicted for tick t + d from
            the d actions committed for ticks t .. t + d - 1, and its clean slots execute from tick t + d on (the
            plan is made for the state it will act in), instead of conditioning on tick t and executing the
            queue's still noisy slots d .. d + s - 1.
        substeps: mode ``"queue"`` with ``predict_obs``: every call refines by ``s`` one-level steps
            (:class:`~radp_core.queue.QueueSampler`'s ``substeps``), so the guidance step is not scaled by the stride.
    """

    def __init__(self, sampler, mode: ChunkMode, prefix_term: MatchPrefix | None = None,
                 prepare: Callable[[np.ndarray, int], None] | None = None,
                 predict_obs: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None, substeps: bool = False):
        if mode not in CHUNK_MODES:
            raise ValueError(f"mode must be one of {CHUNK_MODES}, got {mode!r}")
        if mode == "rtc" and not isinstance(prefix_term, MatchPrefix):
            raise ValueError("mode 'rtc' needs prefix_term, the MatchPrefix term inside the sampler's guide")
        is_queue = hasattr(sampler, "step_chunk")
        if (mode == "queue") != is_queue:
            raise ValueError(f"mode {mode!r} does not fit a {type(sampler).__name__}")
        if predict_obs is not None and (mode != "queue" or not callable(predict_obs)):
            raise ValueError("predict_obs is a callable (obs (B, Do), action (B, D)) -> (B, Do) for mode 'queue'")
        if substeps and predict_obs is None:
            raise ValueError("substeps execute the queue's clean slots: they need predict_obs (mode 'queue')")
        self.sampler, self.mode, self.prefix_term, self.prepare = sampler, mode, prefix_term, prepare
        self.predict_obs, self.substeps = predict_obs, bool(substeps)
        self.H = sampler.H - getattr(sampler, "offset", 0)  # actions a plan holds from its tick on
        self.delay = 0
        self._base_step = None  # the sampler's own guidance step, scaled by the stride at each reset
        self._stride = self._offset = 0  # queue mode: set by reset from the expected delay

    def stride(self, delay: int) -> int:
        """Queue mode: actions per call for an expected delay (the smallest divisor of H >= max(delay, 1))."""
        return next(s for s in range(max(delay, 1), self.H + 1) if self.H % s == 0) if delay < self.H else self.H

    def first_call(self) -> int:
        """The tick of an episode's first call after :meth:`reset`'s plan (its plan follows that one's end)."""
        return self._stride - min(self.delay, self._stride) if self.mode == "queue" else self.interval()

    def interval(self) -> int:
        """Ticks from one call's start to the next one's (for the expected delay set at :meth:`reset`)."""
        if self.mode == "queue":
            return self._stride
        return max(self.sampler.action_horizon, self.delay)

    def observe(self, obs: np.ndarray) -> np.ndarray:
        """Record the observation (B, Do) of a tick (every tick, calls or not); returns the history window
        (B, N, Do) a call started now conditions on (a new array: a worker may keep it)."""
        o = np.asarray(obs, dtype=np.float64)
        if o.ndim != 2 or o.shape[1] != self.window.shape[2] or o.shape[0] != self.window.shape[0]:
            raise ValueError(f"obs must be (B={self.window.shape[0]}, Do={self.window.shape[2]}) environment units, "
                             f"got {o.shape}")
        self.window = np.concatenate([self.window[:, 1:], o[:, None]], axis=1)
        return self.window

    def reset(self, obs: np.ndarray, delay: int) -> Plan:
        """Start an episode on obs (B, Do) with an expected delay of ``delay`` periods per call; returns the first
        plan (the world waits for it: tick 0 is the first executed one), made on obs."""
        if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 0:
            raise ValueError(f"delay must be an int >= 0 (control periods per call), got {delay!r}")
        self.delay = int(delay)
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2:
            raise ValueError(f"obs must be (B, Do) environment units, got {obs.shape}")
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        self.window = np.repeat(obs[:, None], self.sampler.history.N, axis=1)
        if self.mode == "queue":
            self._stride = self.stride(self.delay)
            # the plan's first executed slot: d (conditioned on tick t), or 0 (conditioned on the predicted t + d)
            self._offset = 0 if self.predict_obs is not None else min(self.delay, self.H - 1)
            self.sampler.substeps = self.substeps
            self.sampler.reset(obs_t, stride=self._stride)
            g = self.sampler.guidance
            if g is not None and self.substeps:  # s steps per call: each action keeps H guided steps
                g.step_config = self._base_step = self._base_step or g.step_config
            elif g is not None:  # the same guidance per executed action: s times the step for 1/s of the calls
                base = self._base_step = self._base_step or g.step_config
                g.step_config = replace(base, eta=base.eta * self._stride, max_norm=base.max_norm * self._stride)
            # ticks 0 .. s - 1 (the world waits for them once, as for a chunked method's first plan); the first
            # call then starts at tick s - d (first_call) so that its plan begins at tick s
        else:
            self.sampler.reset(obs_t)
        return Plan(0, self._run(self.window, 0, None))

    def call(self, window: np.ndarray, tick: int, schedule: ActionSchedule) -> Plan:
        """One policy call on the history ``window`` (B, N, Do) of ``tick`` (from :meth:`observe`): its plan."""
        if self.prepare is not None:
            self.prepare(window, tick)
        if self.mode == "queue" and self.predict_obs is not None:
            return Plan(tick + self.delay, self._run(self.predicted(window, tick, schedule), tick, schedule))
        start = tick + self._offset if self.mode == "queue" else tick
        return Plan(start, self._run(window, tick, schedule))

    def predicted(self, window: np.ndarray, tick: int, schedule: ActionSchedule) -> np.ndarray:
        """The history window (B, N, Do) predicted for tick ``tick + d``: the frames after ``tick`` rolled forward
        through the actions committed for ticks ``tick .. tick + d - 1`` (the held action where none is)."""
        d = self.delay
        if d == 0:
            return window
        committed = schedule.window(tick, d)  # (B, d, D), NaN where nothing is committed
        hold = schedule.last
        frames = [window[:, i] for i in range(window.shape[1])]
        obs = window[:, -1]
        for i in range(d):
            a = committed[:, i]
            a = np.where(np.isnan(a).any(axis=1, keepdims=True), hold, a)
            hold = a
            obs = np.asarray(self.predict_obs(obs, a), dtype=np.float64)
            frames = [*frames[1:], obs]
        return np.stack(frames, axis=1)

    def _run(self, window: np.ndarray, tick: int, schedule: ActionSchedule | None) -> np.ndarray:
        n = getattr(self.sampler, "candidates", 1)
        self.sampler.history.set(torch.as_tensor(np.repeat(window, n, axis=0) if n > 1 else window,
                                                 dtype=torch.float32))
        if self.mode == "queue":  # the first plan (tick 0, schedule None) starts at its observation's tick
            return self.sampler.step_chunk(None, offset=0 if schedule is None else self._offset).numpy()
        if self.mode == "rtc":
            B, D = window.shape[0], self.sampler.D
            if schedule is None:  # the first plan: nothing committed
                prefix, avail = np.zeros((B, self.H, D)), np.zeros((B, self.H))
            else:
                prefix = schedule.window(tick, self.H)
                avail = (~np.isnan(prefix).any(axis=2)).astype(np.float64)
                prefix = np.nan_to_num(prefix)
            w = prefix_weights(self.H, min(self.delay, self.H), min(self.interval(), self.H)).numpy()[None] * avail
            self.prefix_term.update(prefix=torch.as_tensor(prefix, dtype=torch.float32),
                                    weights=torch.as_tensor(w, dtype=torch.float32))
        return self.sampler.plan_chunk(None).numpy()


class LatencyController:
    """A :class:`Chunker` as the rollout loop's per-tick controller, with simulated inference delay.

    ``step(obs)`` is called once per control tick. On the ticks where a call starts, the policy runs on that
    tick's observation; its plan is committed ``d`` ticks later (``d`` fixed, or ``delay_steps`` of the call's
    wall time measured with ``clock``), and the ticks in between execute what was committed before. The world
    never waits, except for the first plan of an episode.

    Args:
        chunker: the method; low, high: (D,) action bounds (environment units); period: control period, s.
        latency: ``int`` d >= 0 (fixed) or ``"measured"`` (each call's own d; the queue's stride, the queue's
            offset and the chunk interval use the delay of one timed call made at ``reset``, before the episode).
        clock: seconds, monotonic (default ``time.perf_counter``; a fake one in tests).
        guard: a :data:`Guard` applied at every tick to the action about to execute, with the tick's observation
            (e.g. the safety filter; module docstring).
        min_delay: int >= 0, control periods: a plan back sooner is held until ``min_delay`` periods after its
            call started, and the chunker plans for that delay (its queue's stride, and with ``predict_obs`` the
            state it predicts). What :class:`AsyncControlLoop`'s ``delay`` does on a robot. 0: off.

    Attributes:
        delays: d of every call (the first plan's excluded); new_plan: (B,) bool, whether the action returned by
            the latest ``step`` is the first one executed from a newly committed plan; schedule: the
            :class:`ActionSchedule`; guard_failures: ticks whose guard was bypassed (it raised or returned a bad
            action).
    """

    def __init__(self, chunker: Chunker, low, high, period: float, latency: int | str = 0,
                 clock: Callable[[], float] = time.perf_counter, guard: Guard | None = None, min_delay: int = 0):
        if latency != "measured" and (isinstance(latency, bool) or not isinstance(latency, int) or latency < 0):
            raise ValueError(f"latency must be an int >= 0 (control steps) or 'measured', got {latency!r}")
        if isinstance(min_delay, bool) or not isinstance(min_delay, int | np.integer) or min_delay < 0:
            raise ValueError(f"min_delay must be an int >= 0 (control periods), got {min_delay!r}")
        self.min_delay = int(min_delay)
        delay_steps(0.0, period)  # validates the period
        if guard is not None and not callable(guard):
            raise ValueError(f"guard must be None or a callable (action (B, D), obs (B, Do)) -> (B, D), got {guard!r}")
        self.chunker, self.period, self.latency, self.clock = chunker, float(period), latency, clock
        self.guard = guard
        self.guard_failures = 0
        self.schedule = ActionSchedule(low, high)
        self.delays: list[int] = []
        self.new_plan = np.zeros(0, dtype=bool)

    def reset(self, obs: np.ndarray) -> None:
        obs = np.asarray(obs, dtype=np.float64)
        d0 = max(0 if self.latency == "measured" else self.latency, self.min_delay)
        first = self.chunker.reset(obs, d0)
        if self.latency == "measured":  # one timed call sets the expected delay; the episode then starts over
            trial = ActionSchedule(self.schedule.low, self.schedule.high)
            trial.reset(first, first.actions[:, 0])
            t0 = self.clock()
            self.chunker.call(self.chunker.window, 0, trial)
            d0 = max(delay_steps(max(self.clock() - t0, 0.0), self.period), self.min_delay)
            first = self.chunker.reset(obs, d0)
        self.schedule.reset(first, first.actions[:, 0])
        _reset_guard(self.guard)
        self.tick = 0
        self.next_call = self.chunker.first_call()
        self.pending: tuple[int, Plan] | None = None
        self.delays = []
        self.new_plan = np.zeros(len(obs), dtype=bool)
        self._fresh = True

    def bad_observations(self, obs: np.ndarray) -> np.ndarray:
        """obs (B, Do) environment units -> (B,) bool: the rows a call would reject (NaN, inf, far outside the
        policy's training range; :meth:`ObservationHistory.bad`)."""
        return self.chunker.sampler.history.bad(obs).numpy()

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One control tick: obs (B, Do) of this tick -> the action (B, D) executed at it (environment units)."""
        t = self.tick
        fresh = self._fresh
        window = self.chunker.observe(obs) if t > 0 else self.chunker.window
        if self.pending is not None and self.pending[0] <= t:  # a call that started earlier returns now
            self.schedule.commit(self.pending[1], t)
            self.pending, fresh = None, True
        if self.pending is None and t >= self.next_call:
            t0 = self.clock()
            plan = self.chunker.call(window, t, self.schedule)
            d = self.latency if self.latency != "measured" else delay_steps(max(self.clock() - t0, 0.0), self.period)
            d = max(d, self.min_delay)
            self.delays.append(d)
            self.next_call = max(t + self.chunker.interval(), t + d)
            if d == 0:
                self.schedule.commit(plan, t)
                fresh = True
            else:
                self.pending = (t + d, plan)
        a, ok = guarded(self.guard, self.schedule.action(t), np.asarray(obs, dtype=np.float64), self.schedule.low,
                        self.schedule.high)
        self.guard_failures += int(not ok)
        self.schedule.last = a.copy()  # a hold repeats what was executed
        self.new_plan = np.full(len(a), fresh)
        self._fresh = False
        self.tick += 1
        return a


@dataclass
class LoopStats:
    """What :class:`AsyncControlLoop` measured.

    Attributes:
        ticks: control ticks run; overruns: ticks whose work (read, command, send) ended after the tick's deadline;
        late_plans: calls that returned after the tick their plan was due; holds: ticks with no committed action
        (the last action held); invalid: commands that were not finite or outside the bounds (always 0: checked
        before sending); calls: policy calls; jitter_s: per tick, actual start minus scheduled start (s);
        guard_failures: ticks whose guard was bypassed; guard_s: per tick, seconds the guard took;
        policy_errors: calls that raised; read_errors: ticks whose ``get_obs`` raised or returned a bad observation
        (wrong shape, NaN, inf); rejected_plans: plans (per environment) with a non-finite action, never committed.
    """

    ticks: int = 0
    overruns: int = 0
    late_plans: int = 0
    holds: int = 0
    invalid: int = 0
    calls: int = 0
    jitter_s: list[float] = field(default_factory=list)
    call_s: list[float] = field(default_factory=list)
    guard_failures: int = 0
    guard_s: list[float] = field(default_factory=list)
    policy_errors: int = 0
    read_errors: int = 0
    rejected_plans: int = 0

    def summary(self) -> dict:
        j = np.abs(np.asarray(self.jitter_s)) * 1e3 if self.jitter_s else np.zeros(1)
        c = np.asarray(self.call_s) * 1e3 if self.call_s else np.zeros(1)
        return {"ticks": self.ticks, "overruns": self.overruns, "late_plans": self.late_plans, "holds": self.holds,
                "invalid_commands": self.invalid, "calls": self.calls,
                "jitter_ms_p50": float(np.percentile(j, 50)), "jitter_ms_p99": float(np.percentile(j, 99)),
                "jitter_ms_max": float(j.max()), "call_ms_p50": float(np.percentile(c, 50)),
                "call_ms_p99": float(np.percentile(c, 99)), "guard_failures": self.guard_failures,
                "policy_errors": self.policy_errors, "read_errors": self.read_errors,
                "rejected_plans": self.rejected_plans,
                **({"guard_ms_p50": float(np.percentile(g, 50)), "guard_ms_p99": float(np.percentile(g, 99))}
                   if len(g := np.asarray(self.guard_s) * 1e3) else {})}


class AsyncControlLoop:
    """Deployment: a fixed-rate control thread, and the policy computed on the thread that calls :meth:`run`.

    The control thread ticks on an absolute time grid (``start + t * period``, so errors do not accumulate). Each
    tick reads the observation, commits a plan the policy finished (if any), requests the next call when it is due
    and the policy is free, and sends the schedule's action for the tick, checked finite and inside
    ``[low, high]``. The thread that called :meth:`run` serves the calls (the episode's reset first): all torch
    work stays on the thread that built the policy (torch's CPU thread pool belongs to its thread; a call
    measured 15 ms on the thread that loaded the policy took 35-45 ms on a second one, 2 threads, this CPU).

    A call is expected to take ``delay`` periods (with ``delay=0`` the control thread waits for it inside the
    tick: the synchronous case). A plan not back by then is **late**: with ``overrun="continue"`` the committed
    actions go on executing (then the last one is held) and the late plan is committed when it arrives (its
    actions for ticks already past are dropped); with ``overrun="hold"`` the loop holds the last action from the
    due tick on, discards the late plan and requests a new call. A tick whose own work ends after its deadline
    (the next tick's start) is an **overrun**.

    Faults: a policy call that raises, or a ``get_obs`` that raises or returns a bad observation (wrong shape, NaN,
    inf), is counted (``policy_errors``, ``read_errors``). Up to ``max_faults`` consecutive faults are ridden out:
    after a failed call the committed actions go on (then the last one is held) and the call is retried at the next
    tick; a tick without a good measurement holds the last action (no guard runs on a stale state). A plan with a
    non-finite action is never committed (``rejected_plans``). One fault more, an exception in ``send`` or in the
    guard's bookkeeping, or a ``KeyboardInterrupt`` stops the loop: the last safe action is sent once more and
    :meth:`run` raises ``RuntimeError`` from the cause. If the very first read or the episode's first plan fails,
    nothing has been sent yet, so nothing is held: :meth:`run` raises ``RuntimeError`` before the first tick.

    Args:
        chunker: the method (:class:`Chunker`); get_obs: ``() -> obs`` (Do,) or (B, Do), environment units;
        send: ``(action (D,) or (B, D)) -> None`` (called on the control thread); low, high: (D,) action bounds;
        period: s; delay: int >= 0, expected periods per call; overrun: ``"continue"`` or ``"hold"``; clock,
        sleep: ``time.perf_counter`` / ``time.sleep`` unless given; guard: a :data:`Guard` run on the control
        thread at every tick, on that tick's measurement, before the action is checked and sent (its own state:
        never one the policy thread writes); max_faults: int >= 0, consecutive faults ridden out (0: the first one
        stops the loop).
    """

    def __init__(self, chunker: Chunker, get_obs: Callable[[], np.ndarray], send: Callable[[np.ndarray], None],
                 low, high, period: float, delay: int = 1, overrun: OverrunPolicy = "continue",
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep,
                 guard: Guard | None = None, max_faults: int = 0):
        delay_steps(0.0, period)
        if isinstance(max_faults, bool) or not isinstance(max_faults, int) or max_faults < 0:
            raise ValueError(f"max_faults must be an int >= 0 (consecutive faults ridden out), got {max_faults!r}")
        self.max_faults = max_faults
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ValueError(f"delay must be an int >= 0 (control periods per call), got {delay!r}")
        if overrun not in ("continue", "hold"):
            raise ValueError(f"overrun must be 'continue' or 'hold', got {overrun!r}")
        if guard is not None and not callable(guard):
            raise ValueError(f"guard must be None or a callable (action (B, D), obs (B, Do)) -> (B, D), got {guard!r}")
        self.chunker, self.get_obs, self.send, self.guard = chunker, get_obs, send, guard
        self.schedule = ActionSchedule(low, high)
        self.period, self.delay, self.overrun, self.clock, self.sleep = float(period), delay, overrun, clock, sleep
        self.stats = LoopStats()
        self._stop = threading.Event()

    def stop(self) -> None:
        """Ask a running :meth:`run` to end after its current tick (thread-safe)."""
        self._stop.set()

    def _read(self) -> tuple[np.ndarray, bool]:
        """``get_obs()`` as (B, Do) and whether it was one (Do,) observation; ``ValueError`` if it is not finite
        numeric data of the shape the episode started with."""
        try:
            o = np.asarray(self.get_obs(), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"get_obs() must return numeric (Do,) or (B, Do) data in environment units: {e}") from None
        if o.ndim not in (1, 2) or not np.isfinite(o).all():
            raise ValueError(f"get_obs() returned {'NaN or inf' if o.ndim in (1, 2) else f'shape {o.shape}'}: "
                             "observations are (Do,) or (B, Do) finite environment units")
        return (o[None], True) if o.ndim == 1 else (o, False)

    def run(self, ticks: int) -> LoopStats:
        """Run ``ticks`` control ticks (or until :meth:`stop`); returns :attr:`stats` (also kept on error)."""
        if isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 1:
            raise ValueError(f"ticks must be an int >= 1, got {ticks!r}")
        self._stop.clear()
        self.stats = LoopStats()
        try:
            obs, single = self._read()
            first = self.chunker.reset(obs, self.delay)
            self.schedule.reset(first, first.actions[:, 0])
        except BaseException as e:  # noqa: BLE001 - nothing was sent yet: nothing to hold
            raise RuntimeError(f"control loop could not start (the first observation or plan): {type(e).__name__}: "
                               f"{e}") from e
        _reset_guard(self.guard)
        requests: queue.Queue = queue.Queue()
        errors: list[BaseException] = []
        control = threading.Thread(target=self._control, args=(ticks, single, requests, errors), daemon=True,
                                   name="radp-control")
        control.start()
        try:
            while True:
                try:
                    item = requests.get(timeout=0.05)
                except queue.Empty:
                    if not control.is_alive():
                        break
                    continue
                if item is None:
                    break
                fut, window, tick = item
                if not fut.set_running_or_notify_cancel():
                    continue
                t0 = self.clock()
                try:
                    plan = self.chunker.call(window, tick, self.schedule)
                except BaseException as e:  # noqa: BLE001 - handed to the control thread, which stops and holds
                    fut.set_exception(e)
                else:
                    fut.set_result((plan, self.clock() - t0))
        except BaseException as e:  # noqa: BLE001 - e.g. KeyboardInterrupt while serving: stop, hold, re-raise
            errors.append(e)
            self._stop.set()
        control.join()
        if errors:
            e = errors[0]
            raise RuntimeError(f"control loop stopped at tick {self.stats.ticks}: {type(e).__name__}: {e}") from e
        return self.stats

    def _control(self, ticks: int, single: bool, requests: queue.Queue, errors: list) -> None:
        st = self.stats
        next_call = self.chunker.first_call()
        pending: Future | None = None
        due = 0
        streak = {"policy_errors": 0, "read_errors": 0}  # consecutive faults of each kind

        def fault(kind: str, e: BaseException) -> None:
            streak[kind] += 1
            setattr(st, kind, getattr(st, kind) + 1)
            if streak[kind] > self.max_faults:
                raise e

        def collect(fut: Future, t: int) -> None:
            nonlocal next_call
            st.calls += 1
            try:
                plan, seconds = fut.result()  # re-raises the policy's exception here
            except Exception as e:  # noqa: BLE001 - counted; ridden out up to max_faults
                next_call = min(next_call, t + 1)  # retry at the next tick
                fault("policy_errors", e)
                return
            streak["policy_errors"] = 0
            st.call_s.append(seconds)
            late = t > due
            st.late_plans += int(late)
            if not late or self.overrun == "continue":
                self.schedule.commit(plan, t)
                st.rejected_plans = int(self.schedule.rejected.sum())  # the schedule counts them this run

        origin = self.clock()
        try:
            for t in range(ticks):
                if self._stop.is_set():
                    break
                scheduled = origin + t * self.period
                wait = scheduled - self.clock()
                if wait > 0:
                    self.sleep(wait)
                st.jitter_s.append(self.clock() - scheduled)
                try:
                    obs, _ = self._read()
                    window = self.chunker.observe(obs)
                except Exception as e:  # noqa: BLE001 - counted; ridden out up to max_faults, holding
                    fault("read_errors", e)
                    self.send(self.schedule.last[0] if single else self.schedule.last)
                    self.schedule.holds += 1
                    st.holds += len(self.schedule.last)
                    st.ticks += 1
                    continue
                streak["read_errors"] = 0
                if pending is not None and pending.done():
                    fut, pending = pending, None
                    collect(fut, t)
                holding = pending is not None and self.overrun == "hold" and t >= due
                if pending is None and t >= next_call:
                    due, next_call = t + self.delay, t + self.chunker.interval()
                    pending = Future()
                    requests.put((pending, window, t))
                    if self.delay == 0:  # synchronous: this tick's action comes from this call
                        fut, pending = pending, None
                        wait_for([fut])
                        collect(fut, t)
                before = int(self.schedule.holds.sum())
                if holding:
                    a = self.schedule.last.copy()
                    self.schedule.holds += 1
                else:
                    a = self.schedule.action(t)
                st.holds += int(self.schedule.holds.sum()) - before
                if self.guard is not None:
                    g0 = self.clock()
                    a, ok = guarded(self.guard, a, obs, self.schedule.low, self.schedule.high)
                    st.guard_s.append(self.clock() - g0)
                    st.guard_failures += int(not ok)
                    self.schedule.last = a.copy()
                if not (np.isfinite(a).all() and (a >= self.schedule.low).all() and (a <= self.schedule.high).all()):
                    st.invalid += 1  # never expected (the schedule clamps and rejects): send the last safe action
                    a = self.schedule.last.copy()
                self.send(a[0] if single else a)
                st.ticks += 1
                if self.clock() > scheduled + self.period:
                    st.overruns += 1
        except BaseException as e:  # noqa: BLE001 - reported by run(), after the hold below
            errors.append(e)
        finally:
            requests.put(None)  # the serving thread stops after its current call
            if pending is not None:
                wait_for([pending])
        if errors and self.schedule.last is not None:
            try:
                self.send(self.schedule.last[0] if single else self.schedule.last)
            except BaseException:  # noqa: BLE001 - the first error is the one reported
                pass
