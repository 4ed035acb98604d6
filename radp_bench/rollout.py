"""The rollout loop: B environments of a task in lock-step, one controller call per tick, metrics per episode.

Every evaluation, ablation, example and test that runs episodes uses :func:`rollout`::

    results = rollout(task, envs, seeds, SamplerController(sampler), guide=scene_guide)

Per episode (:class:`EpisodeResult`):

- ``strict_success`` (the headline): goal reached within the episode with zero collision steps of the tcp AND of
  the whole arm (every link, the hand and the fingers: the env's ``arm_clearance()``, python-fcl on the robot's
  real geometry; envs without it are checked with their ``arm()`` capsules), and no step with a joint outside its
  range (envs whose ``info`` has ``"limit_violation"``); ``strict_failure`` splits the rest into
  ``"tcp collision"``, ``"arm collision"``, ``"joint limit"`` and ``"goal missed"``;
- ``success`` (tcp only: goal reached, zero end-effector collision steps) and ``failure`` (``"collision"``,
  ``"goal missed"``, or ``"error: ..."`` when the controller, guide or simulator raised: the episode is recorded
  as a failure and the run goes on);
- collision steps and minimum clearances of the tcp and the arm, path length, steps;
- smoothness of the executed tcp path: mean and p95 jerk (third finite difference, m/s^3), the largest per-tick
  change of the commanded target (m);
- the latency of the batched controller call;
- under a latency (a :class:`radp_core.realtime.LatencyController`): the mean delay of its calls in control
  steps, and the largest change of the command at a tick where a newly committed plan took over
  (``max_boundary_jump``);
- ``reaction_steps``: control steps from the first step at which a sphere's surface comes within
  ``reaction_margin`` of the tcp to the first step at which the command deviates by more than
  ``reaction_tolerance`` (action units: 5 mm for tcp targets) from the straight continuation of the two commands
  before it (nan when no sphere came that close or nothing deviated);
- ``evade_steps`` (tasks whose actions are tcp targets, 3 numbers): control steps from that same first step to the
  first step whose command lies farther from the spheres' surfaces than the tcp does (by > 2 mm): the command
  points away from the sphere (nan when no sphere came that close or no command did).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from radp_bench.task import SphereScene, Task, TaskEnv
from radp_guide.collision import arm_clearance

__all__ = ["EpisodeResult", "SceneBinding", "Controller", "SamplerController", "ExpertController", "rollout",
           "jerk_stats", "reaction_steps", "evade_steps"]


@dataclass
class EpisodeResult:
    method: str
    obstacle: str
    seed: int
    success: bool = False
    failure: str = ""
    collision_steps: int = 0
    arm_collision_steps: int = 0
    min_clearance: float = math.inf
    min_arm_clearance: float = math.inf
    path_length: float = 0.0
    goal_reached: bool = False
    strict_success: bool = False
    strict_failure: str = ""
    jerk_mean: float = math.nan
    jerk_p95: float = math.nan
    max_target_change: float = math.nan
    max_boundary_jump: float = math.nan  # largest change of the command where a new plan took over (latency runs)
    reaction_steps: float = math.nan  # steps from a sphere entering the margin to the command's first deviation
    evade_steps: float = math.nan  # steps from a sphere entering the margin to the first command pointing away
    delay_steps_mean: float = math.nan  # mean control steps per policy call (latency runs)
    call_ms: float = math.nan  # latency "measured": the batch-1 call (guide update + policy call) d was set from
    limit_violation_steps: int = 0  # steps with a joint outside its range (envs reporting info["limit_violation"])
    arm_collision_part: str = ""  # the arm shape of the first arm collision (e.g. a finger pad's geom)
    reference_path_length: float = math.nan  # the expert's, obstacle-free, same seed (evaluate.run_episodes)
    reference_jerk_mean: float = math.nan
    steps: int = 0
    shield_steps: int = 0  # steps whose command the guide's safety filter changed (GuideSpec.shield)
    tick_ms: float = 0.0
    tick_ms_mean: float = 0.0
    tick_ms_p95: float = 0.0
    trajectory: list = field(default_factory=list)


class SceneBinding(Protocol):
    """Anything that refreshes a guide's data from the scenes before each tick, e.g. :class:`SceneGuide`."""

    def update(self, scenes: Sequence[SphereScene], obs: np.ndarray) -> None: ...


