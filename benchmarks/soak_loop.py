"""Soak test of the deployment loop (issue #29): 10,000 ticks of :class:`radp_core.realtime.AsyncControlLoop` with
injected faults, then a sensor that dies for good.

Faults, drawn per call or per tick from a seeded generator (rates below), never more than ``--max-faults`` of one kind
in a row (the loop rides out that many):

- policy calls that raise, plans with NaN actions, slow calls (3 periods: late plans);
- observation reads that raise, or return NaN;
- a guard (the per-tick safety layer) that raises now and then.

Every command the loop sends is checked (finite, inside the bounds), and every injected fault must show in the loop's
own counters (``policy_errors``, ``rejected_plans``, ``read_errors``, ``guard_failures``). After the soak, ``get_obs``
raises forever: the loop must stop with ``RuntimeError`` after holding the last action. Prints a JSON summary; exit 1
if a check fails.

Usage::

    python benchmarks/soak_loop.py                      # 10,000 ticks at a 4 ms period (about 45 s)
    python benchmarks/soak_loop.py --ticks 2000 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch

from radp_core import Policy, PolicyConfig, QueueSampler, ScheduleConfig, UNetConfig
from radp_core.realtime import AsyncControlLoop, Chunker

LO, HI = np.array([-0.5, -0.5, -0.5]), np.array([0.5, 0.5, 0.5])


def _policy() -> Policy:
    torch.manual_seed(0)
    pc = PolicyConfig(obs_dim=6, action_dim=3, horizon=8, n_obs_steps=2, action_low=tuple(LO), action_high=tuple(HI))
    p = Policy(pc, UNetConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16, cond_dim=16, kernel_size=3),
               ScheduleConfig(num_train_steps=32))
    p.obs_normalizer.fit(torch.rand(100, 6) * 2 - 1)
    p.action_normalizer.fit(torch.rand(100, 3) - 0.5)
    return p.eval()


class Injector:
    """Decides each fault with its own stream; keeps a run of one kind at most ``cap`` long."""

    def __init__(self, rates: dict[str, float], cap: int, seed: int):
        self.rates, self.cap = rates, cap
        self.rng = np.random.default_rng(seed)
        self.injected = dict.fromkeys(rates, 0)
        self.run = dict.fromkeys(rates, 0)

    def __call__(self, kind: str) -> bool:
        hit = self.rng.random() < self.rates[kind] and self.run[kind] < self.cap
        self.run[kind] = self.run[kind] + 1 if hit else 0
        self.injected[kind] += int(hit)
        return hit

    def clear(self, *kinds: str) -> None:
        for k in kinds:
            self.run[k] = 0


def _stopped(loop: AsyncControlLoop, ticks: int) -> str | None:
    """The RuntimeError a run ends with, or None if it ran to the end."""
    try:
        loop.run(ticks)
    except RuntimeError as e:
        return str(e)
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--period", type=float, default=0.004, help="seconds per control tick")
    ap.add_argument("--max-faults", type=int, default=2, help="consecutive faults of one kind the loop rides out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the summary here")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    inject = Injector({"policy_error": 0.03, "nan_plan": 0.03, "slow_call": 0.03, "read_fault": 0.01,
                       "guard_error": 0.005}, cap=a.max_faults, seed=a.seed)
    period = a.period

    class Faulty(QueueSampler):
        def step_chunk(self, *args, **kw):
            if inject("policy_error"):
                raise RuntimeError("injected policy fault")
            out = super().step_chunk(*args, **kw)
            if inject("slow_call"):
                time.sleep(3 * period)
            if inject("nan_plan"):
                out = out * float("nan")
            return out

    # the policy call's faults are one stream per call; reads and guard per tick
    state = {"t": 0, "dead": False}
    read_kinds = {"raised": 0, "nan": 0}
    bad_sent = []

    def get_obs():
        if state["dead"]:
            raise OSError("sensor gone")
        state["t"] += 1
        if state["t"] > 1 and inject("read_fault"):  # not the episode's first read: that one must succeed
            kind = "raised" if inject.rng.random() < 0.5 else "nan"
            read_kinds[kind] += 1
            if kind == "raised":
                raise OSError("injected read fault")
            return np.full(6, np.nan)
        return np.sin(0.01 * state["t"] + np.arange(6)) * 0.5

    sent: list[np.ndarray] = []

    def send(action):
        a_ = np.asarray(action, dtype=np.float64)
        if not (np.isfinite(a_).all() and (a_ >= LO).all() and (a_ <= HI).all()):
            bad_sent.append(a_)
        sent.append(a_)

    def guard(action, obs):
        if inject("guard_error"):
            raise RuntimeError("injected guard fault")
        return action

    loop = AsyncControlLoop(Chunker(Faulty(_policy(), seed=a.seed), "queue"), get_obs, send, LO, HI, period=period,
                            delay=1, guard=guard, max_faults=a.max_faults)
    t0 = time.perf_counter()
    st = loop.run(a.ticks)
    soak_s = time.perf_counter() - t0
    # after the soak, the sensor dies for good: the loop must stop, holding its last action
    state["dead"] = True
    n_before = len(sent)
    stopped = _stopped(loop, a.ticks)
    # the second run's reset reads first: a dead sensor at start is refused before anything is sent
    died_at_start = stopped is not None and "could not start" in stopped and len(sent) == n_before
    state["dead"] = False
    calls = {"n": 0}

    def dying():
        calls["n"] += 1
        if calls["n"] > 50:
            raise OSError("sensor gone")
        return np.zeros(6)

    loop2 = AsyncControlLoop(Chunker(QueueSampler(_policy(), seed=a.seed), "queue"), dying, send, LO, HI,
                             period=period, delay=1, max_faults=a.max_faults)
    k0 = len(sent)
    died_mid = _stopped(loop2, a.ticks)
    held = len(sent) > k0 + 1 and np.array_equal(sent[-1], sent[-2])
    s = st.summary()
    inj = inject.injected
    checks = {
        "ticks": st.ticks == a.ticks,
        "invalid_commands_0": st.invalid == 0 and not bad_sent,
        "policy_errors_counted": st.policy_errors == inj["policy_error"],
        "nan_plans_rejected": st.rejected_plans == inj["nan_plan"],
        "read_faults_counted": st.read_errors == inj["read_fault"],
        "guard_faults_counted": st.guard_failures == inj["guard_error"],
        "slow_calls_late": st.late_plans >= inj["slow_call"],
        "dead_sensor_at_start_refused": died_at_start,
        "dead_sensor_mid_run_stops_after_hold": died_mid is not None and "sensor gone" in died_mid and held
        and loop2.stats.read_errors == a.max_faults + 1,
    }
    keys = ("ticks", "invalid_commands", "policy_errors", "rejected_plans", "read_errors", "guard_failures",
            "late_plans", "holds", "calls", "overruns", "jitter_ms_p99")
    out = {"ticks": a.ticks, "period_s": period, "max_faults": a.max_faults, "seconds": round(soak_s, 1),
           "injected": {**inj, "read_fault_kinds": read_kinds}, "loop": {k: s[k] for k in keys},
           "sent_commands": len(sent), "bad_sent": len(bad_sent), "checks": checks}
    print(json.dumps(out, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    sys.exit(0 if all(checks.values()) else 1)


if __name__ == "__main__":
    main()
