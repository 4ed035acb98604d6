"""Batched evaluation of RA-DP / Guided-DP / DP / the expert on ``radp/ReachObstacle-v0``.

B environments run in lock-step so the samplers are called once per tick for all of them. Per episode:
success (MetaWorld success with zero end-effector collision steps within 500 steps), failure reason
(``"collision"``, ``"goal missed"``, or ``"error: ..."`` when the policy, guide or simulator raised: the
episode is recorded as a failure and the run goes on), end-effector collision steps (tcp inside the
sphere, as in the paper), arm collision steps (python-fcl between the arm's link capsules and the sphere),
minimum clearances, path length, steps, and the latency of the batched policy tick.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from radp_bench.data import expert_target
from radp_bench.envs.reach_obstacle import EE_MAX_SPEED, ReachObstacleEnv
from radp_core import Policy, make_sampler
from radp_guide import GuidanceStepConfig, Repel, RepelPath, RepelSwept, Spheres
from radp_guide.collision import arm_clearance
from radp_guide.kinematics import SAWYER_FRAMES, SAWYER_SEGMENTS

__all__ = [
    "EpisodeResult", "run_episodes", "make_obstacle_guide", "update_obstacle_guide", "GUIDE_KINDS", "summarize",
    "wilson", "METHODS", "check_policy_for_env",
]

METHODS = ("radp", "radp-unguided", "guided-dp", "dp", "expert")
_ARM_RADII = [s[2] for s in SAWYER_SEGMENTS]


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
    steps: int = 0
    tick_ms: float = 0.0
    tick_ms_mean: float = 0.0
    trajectory: list = field(default_factory=list)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def check_policy_for_env(policy: Policy, env: ReachObstacleEnv) -> None:
    """Raise ValueError when a checkpoint's observation/action dims do not fit the environment."""
    o, a = env.observation_space.shape[0], env.action_space.shape[0]
    if policy.config.obs_dim != o or policy.config.action_dim != a:
        raise ValueError(
            f"checkpoint (task {policy.config.task!r}) has obs_dim={policy.config.obs_dim}, "
            f"action_dim={policy.config.action_dim}; radp/ReachObstacle-v0 needs obs_dim={o}, action_dim={a}"
        )


def _arm_points(env: ReachObstacleEnv) -> np.ndarray:
    data = env.mujoco_env.data
    return np.stack([data.body(n).xpos for n in SAWYER_FRAMES])


GUIDE_KINDS = ("point", "path", "point+swept", "point+sight")


def make_obstacle_guide(B: int, dt: float, form: str = "metric", margin: float = 0.05, kind: str = "point+sight",
                        level_weight=None):
    """Sphere repulsion for B environments; update with ``guide.update(centers=(B,1,3), velocities=...)``.

    ``kind``: ``"point"`` = :class:`~radp_guide.terms.Repel` on the planned targets; ``"point+sight"`` (the
    default) adds :class:`~radp_guide.terms.RepelSwept` with ``anchor`` = the goal (slot ``anchor=(B, 3)``):
    the segments from every planned target to the goal must clear the sphere too, moving along with it at the
    end-effector's speed; ``"path"`` = :class:`~radp_guide.terms.RepelPath` on the polyline from the current
    tcp through the targets (slot ``current=(B, 3)``); ``"point+swept"`` adds the fan of
    :class:`~radp_guide.terms.RepelSwept` segments from the next target. :func:`update_obstacle_guide` fills
    the slots. ``level_weight``: optional callable (B, H) noise levels -> (B, H) weights multiplying the cost
    (the benchmark uses ``policy.noise.signal_rate``)."""
    if kind not in GUIDE_KINDS:
        raise ValueError(f"guide kind must be one of {GUIDE_KINDS}, got {kind!r}")
    sph = Spheres(torch.zeros(B, 1, 3), torch.full((B, 1), 0.05), dt=dt)
    if kind == "path":
        guide = RepelPath(sph, form=form, margin=margin, current=torch.zeros(B, 3))
    else:
        guide = Repel(sph, form=form, margin=margin)
    if kind == "point+swept":
        guide = guide + RepelSwept(sph, form=form, margin=margin)
    elif kind == "point+sight":
        guide = guide + RepelSwept(sph, form=form, margin=margin, anchor=torch.zeros(B, 3), anchor_speed=EE_MAX_SPEED)
    return guide if level_weight is None else guide * level_weight


def update_obstacle_guide(guide, kind: str, envs: list[ReachObstacleEnv], obs: np.ndarray) -> None:
    """Write the obstacles of ``envs`` (and, per ``kind``, the tcp or the goal from obs (B, 6)) into the guide."""
    B = len(envs)
    states = [env.obstacle_state() for env in envs]
    guide.update(centers=torch.tensor(np.stack([s.center for s in states]), dtype=torch.float32).view(B, 1, 3),
                 velocities=torch.tensor(np.stack([s.velocity for s in states]), dtype=torch.float32).view(B, 1, 3))
    if kind == "path":
        guide.update(current=torch.as_tensor(obs[:, :3], dtype=torch.float32))
    elif kind == "point+sight":
        guide.update(anchor=torch.as_tensor(obs[:, 3:6], dtype=torch.float32))