class Controller(Protocol):
    """Acts on a batch: ``reset(obs (B, Do))``, ``step(obs (B, Do)) -> actions (B, D)``, numpy, env units."""

    def reset(self, obs: np.ndarray) -> None: ...

    def step(self, obs: np.ndarray) -> np.ndarray: ...

    # optional: ``bad_observations(obs (B, Do)) -> (B,) bool``, the rows ``step`` would reject; :func:`rollout`
    # then ends only those episodes and goes on with the others


class SamplerController:
    """A :class:`radp_core.sampling.Sampler` (torch, float32) as a numpy :class:`Controller`."""

    def __init__(self, sampler):
        self.sampler = sampler

    def bad_observations(self, obs: np.ndarray) -> np.ndarray:
        """(B, Do) env units -> (B,) bool: rows with NaN / inf or far outside the training range."""
        return self.sampler.history.bad(obs).numpy()

    def reset(self, obs: np.ndarray) -> None:
        self.sampler.reset(torch.as_tensor(obs, dtype=torch.float32))

    def step(self, obs: np.ndarray) -> np.ndarray:
        return self.sampler.step(torch.as_tensor(obs, dtype=torch.float32)).numpy()


class ExpertController:
    """The task's expert as a :class:`Controller`."""

    def __init__(self, task: Task):
        self.task = task

    def reset(self, obs: np.ndarray) -> None:
        pass

    def step(self, obs: np.ndarray) -> np.ndarray:
        return self.task.expert(obs)


def jerk_stats(path: np.ndarray, dt: float) -> tuple[float, float]:
    """Mean and p95 of ``||third finite difference|| / dt^3`` over a path (T, 3) metres -> m/s^3 (nan if T < 4)."""
    if len(path) < 4:
        return math.nan, math.nan
    j = np.linalg.norm(np.diff(path, n=3, axis=0), axis=1) / dt**3
    return float(j.mean()), float(np.percentile(j, 95))


def reaction_steps(commands: Sequence[np.ndarray], clearances: Sequence[float], margin: float,
                   tolerance: float) -> float:
    """Steps from the first clearance below ``margin`` (m) to the first command (per step, action units) farther
    than ``tolerance`` from the straight continuation of the two commands before that step; nan if none."""
    clear = np.asarray(clearances, dtype=np.float64)
    inside = np.flatnonzero(clear < margin)
    if not len(inside) or inside[0] < 2:
        return math.nan
    e = int(inside[0])
    cmd = np.asarray(commands, dtype=np.float64)
    v = cmd[e - 1] - cmd[e - 2]
    k = np.arange(1, len(cmd) - e + 1)[:, None]
    off = np.linalg.norm(cmd[e:] - (cmd[e - 1] + k * v), axis=1)
    dev = np.flatnonzero(off > tolerance)
    return float(dev[0]) if len(dev) else math.nan


def evade_steps(away: Sequence[tuple[float, float]], margin: float, tolerance: float = 0.002) -> float:
    """Steps from the first (tcp, command) surface distance pair with the tcp within ``margin`` (m) to the first
    pair whose command is farther from the spheres than the tcp by more than ``tolerance`` (m); nan if none."""
    if not len(away):
        return math.nan
    d = np.asarray(away, dtype=np.float64)
    inside = np.flatnonzero(d[:, 0] < margin)
    if not len(inside):
        return math.nan
    e = int(inside[0])
    out = np.flatnonzero(d[e:, 1] > d[e:, 0] + tolerance)
    return float(out[0]) if len(out) else math.nan


def _arm_clearance(env, scene: SphereScene):
    """The env's exact whole-arm check if it has one, else its capsules (None: the env has no arm)."""
    exact = getattr(env, "arm_clearance", None)
    if exact is not None:
        return exact()
    arm = env.arm()
    if arm is None:
        return None
    return arm_clearance(arm.points, arm.radii, scene.centers, scene.radii.tolist())


def _screen(screen, rows: list) -> list:
    """The controller's verdict per observation row: False (accepted), True (rejected) or the exception checking
    that row raised. One batched call; row by row only if the batch itself cannot be checked (rows of different
    shapes)."""
    try:
        return [bool(b) for b in np.asarray(screen(np.stack([np.asarray(o) for o in rows])))]
    except Exception:  # noqa: BLE001 - find the row(s) at fault
        out = []
        for o in rows:
            try:
                out.append(bool(np.asarray(screen(np.asarray(o)[None]))[0]))
            except Exception as e:  # noqa: BLE001
                out.append(e)
        return out


