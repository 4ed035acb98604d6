"""What acts in an episode, with which setting: the methods, their configs and the batched episode runner.

A method (:class:`Method`: RA-DP, Guided-DP, RTC-Guided-DP, DP, the expert) runs with a :class:`MethodConfig`
(its checkpoint, its :class:`~radp_bench.guides.GuideSpec` and its :class:`~radp_core.SamplerConfig`) under a
:class:`RunConfig` shared by every method (obstacle speed, batch, latency). :func:`run_episodes` runs it on a list
of seeds through :func:`radp_bench.rollout.rollout` (see there for the per-episode metrics).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path

import numpy as np
import torch

from radp_bench.guides import DeltaGuard, DeltaShield, GuideSpec, ShieldGuard
from radp_bench.rollout import EpisodeResult, ExpertController, SamplerController, rollout
from radp_bench.task import Task, TaskEnv, get_task
from radp_core import Policy, SamplerConfig, SamplerName, make_sampler
from radp_core.realtime import Chunker, LatencyController, delay_steps
from radp_guide import MatchPrefix, SafetyFilter
from radp_guide._checks import check_fields

__all__ = ["Method", "MethodConfig", "RealtimeConfig", "RunConfig", "run_episodes", "run_method", "reference_motion",
           "check_policy_for_env", "check_latency", "shipped_checkpoint", "CHECKPOINTS"]

#: where the shipped checkpoints live (``<task>-radp``, ``<task>-dp``), found from any working directory
CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


class Method(StrEnum):
    """What acts in an episode."""

    RADP = "radp"  #: the RA-DP queue, guided where there are obstacles
    RADP_UNGUIDED = "radp-unguided"  #: the RA-DP queue, never guided
    GUIDED_DP = "guided-dp"  #: DP with guidance at every DDIM step where there are obstacles
    GUIDED_DP_RTC = "guided-dp-rtc"  #: Guided-DP with real-time chunking (the plan inpaints the committed prefix)
    DP = "dp"  #: DP, never guided
    EXPERT = "expert"  #: the task's expert (sees no obstacle)

    @property
    def guided(self) -> bool:
        return self in (Method.RADP, Method.GUIDED_DP, Method.GUIDED_DP_RTC)

    @property
    def checkpoint(self) -> str | None:
        """Which checkpoint (and :class:`MethodConfig` of ``radp eval``) the method runs: ``"radp"``, ``"dp"`` or
        None (the expert)."""
        return {Method.RADP: "radp", Method.RADP_UNGUIDED: "radp", Method.GUIDED_DP: "dp", Method.GUIDED_DP_RTC: "dp",
                Method.DP: "dp"}.get(self)

    @property
    def chunk_mode(self) -> str:
        """How it runs under latency (:class:`radp_core.realtime.Chunker`): ``queue``, ``chunk`` or ``rtc``."""
        return ("queue" if self.checkpoint == "radp" else "rtc" if self is Method.GUIDED_DP_RTC else "chunk")

    def sampler(self, guided: bool) -> SamplerName:
        if self in (Method.RADP, Method.RADP_UNGUIDED):
            return SamplerName.RADP
        if self is Method.GUIDED_DP_RTC:
            return SamplerName.GUIDED_DP  # guided by the prefix match even without obstacles
        return SamplerName.GUIDED_DP if (self is Method.GUIDED_DP and guided) else SamplerName.DP


def shipped_checkpoint(task: str, kind: str) -> Path:
    """The shipped checkpoint of ``task`` for ``kind`` (``"radp"`` or ``"dp"``): ``checkpoints/<task>-<kind>``
    next to the installed packages, whatever the working directory."""
    return CHECKPOINTS / f"{task}-{kind}"


@dataclass(frozen=True)
class RealtimeConfig:
    """How a method meets a delay (used only under a latency, :class:`RunConfig`'s ``latency``).

    Attributes:
        predict_state: RA-DP: condition each call on the state predicted for the tick its first action executes
            (the task's ``predict_obs`` rolled through the actions committed meanwhile) and execute the queue's clean
            slots from then on, instead of conditioning on the call's own tick and executing its still noisy later
            slots (:class:`radp_core.realtime.Chunker`'s ``predict_obs``).
        scene_lead: the guide sees the spheres where they will be when the plan's first action executes (moved
            ahead by the delay along their velocities); the safety filter still sees them now.
        substeps: with predict_state and a stride s > 1, each call makes s guided one-level steps instead of one
            s-level step (s network calls; QueueSampler's substeps): every action keeps its H guided refinements.
        loop_slew: the sampler's slew limit (SamplerConfig.max_action_change) also in the control loop, before the
            safety filter, against the action executed at the last tick (a delayed chunk was limited against the
            last planned one).
        min_delay: control periods, int >= 0: a plan that is back sooner is held until then, and the method plans
            for that delay (:class:`radp_core.realtime.LatencyController`'s ``min_delay``; on a robot,
            :class:`~radp_core.realtime.AsyncControlLoop`'s ``delay``). With predict_state the policy then
            conditions on the state its committed actions lead to, not on the measured one. 0: off.
    """

    predict_state: bool = False
    scene_lead: bool = False
    substeps: bool = False
    loop_slew: bool = False
    min_delay: int = 0

    def __post_init__(self) -> None:
        check_fields(self)
        if self.substeps and not self.predict_state:
            raise ValueError("RealtimeConfig.substeps needs predict_state (it executes the queue's clean slots)")
        for name in ("predict_state", "scene_lead", "substeps", "loop_slew"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"RealtimeConfig.{name} must be True or False, got {getattr(self, name)!r}")
        if isinstance(self.min_delay, bool) or not isinstance(self.min_delay, int) or self.min_delay < 0:
            raise ValueError(f"RealtimeConfig.min_delay must be an int >= 0 (control periods), got {self.min_delay!r}")


@dataclass(frozen=True)
class MethodConfig:
    """One method's setting: what it loads, how it is guided and how its sampler acts.

    Attributes:
        checkpoint: the policy folder (``config.json`` + ``model.safetensors``); None: the task's shipped one
            (:func:`shipped_checkpoint`).
        guide: the guide used where there are obstacles (:class:`~radp_bench.guides.GuideSpec`).
        sampler: the sampler's options (:class:`~radp_core.SamplerConfig`: guidance step, slew limits,
            candidates, compile).
        realtime: how it meets a delay (:class:`RealtimeConfig`; used only under a latency).
    """

    checkpoint: Path | None = None
    guide: GuideSpec = field(default_factory=GuideSpec)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.checkpoint is not None:
            object.__setattr__(self, "checkpoint", Path(self.checkpoint))
        if not isinstance(self.guide, GuideSpec):
            raise ValueError(f"MethodConfig.guide must be a GuideSpec, got {self.guide!r}")
        if not isinstance(self.sampler, SamplerConfig):
            raise ValueError(f"MethodConfig.sampler must be a SamplerConfig, got {self.sampler!r}")
        if not isinstance(self.realtime, RealtimeConfig):
            raise ValueError(f"MethodConfig.realtime must be a RealtimeConfig, got {self.realtime!r}")

    def checkpoint_path(self, task: str, kind: str) -> Path:
        return shipped_checkpoint(task, kind) if self.checkpoint is None else self.checkpoint


def check_latency(latency):
    """``latency`` if it is None, an int >= 0 (control steps) or ``"measured"``; else ``ValueError``."""
    if latency is None or latency == "measured":
        return latency
    if isinstance(latency, bool) or not isinstance(latency, int) or latency < 0:
        raise ValueError(f"latency must be None, an int >= 0 (control steps per policy call) or 'measured', "
                         f"got {latency!r}")
    return latency


@dataclass(frozen=True)
class RunConfig:
    """How episodes are run, the same for every method.

    Attributes:
        obstacle_speed: m/s of the single-sphere presets' moving spheres.
        batch: environments simulated in lock-step (the samplers are batched).
        arm_check: count whole-arm collisions (python-fcl), what strict success needs.
        record: keep each episode's trajectory (tcp and sphere centres per step; ``radp eval`` writes them to
            ``<out stem>_trajectories.npz``, :func:`radp_bench.evaluate.trajectories_path`).
        reference: also run the expert obstacle-free on the same seeds, for path-length and jerk ratios.
        latency: None (the simulator waits for the policy), an int d >= 0 (every policy call takes d control
            periods while the world runs on; radp_core.realtime) or "measured" (d from each call's wall time).
        rtc_weight: weight of the prefix-matching term of guided-dp-rtc.
    """

    obstacle_speed: float = 0.3
    batch: int = 50
    arm_check: bool = True
    record: bool = False
    reference: bool = True
    latency: int | str | None = None
    rtc_weight: float = 1.0

    def __post_init__(self) -> None:
        check_fields(self)
        check_latency(self.latency)
        if not (math.isfinite(self.rtc_weight) and self.rtc_weight > 0):
            raise ValueError(f"RunConfig.rtc_weight must be a finite weight > 0, got {self.rtc_weight}")
        if not (math.isfinite(self.obstacle_speed) and self.obstacle_speed >= 0):
            raise ValueError(f"RunConfig.obstacle_speed must be a finite speed >= 0 m/s, got {self.obstacle_speed}")
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or self.batch < 1:
            raise ValueError(f"RunConfig.batch must be an int >= 1 (environments in lock-step), got {self.batch!r}")


def check_policy_for_env(policy: Policy, env: TaskEnv) -> None:
    """Raise ValueError when a checkpoint's observation/action dims do not fit the environment."""
    o, a = env.observation_space.shape[0], env.action_space.shape[0]
    if policy.config.obs_dim != o or policy.config.action_dim != a:
        raise ValueError(
            f"checkpoint (task {policy.config.task!r}) has obs_dim={policy.config.obs_dim}, "
            f"action_dim={policy.config.action_dim}; the environment {type(env).__name__} needs obs_dim={o}, "
            f"action_dim={a}"
        )


def run_episodes(method: Method | str, policy: Policy | None, seeds: list[int], obstacle: str = "none",
                 setting: MethodConfig | None = None, run: RunConfig | None = None,
                 task: Task | str = "reach-v3", on_batch=None, render: int = 0,
                 frames: dict[int, list] | None = None) -> list[EpisodeResult]:
    """Run ``len(seeds)`` episodes of ``method`` on obstacle kind ``obstacle``, in batches of ``run.batch``.

    The guide is ``setting.guide`` bound to the task's scenes (:meth:`Task.guide`), the sampler acts as
    ``setting.sampler``; ``on_batch(results)`` is called after each batch (progress). ``render``: the first this
    many environments of the first batch render every step (``render_mode="rgb_array"``, the same episodes: rendering
    changes no state) into ``frames[seed]``, a list of (H, W, 3) uint8 images."""
    try:
        method = Method(method)
    except ValueError:
        raise ValueError(f"method must be one of {[m.value for m in Method]}, got {method!r}") from None
    setting, run = setting or MethodConfig(), run or RunConfig()
    task = get_task(task) if isinstance(task, str) else task
    task.check_obstacle(obstacle)
    if method is not Method.EXPERT and policy is None:
        raise ValueError(f"method {method.value!r} needs a policy checkpoint")
    if method is Method.GUIDED_DP_RTC and run.latency is None:
        raise ValueError("guided-dp-rtc needs a latency (RunConfig.latency, --run.latency N or measured): without "
                         "one it is guided-dp")
    call_ms = math.nan
    if run.latency == "measured" and method is not Method.EXPERT:  # a robot's latency: one environment's call
        call_ms, d = measure_latency(task, method, policy, seeds[0], obstacle, setting, run)
        run = replace(run, latency=d)
    out: list[EpisodeResult] = []
    pool: list = []  # the environments, made once and reset with each batch's seeds (making one takes ~0.2 s)
    reference_env = None
    for i in range(0, len(seeds), run.batch):
        chunk = seeds[i : i + run.batch]
        render_kw = {"render_mode": "rgb_array", "render_size": (320, 320)}  # GIF frames: the first batch
        pool += [task.make_env(obstacle, obstacle_speed=run.obstacle_speed,
                               **(render_kw if i == 0 and j < render else {})) for j in range(len(pool), len(chunk))]
        envs = pool[: len(chunk)]
        for env in envs:  # the whole-arm check in info only where it is counted
            env.arm_info = run.arm_check
        on_step = None
        if i == 0 and render and frames is not None:
            shown = {id(envs[j]): int(chunk[j]) for j in range(min(render, len(chunk)))}
            for s in shown.values():
                frames[s] = []

            def on_step(_i, env, _obs, _info, shown=shown):
                if id(env) in shown:
                    frames[shown[id(env)]].append(env.render())

        rs = run_method(task, method, policy, envs, chunk, obstacle, setting, run, on_step=on_step)
        if run.reference:
            kind = task.reference_kind(obstacle)
            if reference_env is None:
                reference_env = pool[0] if kind == obstacle else task.make_env(kind)
            ref = reference_motion(task, chunk, kind, env=reference_env)
            for r in rs:
                r.reference_path_length, r.reference_jerk_mean = ref[r.seed]
        for r in rs:
            r.call_ms = call_ms
        out += rs
        if on_batch is not None:
            on_batch(rs)
    return out


def measure_latency(task: Task, method: Method, policy: Policy, seed: int, obstacle: str, setting: MethodConfig,
                    run: RunConfig, warmup: int = 5, calls: int = 20) -> tuple[float, int]:
    """What one policy call costs a robot: ``(ms, d)``, the median wall time of ``calls`` calls at batch 1 (one
    environment of ``obstacle``, episode ``seed``; the guide's slot update and the policy call, after ``warmup``
    calls) and the control periods it occupies, ``d = ceil(ms / period)``. ``radp eval --run.latency measured``
    runs each batch with this d: a batched call's wall time is not any one robot's latency."""
    times: list[float] = []
    update = [0.0]  # seconds of this tick's guide update
    env = task.make_env(obstacle, obstacle_speed=run.obstacle_speed, **task.demo_env_kwargs)  # no early end
    env.arm_info = False

    class Timed(_Deferred):  # the ticks at which a call is made: its wall time plus the tick's guide update
        def step(self, obs):
            calls = len(self.inner.delays)
            t0 = time.perf_counter()
            a = self.inner.step(obs)
            if len(self.inner.delays) > calls:
                times.append(time.perf_counter() - t0 + update[0])
            return a

    sync = replace(run, latency=0, batch=1, arm_check=False, record=False)
    guided = method.guided and obstacle != "none"
    timed = Timed()

    def bind(envs, obs):
        guide, timed.inner = _build(task, method, policy, envs, setting, sync, guided, shield=False)
        if guide is None:
            return None

        class _TimedGuide:  # the slot update is part of a call's cost
            term = guide.term

            def update(self, scenes, obs):
                t0 = time.perf_counter()
                guide.update(scenes, obs)
                update[0] = time.perf_counter() - t0

        return _TimedGuide()

    env.max_episode_steps = min(env.max_episode_steps, 10 * (warmup + calls))
    (r,) = rollout(task, [env], [int(seed)], timed, guide=bind, arm_check=False)
    if not times:
        raise RuntimeError(f"measure_latency: no call of {method.value!r} could be timed (episode {seed}: "
                           f"{r.failure or 'no call made'})")
    ms = 1e3 * float(np.median(times[warmup:] if len(times) > warmup else times))
    return ms, delay_steps(ms / 1e3, env.dt)


def reference_motion(task: Task, seeds: list[int], obstacle: str = "none",
                     env: TaskEnv | None = None) -> dict[int, tuple[float, float]]:
    """The expert's path length (m) and mean jerk (m/s^3) per seed, ignoring the obstacles: what smoothness is
    measured against (one environment of kind ``obstacle``, so that the episode's start and goal are the evaluated
    one's even where a task redraws goals for a scene; the expert does not see the spheres, so its motion is the
    obstacle-free one; no network). ``env``: an environment of that kind to reuse (its own ``arm_info`` is kept)."""
    env = task.make_env(obstacle) if env is None else env
    arm_info = getattr(env, "arm_info", False)
    env.arm_info = False  # the expert's motion, not its contacts
    out = {}
    for s in seeds:
        (r,) = rollout(task, [env], [int(s)], ExpertController(task), arm_check=False)
        out[int(s)] = (r.path_length, r.jerk_mean)
    env.arm_info = arm_info
    return out


def preflight(task: Task, method: Method, policy: Policy | None, obstacle: str, setting: MethodConfig,
              run: RunConfig, steps: int = 2) -> None:
    """Run ``method`` for ``steps`` steps of one episode (seed 0, obstacle kind ``obstacle``) through the very
    code of an evaluation, and raise ``ValueError`` with the first error: every combination of checkpoint, task,
    guide, sampler, real-time options and obstacle kind that cannot run fails here, before any episode is counted
    (an evaluation would record each of its episodes as an error)."""
    env = task.make_env(obstacle, obstacle_speed=run.obstacle_speed)
    env.arm_info = run.arm_check
    if policy is not None:
        check_policy_for_env(policy, env)
    if run.latency == "measured":
        run = replace(run, latency=1)  # a fixed delay runs the same code path without the timed calls
    (r,) = run_method(task, method, policy, [env], [0], obstacle, setting, run, max_steps=steps)
    if r.failure.startswith("error: "):
        raise ValueError(f"{method.value} on {task.name!r} / {obstacle!r} cannot run: {r.failure[7:]}")


def run_method(task: Task, method: Method, policy: Policy | None, envs: list[TaskEnv], seeds: list[int],
               obstacle: str, setting: MethodConfig, run: RunConfig, on_step=None,
               max_steps: int | None = None) -> list[EpisodeResult]:
    """One episode of ``method`` in each of ``envs`` (made by the caller, e.g. rendering), via :func:`rollout`
    (``max_steps``: stop earlier)."""
    if policy is not None:
        check_policy_for_env(policy, envs[0])
    guided = method.guided and obstacle != "none"
    opts = dict(method=method.value, obstacle=obstacle, arm_check=run.arm_check, record=run.record,
                reaction_margin=setting.guide.margin, on_step=on_step, max_steps=max_steps)
    if method is Method.EXPERT:
        return rollout(task, envs, seeds, ExpertController(task), **opts)
    if method.checkpoint != "radp" and setting.sampler.candidates is not None:
        raise ValueError(f"SamplerConfig.candidates is an option of RA-DP, not of {method.value!r}")
    controller = _Deferred()

    def bind(envs, obs):  # after the reset: the scenes set the number of spheres and their radii
        guide, controller.inner = _build(task, method, policy, envs, setting, run, guided)
        return guide

    return rollout(task, envs, seeds, controller, guide=bind, **opts)


def _build(task: Task, method: Method, policy: Policy, envs: list[TaskEnv], setting: MethodConfig, run: RunConfig,
           guided: bool, shield: bool = True):
    """``(guide or None, controller)`` of one batch of ``envs``, just reset: the task's guide (where ``guided``;
    RTC's prefix term added), the sampler of ``setting.sampler`` and the controller of ``run.latency``.
    ``shield``: use the guide's safety filter (inside the sampler without a latency, else in the control loop at
    every tick, where the policy's chunk is stale)."""
    rtc = method is Method.GUIDED_DP_RTC
    guide = task.guide(setting.guide, envs, policy.noise.signal_rate) if guided else None
    term = None if guide is None else guide.term
    prefix = None
    if rtc:
        H, D = policy.config.horizon - getattr(policy, "action_offset", 0), policy.config.action_dim
        prefix = MatchPrefix(torch.zeros(len(envs), H, D), torch.zeros(H))
        term = run.rtc_weight * prefix if term is None else term + run.rtc_weight * prefix
    filt = getattr(guide, "shield", None) if shield else None
    # under a latency the Cartesian and the delta-action filters act at every tick, in the control loop
    in_loop = isinstance(filt, (SafetyFilter, DeltaShield)) and run.latency is not None
    config = setting.sampler if guided or rtc else replace(setting.sampler, candidates=None)
    sampler = make_sampler(method.sampler(guided or rtc), policy, guide=term, config=config,
                           action_filter=None if in_loop else filt)
    rt = setting.realtime
    shield_cfg = getattr(getattr(setting.guide, "avoid", None), "shield", None)
    guard = None
    if in_loop and isinstance(filt, DeltaShield):
        guard = DeltaGuard(filt, task, limit=float(policy.action_bounds()[1][:3].min()))
    elif in_loop:
        guard = ShieldGuard(filt, task, max_change=config.max_action_change if rt.loop_slew else None,
                            momentum=getattr(shield_cfg, "momentum", 0.0))
    if guide is not None and rt.scene_lead and isinstance(run.latency, int) and hasattr(guide, "lead"):
        guide.lead = max(run.latency, rt.min_delay) * envs[0].dt
    predict = task.predict_obs if rt.predict_state and run.latency is not None and method.checkpoint == "radp" \
        else None
    return guide, _controller(method, sampler, policy, envs, run, prefix, guard, predict, rt.substeps, rt.min_delay)


class _Deferred:
    """A controller built by the guide factory after the reset (the scenes size the guide), then delegated to."""

    inner = None

    def reset(self, obs):
        self.inner.reset(obs)

    def step(self, obs):
        return self.inner.step(obs)

    def __getattr__(self, name):  # new_plan, delays, schedule of a LatencyController
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def _controller(method: Method, sampler, policy: Policy, envs: list[TaskEnv], run: RunConfig, prefix=None,
                guard=None, predict_obs=None, substeps: bool = False, min_delay: int = 0):
    """The sampler as the rollout's controller: synchronous, or under ``run.latency``."""
    if run.latency is None:
        if method is Method.GUIDED_DP_RTC:
            raise ValueError("guided-dp-rtc needs a latency (--run.latency N or measured): without one it is "
                             "guided-dp")
        return SamplerController(sampler)
    lo, hi = policy.action_bounds()
    chunker = Chunker(sampler, method.chunk_mode, prefix, predict_obs=predict_obs,
                      substeps=predict_obs is not None and substeps)
    return LatencyController(chunker, lo.numpy(), hi.numpy(), envs[0].dt, run.latency, guard=guard,
                             min_delay=min_delay)
