"""Aggregate metrics of a list of episodes: success rates with 95 % Wilson intervals, failure splits, smoothness
ratios to the expert, and the compact table ``radp eval`` prints."""

from __future__ import annotations

import math

import numpy as np

from radp_bench.rollout import EpisodeResult

__all__ = ["wilson", "summarize", "table", "json_safe"]


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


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
        "call_ms": mean([r.call_ms for r in results]),
        "shield_step_fraction": sum(r.shield_steps for r in results) / max(1, sum(r.steps for r in results)),
    }


def json_safe(value):
    """``value`` with every non-finite float (NaN, inf) replaced by None, recursively: strict JSON parsers reject
    bare ``NaN``."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def table(results: dict[str, dict]) -> str:
    """A compact text table of ``{"method/obstacle": summarize(...)}``: strict success with its interval, the
    failure split, tcp success, jerk and path ratios to the expert."""
    head = f"{'method/obstacle':<28}{'strict':>8} {'95% CI':<13}{'tcp':>6}{'arm':>6}{'missed':>7}{'success':>8}" \
           f"{'jerk':>7}{'path':>7}"
    lines = [head, "-" * len(head)]

    def x(v):
        return f"{v:6.2f}x" if math.isfinite(v) else "     - "

    for name, s in results.items():
        lo, hi = s["strict_success_ci95"]
        lines.append(f"{name:<28}{s['strict_success']:>8.1%} [{lo:.2f}-{hi:.2f}]{s['strict_tcp_collision']:>6.1%}"
                     f"{s['strict_arm_collision']:>6.1%}{s['strict_goal_missed']:>7.1%}{s['success']:>8.1%}"
                     f"{x(s['jerk_ratio_to_expert'])}{x(s['path_ratio_to_expert'])}")
    return "\n".join(lines)