def _error(e: Exception) -> str:
    return f"error: {type(e).__name__}: {e}"


class _Meter:
    """One episode's running measurements: the result it fills and what the end-of-episode metrics need."""

    def __init__(self, result: EpisodeResult, ee: np.ndarray):
        self.r = result
        self.path = [ee.copy()]  # executed tcp positions
        self.last: np.ndarray | None = None  # the previous command
        self.commands: list[np.ndarray] = []
        self.clearances: list[float] = []
        self.away: list[tuple[float, float]] = []  # (tcp, command) surface distance per step

    def step(self, ee: np.ndarray, a: np.ndarray, info: dict, scene: SphereScene, new_plan: bool) -> None:
        """Count one executed step: tcp ``ee`` (3,) m after it, command ``a`` (D,), the env's ``info``."""
        r = self.r
        r.path_length += float(np.linalg.norm(ee - self.path[-1]))
        self.path.append(ee.copy())
        if self.last is not None:
            change = float(np.linalg.norm(a - self.last))
            r.max_target_change = change if math.isnan(r.max_target_change) else max(r.max_target_change, change)
            if new_plan:
                r.max_boundary_jump = change if math.isnan(r.max_boundary_jump) else max(r.max_boundary_jump, change)
        self.last = a
        self.commands.append(a)
        self.clearances.append(float(info["clearance"]))
        r.collision_steps += int(info["collision"])
        r.limit_violation_steps += int(info.get("limit_violation", False))
        r.min_clearance = min(r.min_clearance, info["clearance"])
        if len(scene) and a.shape == (3,):
            self.away.append((float((np.linalg.norm(scene.centers - ee, axis=1) - scene.radii).min()),
                              float((np.linalg.norm(scene.centers - a, axis=1) - scene.radii).min())))

    def arm(self, c) -> None:
        """Count the whole-arm check of this step (a :class:`~radp_guide.collision.Clearance`)."""
        r = self.r
        if c is not None and not c.error:
            if c.collision and not r.arm_collision_steps:
                r.arm_collision_part = c.part or str(c.pair[0])
            r.arm_collision_steps += int(c.collision)
            r.min_arm_clearance = min(r.min_arm_clearance, c.distance)

    def finish(self, dt: float, reaction_margin: float, reaction_tolerance: float, delays, ticks) -> EpisodeResult:
        """The end-of-episode metrics and the success verdicts."""
        r = self.r
        r.jerk_mean, r.jerk_p95 = jerk_stats(np.asarray(self.path), dt)
        r.reaction_steps = reaction_steps(self.commands, self.clearances, reaction_margin, reaction_tolerance)
        r.evade_steps = evade_steps(self.away, reaction_margin)
        if delays:
            r.delay_steps_mean = float(np.mean(delays))
        if r.failure:
            r.strict_failure = r.failure
            return r
        r.success = r.goal_reached and r.collision_steps == 0
        r.failure = "" if r.success else ("collision" if r.collision_steps else "goal missed")
        r.strict_success = r.success and r.arm_collision_steps == 0 and r.limit_violation_steps == 0
        r.strict_failure = ("" if r.strict_success else "tcp collision" if r.collision_steps else
                            "arm collision" if r.arm_collision_steps else
                            "joint limit" if r.limit_violation_steps else "goal missed")
        r.tick_ms = float(np.median(ticks)) if ticks else 0.0
        r.tick_ms_mean = float(np.mean(ticks)) if ticks else 0.0  # includes DP's replans
        r.tick_ms_p95 = float(np.percentile(ticks, 95)) if ticks else 0.0
        return r


