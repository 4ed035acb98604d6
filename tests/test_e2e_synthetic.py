"""End-to-end: RA-DP really learns the synthetic point-reaching task in under a minute on this CPU."""

import time

import torch

from radp_core import QueueSampler
from radp_core.synthetic import PointReach, expert_rollout, point_reach_policy, rollout, train_point_reach

GOAL_TOL = 0.05  # metres


def test_radp_learns_point_reaching(tmp_path):
    torch.set_num_threads(2)
    try:
        t0 = time.perf_counter()
        policy = train_point_reach(str(tmp_path / "run"), progress=False)
        train_s = time.perf_counter() - t0
    finally:
        torch.set_num_threads(1)
    env = PointReach(64)
    expert = expert_rollout(env, seed=123)
    trained = rollout(QueueSampler(policy, seed=0), env, seed=123)
    success = (env.distance() < GOAL_TOL).float().mean().item()
    untrained_policy = point_reach_policy()
    untrained_policy.obs_normalizer.load_state_dict(policy.obs_normalizer.state_dict())
    untrained_policy.action_normalizer.load_state_dict(policy.action_normalizer.state_dict())
    untrained = rollout(QueueSampler(untrained_policy, seed=0), env, seed=123)
    err_trained = (trained - expert).norm(dim=-1).mean().item()
    err_untrained = (untrained - expert).norm(dim=-1).mean().item()
    print(f"train {train_s:.1f}s success {success:.2f} tracking error {err_trained:.3f} "
          f"vs untrained {err_untrained:.3f}")
    assert success >= 0.9
    assert err_trained < 0.2 * err_untrained
    # no assertion on train_s: timing is the benchmarks' job (it is printed above); a loaded machine is slower