def run_episodes(
    method: str,
    policy: Policy | None,
    seeds: list[int],
    obstacle: str,
    obstacle_speed: float = 0.3,
    eta: float = 1.0,
    form: str = "metric",
    margin: float = 0.05,
    batch: int = 50,
    record: bool = False,
    arm_check: bool = True,
    sampler_seed: int = 0,
    gradient: str = "network",
    max_norm: float = 1.0,
    guide_kind: str = "point+sight",
    level_weight: str = "signal",
) -> list[EpisodeResult]:
    """Run ``len(seeds)`` episodes in batches of ``batch``; see the module docstring for the metrics.

    The guide is :func:`make_obstacle_guide` of ``guide_kind``, ``form`` and ``margin`` (m), weighted by
    ``policy.noise.signal_rate`` of each action's noise level when ``level_weight="signal"`` (``"none"``:
    unweighted); ``eta`` and ``max_norm`` set the Polyak step."""
    if level_weight not in ("signal", "none"):
        raise ValueError(f"level_weight must be 'signal' or 'none', got {level_weight!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if method != "expert" and policy is None:
        raise ValueError(f"method {method!r} needs a policy checkpoint")
    opts = dict(speed=obstacle_speed, eta=eta, form=form, margin=margin, record=record, arm_check=arm_check,
                sampler_seed=sampler_seed, gradient=gradient, max_norm=max_norm, guide_kind=guide_kind,
                level_weight=level_weight)
    out: list[EpisodeResult] = []
    for i in range(0, len(seeds), batch):
        out += _run_batch(method, policy, seeds[i : i + batch], obstacle, **opts)
    return out


def _run_batch(method, policy, seeds, obstacle, *, speed, eta, form, margin, record, arm_check, sampler_seed,
               gradient, max_norm, guide_kind, level_weight):
    B = len(seeds)
    envs = [ReachObstacleEnv(obstacle, obstacle_speed=speed) for _ in range(B)]
    if policy is not None:
        check_policy_for_env(policy, envs[0])
    res = [EpisodeResult(method, obstacle, s) for s in seeds]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, seeds, strict=True)])
    guided = method in ("radp", "guided-dp") and obstacle != "none"
    weight = policy.noise.signal_rate if (level_weight == "signal" and policy is not None) else None
    guide = make_obstacle_guide(B, envs[0].dt, form, margin, guide_kind, weight) if guided else None
    sampler = None
    if method != "expert":
        name = {"radp": "radp", "radp-unguided": "radp", "guided-dp": "guided-dp" if guided else "dp", "dp": "dp"}
        sampler = make_sampler(name[method], policy, guide=guide, step=GuidanceStepConfig(eta=eta, max_norm=max_norm),
                               seed=sampler_seed, gradient=gradient)
    active = np.ones(B, dtype=bool)
    prev = np.stack([env.tcp for env in envs])
    ticks: list[float] = []
    try:
        if sampler is not None:
            sampler.reset(torch.as_tensor(obs, dtype=torch.float32))
    except Exception as e:  # noqa: BLE001
        for r in res:
            r.failure = f"error: {type(e).__name__}: {e}"
        return res
    for _t in range(envs[0].max_episode_steps):
        if guide is not None:
            update_obstacle_guide(guide, guide_kind, envs, obs)
        t0 = time.perf_counter()
        try:
            if sampler is None:
                actions = np.stack([expert_target(o) for o in obs])
            else:
                actions = sampler.step(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        except Exception as e:  # noqa: BLE001 - record and move on
            for i in np.flatnonzero(active):
                res[i].failure = f"error: {type(e).__name__}: {e}"
            break
        ticks.append((time.perf_counter() - t0) * 1e3)
        for i in np.flatnonzero(active):
            r, env = res[i], envs[i]
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    o, _, term, trunc, info = env.step(actions[i])
            except Exception as e:  # noqa: BLE001
                r.failure, active[i] = f"error: {type(e).__name__}: {e}", False
                continue
            obs[i] = o
            tcp = o[:3]
            r.steps += 1
            r.path_length += float(np.linalg.norm(tcp - prev[i]))
            prev[i] = tcp
            r.collision_steps += int(info["collision"])
            r.min_clearance = min(r.min_clearance, info["clearance"])
            if record:
                r.trajectory.append([*tcp.tolist(), *(info["obstacle"]["center"].tolist() if info["obstacle"] else [])])
            if arm_check and info["obstacle"] is not None:
                ob = info["obstacle"]
                c = arm_clearance(_arm_points(env), _ARM_RADII, ob["center"].reshape(1, 3), [ob["radius"]])
                if not c.error:
                    r.arm_collision_steps += int(c.collision)
                    r.min_arm_clearance = min(r.min_arm_clearance, c.distance)
            if term or trunc:
                r.goal_reached = bool(info["success"])
                active[i] = False
        if not active.any():
            break
    for r in res:
        if r.failure:
            continue
        r.success = r.goal_reached and r.collision_steps == 0
        r.failure = "" if r.success else ("collision" if r.collision_steps else "goal missed")
        r.tick_ms = float(np.median(ticks)) if ticks else 0.0
        r.tick_ms_mean = float(np.mean(ticks)) if ticks else 0.0  # includes DP's replans
    return res


def summarize(results: list[EpisodeResult]) -> dict:
    """Aggregate metrics with 95 % Wilson intervals."""
    n = len(results)
    k = sum(r.success for r in results)
    lo, hi = wilson(k, n)

    def mean(xs):
        xs = [x for x in xs if math.isfinite(x)]
        return float(np.mean(xs)) if xs else float("nan")

    return {
        "episodes": n,
        "success": k / n if n else float("nan"),
        "success_ci95": [lo, hi],
        "collision_failures": sum(r.failure == "collision" for r in results) / max(n, 1),
        "goal_missed_failures": sum(r.failure == "goal missed" for r in results) / max(n, 1),
        "error_failures": sum(r.failure.startswith("error") for r in results) / max(n, 1),
        "collided_episodes": sum(r.collision_steps > 0 for r in results) / max(n, 1),
        "arm_collided_episodes": sum(r.arm_collision_steps > 0 for r in results) / max(n, 1),
        "mean_collision_steps": mean([r.collision_steps for r in results]),
        "mean_arm_collision_steps": mean([r.arm_collision_steps for r in results]),
        "mean_min_clearance_m": mean([r.min_clearance for r in results]),
        "mean_path_length_m": mean([r.path_length for r in results]),
        "mean_steps": mean([r.steps for r in results]),
        "tick_ms_median": mean([r.tick_ms for r in results]),
    }


def run_eval_cli(args) -> dict:
    """``radp eval``: optional eta/form tuning on validation seeds, then test seeds; writes ``args.out``."""
    import json
    from pathlib import Path

    if args.threads:
        torch.set_num_threads(args.threads)
    policies = {}
    for m in args.methods:
        if m in ("radp", "radp-unguided"):
            policies[m] = Policy.from_pretrained(args.radp_checkpoint)
        elif m in ("guided-dp", "dp"):
            policies[m] = Policy.from_pretrained(args.dp_checkpoint)
        elif m == "expert":
            policies[m] = None
        else:
            raise ValueError(f"unknown method {m!r}; choose from {METHODS}")
    settings = {m: {"eta": args.eta_radp if m.startswith("radp") else args.eta_dp, "form": args.repel_form,
                    "guide": args.guide} for m in args.methods}
    tuning = {}
    etas = tuple(args.tune_etas)
    guides = tuple(args.tune_guides) or (args.guide,)
    if etas:
        val_seeds = list(range(args.val_episodes))
        for m in args.methods:
            if m not in ("radp", "guided-dp"):
                continue
            scores = {}
            for kind_g in guides:
                for form in args.tune_forms:
                    for eta in etas:
                        s = [summarize(run_episodes(m, policies[m], val_seeds, kind, args.obstacle_speed, eta, form,
                                                    batch=args.batch, arm_check=False, guide_kind=kind_g,
                                                    level_weight=args.level_weight))["success"]
                             for kind in ("static", "dynamic")]
                        scores[f"{kind_g}/{form}/eta={eta}"] = s
                        print(f"[tune] {m} {kind_g} {form} eta={eta}: static {s[0]:.2f} dynamic {s[1]:.2f}", flush=True)
            # best summed success; ties go to the smaller eta, then to the earlier guide/form in the grid
            order = {k: i for i, k in enumerate(scores)}
            best = max(scores, key=lambda k: (sum(scores[k]), -float(k.split("=")[1]), -order[k]))
            kind_g, form, eta = best.split("/")
            settings[m] = {"eta": float(eta.split("=")[1]), "form": form, "guide": kind_g}
            tuning[m] = {"validation_seeds": [0, args.val_episodes - 1], "scores_static_dynamic": scores,
                         "chosen": settings[m]}
    test_seeds = list(range(args.seed, args.seed + args.episodes))
    summary: dict = {"test_seeds": [args.seed, args.seed + args.episodes - 1], "obstacle_speed": args.obstacle_speed,
                     "level_weight": args.level_weight,
                     "settings": settings, "tuning": tuning, "results": {}}
    episodes = []
    for m in args.methods:
        for kind in args.obstacles:
            rs = run_episodes(m, policies[m], test_seeds, kind, args.obstacle_speed, settings[m]["eta"],
                              settings[m]["form"], batch=args.batch, guide_kind=settings[m]["guide"],
                              level_weight=args.level_weight)
            summary["results"][f"{m}/{kind}"] = summarize(rs)
            s = summary["results"][f"{m}/{kind}"]
            print(f"[test] {m:<14}{kind:<9} success {s['success']:.2f} {s['success_ci95']} "
                  f"collided {s['collided_episodes']:.2f}", flush=True)
            episodes += [{k: v for k, v in asdict(r).items() if k != "trajectory"} for r in rs]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**summary, "episodes": episodes}, indent=1, default=float) + "\n")
    return summary