def rollout(task: Task, envs: Sequence[TaskEnv], seeds: Sequence[int], controller: Controller, *,
            guide: SceneBinding | Callable[[Sequence[TaskEnv], np.ndarray], SceneBinding] | None = None,
            method: str = "", obstacle: str = "", arm_check: bool = True, record: bool = False,
            on_step: Callable[[int, TaskEnv, np.ndarray, dict], None] | None = None,
            reaction_margin: float = 0.05, reaction_tolerance: float = 0.005,
            max_steps: int | None = None) -> list[EpisodeResult]:
    """Run one episode in each of ``envs`` (reset with ``seeds``) until all end; returns their results.

    Args:
        task: the environments' task (observation parts, expert).
        envs: B environments; seeds: B episode seeds.
        controller: called once per tick on the (B, Do) observations of all environments.
        guide: a :class:`SceneBinding` (e.g. :class:`~radp_bench.guides.SceneGuide`) updated from the scenes
            before every call, or a factory ``(envs, obs) -> SceneBinding`` called after the reset.
        method, obstacle: labels stored in the results.
        arm_check: count arm-link collisions (python-fcl) where the env has an arm and spheres.
        record: store ``[ee xyz, sphere centres...]`` per step in ``EpisodeResult.trajectory``.
        on_step: ``on_step(i, env, obs_i, info)`` after environment i stepped (examples, renders).
        reaction_margin: metres, the tcp clearance that starts the reaction clock; reaction_tolerance: action units.
        max_steps: None, or stop after this many steps (a preflight run: :func:`radp_bench.methods.preflight`).
    """
    B = len(envs)
    if len(seeds) != B:
        raise ValueError(f"need one seed per environment: {B} envs, {len(seeds)} seeds")
    res = [EpisodeResult(method, obstacle, int(s)) for s in seeds]
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)])
    active = np.ones(B, dtype=bool)
    meters = [_Meter(r, p) for r, p in zip(res, task.part(obs, "ee"), strict=True)]
    ticks: list[float] = []
    try:
        if guide is not None and not hasattr(guide, "update"):
            guide = guide(envs, obs)
        controller.reset(obs)
    except Exception as e:  # noqa: BLE001 - record and move on
        for r in res:
            r.failure = _error(e)
        return res
    screen = getattr(controller, "bad_observations", None)  # after the reset: a deferred controller exists now
    for _t in range(min(max(env.max_episode_steps for env in envs), max_steps or math.inf)):
        if guide is not None:
            guide.update([env.scene() for env in envs], obs)
        t0 = time.perf_counter()
        try:
            actions = controller.step(obs)
        except Exception as e:  # noqa: BLE001 - record and move on
            for i in np.flatnonzero(active):
                res[i].failure = _error(e)
            break
        ticks.append((time.perf_counter() - t0) * 1e3)
        shield = getattr(guide, "shield", None)
        changed = None if shield is None else shield.last_changed.numpy()
        new_plan = getattr(controller, "new_plan", None)
        stepped = {}
        for i in np.flatnonzero(active):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    stepped[i] = envs[i].step(actions[i])
            except Exception as e:  # noqa: BLE001
                res[i].failure, active[i] = _error(e), False
                continue
            res[i].steps += 1
            if changed is not None and changed.shape == (B,):
                res[i].shield_steps += int(changed[i])
        if screen is not None and stepped:  # a row the controller would reject ends that episode only
            for i, verdict in zip(list(stepped), _screen(screen, [o for o, *_ in stepped.values()]), strict=True):
                if verdict is not False:
                    res[i].failure = _error(verdict) if isinstance(verdict, Exception) else (
                        f"error: ValueError: obs[{i}] rejected by the policy at step {res[i].steps}: NaN, inf or "
                        "far outside its training range")
                    active[i] = False
                    del stepped[i]  # obs[i] keeps its last accepted row
        for i, (o, _, term, trunc, info) in stepped.items():
            r, env, meter = res[i], envs[i], meters[i]
            obs[i] = o
            ee = task.part(o, "ee")
            a = np.asarray(actions[i], dtype=np.float64)
            scene = env.scene()
            meter.step(ee, a, info, scene, new_plan is not None and len(new_plan) == B and bool(new_plan[i]))
            if record:
                r.trajectory.append([*ee.tolist(), *scene.centers.reshape(-1).tolist()])
            if arm_check and len(scene):  # the env's own check of this step (info), else one now
                c = getattr(env, "last_arm_clearance", None) if "arm_collision" in info else None
                meter.arm(_arm_clearance(env, scene) if c is None else c)
            if on_step is not None:
                on_step(i, env, o, info)
            if term or trunc:
                r.goal_reached = bool(info["success"])
                active[i] = False
        if not active.any():
            break
    delays = getattr(controller, "delays", None)
    return [m.finish(env.dt, reaction_margin, reaction_tolerance, delays, ticks)
            for m, env in zip(meters, envs, strict=True)]
