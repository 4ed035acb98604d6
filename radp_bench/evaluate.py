"""Batched evaluation of RA-DP / Guided-DP / DP / the expert on any registered task.

:func:`run_episodes` runs one method on a list of seeds through :func:`radp_bench.rollout.rollout` (see there
for the per-episode metrics); :func:`summarize` aggregates them with Wilson intervals; :func:`run_eval` is
``radp eval``: optional tuning on validation seeds, then the test seeds, one JSON. Its options are one
validated dataclass, :class:`EvalConfig`, which the CLI exposes flag for flag.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from radp_bench.guides import GuideSpec, LevelWeight, ObstacleGuide, RepelForm, SceneGuide
from radp_bench.rollout import EpisodeResult, ExpertController, SamplerController, rollout
from radp_bench.task import Task, TaskEnv, get_task
from radp_core import Policy, SamplerName, make_sampler
from radp_core.atomic import write_text
from radp_core.guidance import GradientMode
from radp_core.queue import check_candidates
from radp_core.realtime import Chunker, LatencyController
from radp_guide import GuidanceStepConfig, MatchPrefix

__all__ = [
    "Method", "RunConfig", "EvalConfig", "EpisodeResult", "run_episodes", "run_method", "build_guide", "summarize",
    "wilson",
    "run_eval",
    "check_policy_for_env", "TUNE_OBSTACLES",
]

#: obstacle kinds a tuning setting is scored on (summed success on validation seeds)
TUNE_OBSTACLES = ("static", "dynamic")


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
        """Which checkpoint the method runs: ``"radp"``, ``"dp"`` or None (the expert)."""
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


@dataclass(frozen=True)
class RunConfig:
    """How episodes of one method are run.

    Attributes:
        obstacle: the task's obstacle kind; obstacle_speed: m/s.
        guide: the obstacle guide (used by guided methods where there are obstacles).
        eta, max_norm, guide_iters: the Polyak step and the steps per denoising call
            (:class:`~radp_guide.step.GuidanceStepConfig`: ``eta``, ``max_norm``, ``iters``).
        gradient: guidance gradient mode; sampler_seed: the sampler's noise seed.
        batch: environments in lock-step; arm_check: count arm collisions (fcl); record: keep trajectories.
        reference: also run the expert obstacle-free on the same seeds, for path-length and jerk ratios.
        max_action_change: the samplers' slew-rate limit of the executed action (m per tick; None: off);
            max_action_accel: its second-order limit (m per tick^2; None: off).
        candidates: RA-DP queues per environment with cost-based selection (1: the paper's sampler);
            switch_margin, resample: commitment and resampling among them (:class:`~radp_core.QueueSampler`).
        latency: None (the simulator waits for the policy), an int d >= 0 (every policy call takes d control
            periods while the world runs on; :mod:`radp_core.realtime`) or ``"measured"`` (d from each call's wall
            time); rtc_weight: weight of the prefix-matching term of ``guided-dp-rtc``.
    """

    obstacle: str = "none"
    obstacle_speed: float = 0.3
    guide: GuideSpec = field(default_factory=GuideSpec)
    eta: float = 1.0
    max_norm: float = 1.0
    guide_iters: int = 1
    gradient: GradientMode = "network"
    sampler_seed: int = 0
    batch: int = 50
    arm_check: bool = True
    record: bool = False
    reference: bool = True
    max_action_change: float | None = None
    max_action_accel: float | None = None
    candidates: int = 1
    switch_margin: float = 0.0
    resample: float | None = None
    latency: int | str | None = None
    rtc_weight: float = 1.0

    def __post_init__(self) -> None:
        check_latency(self.latency)
        if not (math.isfinite(self.rtc_weight) and self.rtc_weight > 0):
            raise ValueError(f"rtc_weight must be a finite weight > 0, got {self.rtc_weight}")
        if not (math.isfinite(self.obstacle_speed) and self.obstacle_speed >= 0):
            raise ValueError(f"obstacle_speed must be a finite speed >= 0 m/s, got {self.obstacle_speed}")
        if not isinstance(self.batch, int) or self.batch < 1:
            raise ValueError(f"batch must be an int >= 1 (environments in lock-step), got {self.batch!r}")
        _ = self.step_config  # validates eta, max_norm, guide_iters
        mc = self.max_action_change
        if mc is not None and not (math.isfinite(mc) and mc > 0):
            raise ValueError(f"max_action_change must be None or a finite number > 0 m per tick, got {mc}")
        ma = self.max_action_accel
        if ma is not None and not (math.isfinite(ma) and ma > 0):
            raise ValueError(f"max_action_accel must be None or a finite number > 0 m per tick^2, got {ma}")
        check_candidates(self.candidates, self.switch_margin, self.resample)

    @property
    def step_config(self) -> GuidanceStepConfig:
        """The samplers' guidance step: eta, max_norm, iters = guide_iters."""
        return GuidanceStepConfig(eta=self.eta, max_norm=self.max_norm, iters=self.guide_iters)


def check_latency(latency):
    """``latency`` if it is None, an int >= 0 (control steps) or ``"measured"``; else ``ValueError``."""
    if latency is None or latency == "measured":
        return latency
    if isinstance(latency, bool) or not isinstance(latency, int) or latency < 0:
        raise ValueError(f"latency must be None, an int >= 0 (control steps per policy call) or 'measured', "
                         f"got {latency!r}")
    return latency


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def check_policy_for_env(policy: Policy, env: TaskEnv) -> None:
    """Raise ValueError when a checkpoint's observation/action dims do not fit the environment."""
    o, a = env.observation_space.shape[0], env.action_space.shape[0]
    if policy.config.obs_dim != o or policy.config.action_dim != a:
        raise ValueError(
            f"checkpoint (task {policy.config.task!r}) has obs_dim={policy.config.obs_dim}, "
            f"action_dim={policy.config.action_dim}; the environment {type(env).__name__} needs obs_dim={o}, "
            f"action_dim={a}"
        )


def run_episodes(method: Method | str, policy: Policy | None, seeds: list[int], config: RunConfig | None = None,
                 task: Task | str = "reach-v3") -> list[EpisodeResult]:
    """Run ``len(seeds)`` episodes of ``method`` in batches of ``config.batch``; see :mod:`radp_bench.rollout`.

    The guide is ``config.guide`` (a :class:`GuideSpec`) bound to the task's scenes, weighted by
    ``policy.noise.signal_rate`` of each action's level when its ``level_weight`` is ``signal``."""
    try:
        method = Method(method)
    except ValueError:
        raise ValueError(f"method must be one of {[m.value for m in Method]}, got {method!r}") from None
    config = config or RunConfig()
    task = get_task(task) if isinstance(task, str) else task
    task.check_obstacle(config.obstacle)
    if method is not Method.EXPERT and policy is None:
        raise ValueError(f"method {method.value!r} needs a policy checkpoint")
    if method is Method.GUIDED_DP_RTC and config.latency is None:
        raise ValueError("guided-dp-rtc needs a latency (RunConfig.latency, --latency N or measured): without one "
                         "it is guided-dp")
    out: list[EpisodeResult] = []
    for i in range(0, len(seeds), config.batch):
        out += _run_batch(task, method, policy, seeds[i : i + config.batch], config)
    if config.reference:
        ref = reference_motion(task, seeds, config.obstacle)
        for r in out:
            r.reference_path_length, r.reference_jerk_mean = ref[r.seed]
    return out


def reference_motion(task: Task, seeds: list[int], obstacle: str = "none") -> dict[int, tuple[float, float]]:
    """The expert's path length (m) and mean jerk (m/s^3) per seed, ignoring the obstacles: what smoothness is
    measured against (one environment of kind ``obstacle``, so that the episode's start and goal are the evaluated
    one's even where a task redraws goals for a scene; the expert does not see the spheres, so its motion is the
    obstacle-free one; no network)."""
    env = task.make_env(obstacle)
    out = {}
    for s in seeds:
        (r,) = rollout(task, [env], [int(s)], ExpertController(task), arm_check=False)
        out[int(s)] = (r.path_length, r.jerk_mean)
    return out


def _run_batch(task: Task, method: Method, policy: Policy | None, seeds: list[int], cfg: RunConfig):
    envs = [task.make_env(cfg.obstacle, obstacle_speed=cfg.obstacle_speed) for _ in seeds]
    return run_method(task, method, policy, envs, seeds, cfg)


def build_guide(task: Task, spec: GuideSpec, envs: list[TaskEnv], policy: Policy):
    """The guide of ``spec`` bound to ``envs`` (just reset): the task's own (:meth:`Task.guide`, e.g. joint space)
    or the Cartesian :class:`SceneGuide`, weighted by ``policy.noise.signal_rate``; ``.term`` is the DSL term."""
    guide = task.guide(spec, envs, policy.noise.signal_rate)
    if guide is None:
        kw = {} if spec.arm_spheres == "enclosing" else {"spheres": spec.arm_spheres}
        arms = (lambda: [env.arm_linearization(**kw) for env in envs]) if spec.arm else None
        guide = SceneGuide(spec, task, [env.scene() for env in envs], envs[0].dt, envs[0].max_speed,
                           level_weight=policy.noise.signal_rate, arms=arms)
    return guide


def run_method(task: Task, method: Method, policy: Policy | None, envs: list[TaskEnv], seeds: list[int],
               cfg: RunConfig, on_step=None) -> list[EpisodeResult]:
    """One episode of ``method`` in each of ``envs`` (made by the caller, e.g. rendering), via :func:`rollout`."""
    if policy is not None:
        check_policy_for_env(policy, envs[0])
    guided = method.guided and cfg.obstacle != "none"
    opts = dict(method=method.value, obstacle=cfg.obstacle, arm_check=cfg.arm_check, record=cfg.record,
                reaction_margin=cfg.guide.margin,
                on_step=on_step)
    if method is Method.EXPERT:
        return rollout(task, envs, seeds, ExpertController(task), **opts)
    step = cfg.step_config
    rtc = method is Method.GUIDED_DP_RTC
    if not guided and not rtc:
        sampler = make_sampler(method.sampler(False), policy, step=step, seed=cfg.sampler_seed,
                               gradient=cfg.gradient, max_action_change=cfg.max_action_change,
                               max_action_accel=cfg.max_action_accel)
        return rollout(task, envs, seeds, _controller(method, sampler, policy, envs, cfg), **opts)
    controller = _Deferred()

    def bind(envs, obs):  # after the reset: the scenes set the number of spheres and their radii
        guide = build_guide(task, cfg.guide, envs, policy) if guided else None
        term = None if guide is None else guide.term
        prefix = None
        if rtc:
            H, D = policy.config.horizon, policy.config.action_dim
            prefix = MatchPrefix(torch.zeros(len(envs), H, D), torch.zeros(H))
            term = cfg.rtc_weight * prefix if term is None else term + cfg.rtc_weight * prefix
        radp_only = (dict(candidates=cfg.candidates, switch_margin=cfg.switch_margin, resample=cfg.resample)
                     if method.checkpoint == "radp" else {})
        sampler = make_sampler(method.sampler(True), policy, guide=term, step=step, seed=cfg.sampler_seed,
                               gradient=cfg.gradient, max_action_change=cfg.max_action_change,
                               max_action_accel=cfg.max_action_accel,
                               action_filter=getattr(guide, "shield", None), **radp_only)
        controller.inner = _controller(method, sampler, policy, envs, cfg, prefix)
        return guide

    return rollout(task, envs, seeds, controller, guide=bind, **opts)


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


def _controller(method: Method, sampler, policy: Policy, envs: list[TaskEnv], cfg: RunConfig, prefix=None):
    """The sampler as the rollout's controller: synchronous, or under ``cfg.latency``."""
    if cfg.latency is None:
        if method is Method.GUIDED_DP_RTC:
            raise ValueError("guided-dp-rtc needs a latency (--latency N or measured): without one it is guided-dp")
        return SamplerController(sampler)
    lo, hi = policy.action_bounds()
    chunker = Chunker(sampler, method.chunk_mode, prefix)
    return LatencyController(chunker, lo.numpy(), hi.numpy(), envs[0].dt, cfg.latency)


def summarize(results: list[EpisodeResult]) -> dict:
    """Aggregate metrics with 95 % Wilson intervals (``ValueError`` for an empty list)."""
    n = len(results)
    if n == 0:
        raise ValueError("summarize needs at least one episode result")
    k = sum(r.success for r in results)
    lo, hi = wilson(k, n)
    ks = sum(r.strict_success for r in results)
    slo, shi = wilson(ks, n)

    def mean(xs):
        xs = [x for x in xs if math.isfinite(x)]
        return float(np.mean(xs)) if xs else float("nan")

    def ratio(a, b):
        pairs = [(x, y) for x, y in zip(a, b, strict=True) if math.isfinite(x) and math.isfinite(y) and y > 0]
        return float(np.mean([x for x, _ in pairs]) / np.mean([y for _, y in pairs])) if pairs else float("nan")

    return {
        "episodes": n,
        "strict_success": ks / n,
        "strict_success_ci95": [slo, shi],
        "strict_tcp_collision": sum(r.strict_failure == "tcp collision" for r in results) / n,
        "strict_arm_collision": sum(r.strict_failure == "arm collision" for r in results) / n,
        "strict_goal_missed": sum(r.strict_failure == "goal missed" for r in results) / n,
        "strict_joint_limit": sum(r.strict_failure == "joint limit" for r in results) / n,
        "limit_violation_episodes": sum(r.limit_violation_steps > 0 for r in results) / n,
        "success": k / n,
        "success_ci95": [lo, hi],
        "collision_failures": sum(r.failure == "collision" for r in results) / n,
        "goal_missed_failures": sum(r.failure == "goal missed" for r in results) / n,
        "error_failures": sum(r.failure.startswith("error") for r in results) / n,
        "collided_episodes": sum(r.collision_steps > 0 for r in results) / n,
        "arm_collided_episodes": sum(r.arm_collision_steps > 0 for r in results) / n,
        "mean_collision_steps": mean([r.collision_steps for r in results]),
        "mean_arm_collision_steps": mean([r.arm_collision_steps for r in results]),
        "mean_min_clearance_m": mean([r.min_clearance for r in results]),
        "mean_path_length_m": mean([r.path_length for r in results]),
        "mean_steps": mean([r.steps for r in results]),
        "tick_ms_median": mean([r.tick_ms for r in results]),
        "jerk_mean": mean([r.jerk_mean for r in results]),
        "jerk_p95": mean([r.jerk_p95 for r in results]),
        "jerk_ratio_to_expert": ratio([r.jerk_mean for r in results], [r.reference_jerk_mean for r in results]),
        "path_ratio_to_expert": ratio([r.path_length for r in results],
                                      [r.reference_path_length for r in results]),
        "max_target_change_m": mean([r.max_target_change for r in results]),
        "max_boundary_jump_m": mean([r.max_boundary_jump for r in results]),
        "reaction_steps_mean": mean([r.reaction_steps for r in results]),
        "reaction_episodes": sum(math.isfinite(r.reaction_steps) for r in results),
        "evade_steps_mean": mean([r.evade_steps for r in results]),
        "evade_episodes": sum(math.isfinite(r.evade_steps) for r in results),
        "delay_steps_mean": mean([r.delay_steps_mean for r in results]),
        "shield_step_fraction": sum(r.shield_steps for r in results) / max(1, sum(r.steps for r in results)),
    }


@dataclass
class EvalConfig:
    """Evaluate methods on a task and write a JSON of per-episode and aggregate metrics (``radp eval``)."""

    task: str = "reach-v3"
    """registered task (radp_bench.task.task_names())"""
    radp_checkpoint: Path = Path("checkpoints/reach-v3-radp")
    dp_checkpoint: Path = Path("checkpoints/reach-v3-dp")
    methods: tuple[Method, ...] = (Method.RADP, Method.GUIDED_DP)
    """any of radp (guided queue), guided-dp, dp (unguided), radp-unguided, expert"""
    obstacles: tuple[str, ...] = ("none", "static", "dynamic")
    """obstacle kinds of the task"""
    episodes: int = 100
    seed: int = 10_000
    """first test seed (validation seeds used for tuning are 0 .. val_episodes-1)"""
    obstacle_speed: float = 0.3
    eta_radp: float = 1.0
    eta_dp: float = 1.0
    repel_form: RepelForm = RepelForm.METRIC
    guide: ObstacleGuide = ObstacleGuide.POINT_SIGHT
    """obstacle guide, see radp_bench.guides.GuideSpec (the same for every method)"""
    level_weight: LevelWeight = LevelWeight.SIGNAL
    """weight each action's guidance cost by sqrt(alpha_bar) of its noise level (uniform, so inert, for DP)"""
    repel_margin: float = 0.05
    """metres: the tcp terms' hinge margin (Repel and line of sight; GuideSpec.margin)"""
    arm_guide: bool = False
    """also keep the whole arm clear (ArmRepel through the arm's linearised kinematics; GuideSpec.arm)"""
    arm_margin: float = 0.03
    """metres: the arm term's hinge margin"""
    arm_weight: float = 1.0
    """the arm term's weight"""
    arm_spheres: Literal["enclosing", "fitted"] = "enclosing"
    """the spheres that stand for the arm in the arm term and the safety filter: bounding-box slabs (enclosing) or
    spheres fitted to the meshes (fitted: tighter; GuideSpec.arm_spheres)"""
    sight_reach: float = 0.0
    """metres: point+sight keeps only the first this many metres of each line to the goal clear (GuideSpec.sight_reach;
    0: the whole line)"""
    lane: float = 0.0
    """seconds: the point repulsion and the arm term charge each moving sphere's lane over this long ahead instead of
    the sphere (GuideSpec.lane; 0: off)"""
    sight_margin: float = 0.0
    """metres: point+sight's hinge margin of the line of sight to the goal (GuideSpec.sight_margin; 0: the guide's
    margin)"""
    sight_beyond_goal: bool = False
    """point+sight: each sphere charges the line of sight to the goal only beyond what the goal itself costs (a
    sphere next to the goal is then not a cost no plan can remove; GuideSpec.sight_beyond_goal)"""
    arm_min_gain: float = 0.0
    """leave out of the arm term and the safety filter the (arm sphere, obstacle) pairs the tcp moves apart by less
    than this gain (the shoulder, the head; GuideSpec.arm_min_gain; 0: off)"""
    smooth_weight: float = 0.0
    """weight of the smoothness term on the plan (AccelLimit from the measured tcp; GuideSpec.smooth_weight; 0: off)"""
    smooth_accel: float = 5.0
    """m/s^2: the smoothness term's free acceleration (GuideSpec.smooth_accel)"""
    smooth_anchor: bool = False
    """the smoothness term also charges the first targets' acceleration from the measured tcp motion"""
    shield: bool = False
    """filter every executed command with the control-barrier safety filter (GuideSpec.shield; Cartesian tasks)"""
    shield_margin: float = 0.01
    """metres the safety filter keeps beyond every sphere surface"""
    shield_gamma: float = 0.3
    """the safety filter's barrier decay rate per step, in (0, 1] (smaller: a slower approach)"""
    shield_smoothing: float = 0.0
    """the safety filter's low-pass of the executed displacement: the previous one's weight, in [0, 1) (0: off)"""
    max_action_change: float | None = None
    """slew-rate limit of the executed action, metres per tick (None: off)"""
    max_action_accel: float | None = None
    """second-order limit of the executed action: the change of its change, metres per tick^2 (None: off)"""
    max_norm: float = 1.0
    """cap of one guidance step's norm, in normalised action units (the Polyak step's max_norm)"""
    guide_iters: int = 1
    """guidance steps per denoising call, the cost re-evaluated after each (1: the paper's single step)"""
    gradient: GradientMode = "network"
    """guidance gradient through the network (the paper) or w.r.t. the predicted clean actions (x0)"""
    joint_swept: int = 6
    """joint-space tasks: leading planned configurations whose segment from the measured one is also checked"""
    joint_lead: int = 0
    """joint-space tasks: steps ahead the guide sees moving spheres (the arm's lag behind its command)"""
    joint_servo: Literal["off", "replace", "add"] = "off"
    """joint-space tasks: charge the configurations the arm will pass (servo model) instead of / as well as the
    commands (GuideSpec.joint_servo)"""
    candidates: int = 1
    """RA-DP queues per environment, executing the one the guide charges least (1: the paper's sampler)"""
    switch_margin: float = 0.0
    """with --candidates: keep executing a queue until another's cost is below (1 - m) times its own"""
    resample: float | None = None
    """with --candidates: replace a queue charged this many times the executed one's cost by a renoised copy of
    the executed plan (None: queues stay independent)"""
    latency: str = "none"
    """none (the simulator waits for the policy), N (every policy call takes N control steps while the world runs
    on) or measured (N from each call's wall time); see radp_core.realtime"""
    rtc_weight: float = 1.0
    """guided-dp-rtc: weight of the prefix-matching (inpainting) term"""

    batch: int = 50
    """environments simulated in lock-step (the samplers are batched)"""
    out: Path = Path("runs/eval.json")
    threads: int = 0
    """torch CPU threads (0 = torch's default)"""
    tune_etas: tuple[float, ...] = ()
    """if given, pick eta (and the Repel form) per guided method by success on validation seeds first"""
    tune_forms: tuple[RepelForm, ...] = (RepelForm.METRIC,)
    tune_guides: tuple[ObstacleGuide, ...] = ()
    tune_obstacles: tuple[str, ...] = TUNE_OBSTACLES
    """obstacle kinds a tuning setting is scored on (validation seeds, summed)"""
    tune_metric: Literal["success", "strict_success"] = "success"
    """what tuning maximises: tcp-only success, or strict success (tcp and whole arm clear)"""
    """if given with tune_etas, the guide kind is tuned too (else --guide is used)"""
    val_episodes: int = 20
    """validation seeds 0 .. val_episodes-1 (disjoint from the test seeds)"""

    def __post_init__(self) -> None:
        task = get_task(self.task)
        self.methods = tuple(Method(m) for m in self.methods)
        self.repel_form, self.guide = RepelForm(self.repel_form), ObstacleGuide(self.guide)
        self.level_weight = LevelWeight(self.level_weight)
        self.tune_forms = tuple(RepelForm(f) for f in self.tune_forms)
        self.tune_guides = tuple(ObstacleGuide(g) for g in self.tune_guides)
        if not self.methods:
            raise ValueError("--methods: give at least one method")
        for o in self.obstacles:
            if o not in task.obstacle_kinds:
                raise ValueError(f"--obstacles: {o!r} is not an obstacle kind of task {self.task!r} "
                                 f"{task.obstacle_kinds}")
        for name in ("episodes", "batch"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"--{name} must be an int >= 1, got {v!r}")
        if self.threads < 0:
            raise ValueError(f"--threads must be >= 0 (0 = torch's default), got {self.threads}")
        if self.out.is_dir():
            raise ValueError(f"--out: {str(self.out)!r} is a folder; give the path of the JSON file to write")
        if not (math.isfinite(self.obstacle_speed) and self.obstacle_speed >= 0):
            raise ValueError(f"--obstacle-speed must be a finite speed >= 0 m/s, got {self.obstacle_speed}")
        for name in ("eta_radp", "eta_dp"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a finite step size >= 0")
        if any(not (math.isfinite(e) and e >= 0) for e in self.tune_etas):
            raise ValueError(f"--tune-etas must be finite step sizes >= 0, got {self.tune_etas}")
        if self.tune_etas:
            if self.val_episodes < 1:
                raise ValueError(f"--val-episodes must be >= 1 when tuning, got {self.val_episodes}")
            if self.seed < self.val_episodes:
                raise ValueError(f"test seeds from --seed {self.seed} overlap the validation seeds "
                                 f"0..{self.val_episodes - 1}")
            missing = [o for o in self.tune_obstacles if o not in task.obstacle_kinds]
            if missing or not self.tune_obstacles:
                raise ValueError(f"--tune-obstacles {self.tune_obstacles}: task {self.task!r} lacks {missing}")
            if self.tune_metric not in ("success", "strict_success"):
                raise ValueError(f"--tune-metric must be success or strict_success, got {self.tune_metric!r}")
        try:  # the run options every method shares, validated where they are defined
            self.run_config()
        except ValueError as e:
            raise ValueError(f"--max-action-change/--max-action-accel/--candidates/--switch-margin/--resample/"
                             f"--max-norm/--guide-iters/--latency/--rtc-weight: {e}") from None
        if Method.GUIDED_DP_RTC in self.methods and self.run_latency is None:
            raise ValueError("--methods guided-dp-rtc needs --latency N or measured (without a delay it is guided-dp)")
        if self.gradient not in ("network", "x0"):
            raise ValueError(f"--gradient must be network or x0, got {self.gradient!r}")
        try:
            GuideSpec(margin=self.repel_margin, **self.guide_options())
        except ValueError as e:
            raise ValueError(f"--repel-margin/--arm-margin/--arm-weight/--arm-min-gain/--joint-swept/--joint-lead/"
                             f"--smooth-weight/--smooth-accel/--shield-*: {e}") from None
        for m in self.methods:
            if m.checkpoint is not None:
                path = self.radp_checkpoint if m.checkpoint == "radp" else self.dp_checkpoint
                Policy.read_config(path)  # a missing or broken checkpoint fails now, before any episode

    def guide_options(self) -> dict:
        """The GuideSpec fields set by these options, except the guide's kind, form, margin and level weight."""
        return dict(arm=self.arm_guide, arm_margin=self.arm_margin, arm_weight=self.arm_weight,
                    arm_min_gain=self.arm_min_gain, sight_beyond_goal=self.sight_beyond_goal,
                    arm_spheres=self.arm_spheres, sight_reach=self.sight_reach, sight_margin=self.sight_margin,
                    lane=self.lane,
                    joint_swept=self.joint_swept, joint_lead=self.joint_lead,
                    smooth_weight=self.smooth_weight, smooth_accel=self.smooth_accel,
                    smooth_anchor=self.smooth_anchor, joint_servo=self.joint_servo, shield=self.shield,
                    shield_margin=self.shield_margin, shield_gamma=self.shield_gamma,
                    shield_smoothing=self.shield_smoothing)

    def run_config(self, **kw) -> RunConfig:
        """The RunConfig of one evaluation cell: the run options of this config plus ``kw`` (obstacle, guide, ...)."""
        return RunConfig(obstacle_speed=self.obstacle_speed, batch=self.batch, max_norm=self.max_norm,
                         guide_iters=self.guide_iters,
                         gradient=self.gradient, latency=self.run_latency, rtc_weight=self.rtc_weight,
                         max_action_change=self.max_action_change, max_action_accel=self.max_action_accel,
                         candidates=self.candidates,
                         switch_margin=self.switch_margin, resample=self.resample, **kw)

    @property
    def run_latency(self) -> int | str | None:
        """--latency as RunConfig takes it: None, an int, or "measured" (ValueError for anything else)."""
        v = str(self.latency).strip()
        if v == "none":
            return None
        if v == "measured":
            return v
        try:
            d = int(v)
        except ValueError:
            raise ValueError(f"--latency must be none, measured or an int >= 0 (control steps), got {v!r}") from None
        if d < 0:
            raise ValueError(f"--latency must be an int >= 0 control steps, got {d}")
        return d

    def eta(self, method: Method) -> float:
        return self.eta_radp if method.checkpoint == "radp" else self.eta_dp


def run_eval(cfg: EvalConfig) -> dict:
    """``radp eval``: optional eta/form/guide tuning on validation seeds, then test seeds; writes ``cfg.out``."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    task = get_task(cfg.task)
    checkpoints = {"radp": cfg.radp_checkpoint, "dp": cfg.dp_checkpoint}
    policies = {m: None if m.checkpoint is None else Policy.from_pretrained(checkpoints[m.checkpoint])
                for m in cfg.methods}
    arm = cfg.guide_options()
    base = GuideSpec(kind=cfg.guide, form=cfg.repel_form, margin=cfg.repel_margin, level_weight=cfg.level_weight,
                     **arm)
    settings = {m: (base, cfg.eta(m)) for m in cfg.methods}
    tuning = {}
    if cfg.tune_etas:
        val_seeds = list(range(cfg.val_episodes))
        for m in cfg.methods:
            if not m.guided:
                continue
            grid = []
            for kind in cfg.tune_guides or (cfg.guide,):
                for form in cfg.tune_forms:
                    for eta in cfg.tune_etas:
                        spec = GuideSpec(kind=kind, form=form, level_weight=cfg.level_weight, **arm)
                        s = [summarize(run_episodes(m, policies[m], val_seeds, cfg.run_config(
                            obstacle=o, guide=spec, eta=eta, arm_check=cfg.tune_metric == "strict_success",
                            reference=False), task))[cfg.tune_metric] for o in cfg.tune_obstacles]
                        grid.append({"guide": kind.value, "form": form.value, "eta": eta, "scores": s})
                        print(f"[tune] {m.value} {kind.value} {form.value} eta={eta}: "
                              f"{' '.join(f'{o} {v:.2f}' for o, v in zip(cfg.tune_obstacles, s, strict=True))}",
                              flush=True)
            # best summed success; ties go to the smaller eta, then to the earlier setting in the grid
            # (rounded: equal success counts must tie, whatever the float sum of their rates)
            best = max(range(len(grid)), key=lambda i: (round(sum(grid[i]["scores"]), 9), -grid[i]["eta"], -i))
            g = grid[best]
            settings[m] = (GuideSpec(kind=g["guide"], form=g["form"], level_weight=cfg.level_weight, **arm),
                           g["eta"])
            tuning[m.value] = {"validation_seeds": [0, cfg.val_episodes - 1], "obstacles": list(cfg.tune_obstacles),
                               "metric": cfg.tune_metric,
                               "grid": grid, "chosen": _setting_json(*settings[m])}
    test_seeds = list(range(cfg.seed, cfg.seed + cfg.episodes))
    summary: dict = {"task": cfg.task, "test_seeds": [cfg.seed, cfg.seed + cfg.episodes - 1],
                     "obstacle_speed": cfg.obstacle_speed, "level_weight": cfg.level_weight.value,
                     "max_action_change": cfg.max_action_change, "max_action_accel": cfg.max_action_accel,
                     "candidates": cfg.candidates,
                     "switch_margin": cfg.switch_margin, "resample": cfg.resample,
                     "max_norm": cfg.max_norm, "guide_iters": cfg.guide_iters, "gradient": cfg.gradient,
                     "latency": cfg.latency,
                     "rtc_weight": cfg.rtc_weight,
                     "settings": {m.value: _setting_json(*settings[m]) for m in cfg.methods}, "tuning": tuning,
                     "results": {}}
    episodes = []
    for m in cfg.methods:
        spec, eta = settings[m]
        for kind in cfg.obstacles:
            rs = run_episodes(m, policies[m], test_seeds, cfg.run_config(obstacle=kind, guide=spec, eta=eta), task)
            s = summary["results"][f"{m.value}/{kind}"] = summarize(rs)
            print(f"[test] {m.value:<14}{kind:<9} strict {s['strict_success']:.2f} "
                  f"[{s['strict_success_ci95'][0]:.2f}, {s['strict_success_ci95'][1]:.2f}] (tcp "
                  f"{s['strict_tcp_collision']:.2f} arm {s['strict_arm_collision']:.2f} missed "
                  f"{s['strict_goal_missed']:.2f}) success {s['success']:.2f} jerk x{s['jerk_ratio_to_expert']:.2f} "
                  f"path x{s['path_ratio_to_expert']:.2f}" + (f" delay {s['delay_steps_mean']:.1f}" if
                                                              cfg.run_latency is not None else ""), flush=True)
            episodes += [{k: v for k, v in asdict(r).items() if k != "trajectory"} for r in rs]
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    write_text(cfg.out, json.dumps({**summary, "episodes": episodes}, indent=1, default=float) + "\n")
    return summary


def _setting_json(spec: GuideSpec, eta: float) -> dict:
    out = {"eta": eta, "form": spec.form.value, "guide": spec.kind.value, "margin": spec.margin}
    if spec.arm:
        out.update(arm=True)
    if spec.arm_min_gain > 0:
        out.update(arm_min_gain=spec.arm_min_gain)
    if spec.sight_beyond_goal:
        out.update(sight_beyond_goal=True)
    if spec.sight_reach > 0:
        out.update(sight_reach=spec.sight_reach)
    if spec.sight_margin > 0:
        out.update(sight_margin=spec.sight_margin)
    if spec.lane > 0:
        out.update(lane=spec.lane)
    if spec.arm_spheres != "enclosing":
        out.update(arm_spheres=spec.arm_spheres)
    out.update(arm_margin=spec.arm_margin, arm_weight=spec.arm_weight, level_weight=spec.level_weight.value,
               joint_swept=spec.joint_swept, joint_lead=spec.joint_lead)
    if spec.smooth_weight > 0:
        out.update(smooth_weight=spec.smooth_weight, smooth_accel=spec.smooth_accel, smooth_anchor=spec.smooth_anchor)
    if spec.joint_servo != "off":
        out.update(joint_servo=spec.joint_servo)
    if spec.shield:
        out.update(shield=True, shield_margin=spec.shield_margin, shield_gamma=spec.shield_gamma,
                   shield_smoothing=spec.shield_smoothing)
    return out
