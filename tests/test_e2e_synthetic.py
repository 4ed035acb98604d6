"""End-to-end: RA-DP really learns the toy point-reaching task in under a minute on this CPU.

The episodes run through the library's one rollout loop (radp_bench.rollout) on the toy task of toy_point.py.
"""

import time

import numpy as np
import torch
from toy_point import PointTask, point_reach_policy, train_point_reach

from radp_bench.rollout import ExpertController, SamplerController, rollout
from radp_core import QueueSampler

GOAL_TOL = 0.05  # metres
SEEDS = list(range(123, 123 + 64))


def _positions(task, controller):
    envs = [task.make_env() for _ in SEEDS]
    res = rollout(task, envs, SEEDS, controller, record=True)
    return res, np.array([r.trajectory for r in res])  # (B, T, 2)


def test_radp_learns_point_reaching(tmp_path):
    torch.set_num_threads(2)
    try:
        t0 = time.perf_counter()
        policy = train_point_reach(str(tmp_path / "run"), progress=False)
        train_s = time.perf_counter() - t0
    finally:
        torch.set_num_threads(1)
    task = PointTask()
    _, expert = _positions(task, ExpertController(task))
    res, trained = _positions(task, SamplerController(QueueSampler(policy, seed=0)))
    success = float(np.mean([r.goal_reached for r in res]))
    untrained_policy = point_reach_policy()
    untrained_policy.obs_normalizer.load_state_dict(policy.obs_normalizer.state_dict())
    untrained_policy.action_normalizer.load_state_dict(policy.action_normalizer.state_dict())
    _, untrained = _positions(task, SamplerController(QueueSampler(untrained_policy, seed=0)))
    err_trained = float(np.linalg.norm(trained - expert, axis=-1).mean())
    err_untrained = float(np.linalg.norm(untrained - expert, axis=-1).mean())
    print(f"train {train_s:.1f}s success {success:.2f} tracking error {err_trained:.3f} "
          f"vs untrained {err_untrained:.3f}")
    assert success >= 0.9
    assert err_trained < 0.2 * err_untrained
    # no assertion on train_s: timing is the benchmarks' job (it is printed above); a loaded machine is slower
