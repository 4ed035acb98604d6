import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_policy

from radp_bench.data import collect_demos, load_demos
from radp_bench.envs import ReachObstacleEnv
from radp_bench.envs.reach_obstacle import expert_path
from radp_bench.evaluate import (
    GUIDE_KINDS,
    check_policy_for_env,
    make_obstacle_guide,
    run_episodes,
    summarize,
    update_obstacle_guide,
    wilson,
)
from radp_core import Policy

ROOT = Path(__file__).resolve().parents[1]


def test_collect_and_load_zarr(tmp_path):
    path = collect_demos(tmp_path / "d.zarr", n_episodes=3, episode_len=20, seed=5, progress=False)
    obs, act, ends = load_demos(path)
    assert obs.shape == (60, 6) and act.shape == (60, 3) and ends.tolist() == [20, 40, 60]
    # an absolute target at most one action step (1 cm per axis) away from the tcp
    assert np.abs(act - obs[:, :3]).max() <= 0.01 + 1e-6
    with pytest.raises(ValueError, match="does not exist"):
        load_demos(tmp_path / "missing.zarr")
    (tmp_path / "junk").mkdir()
    with pytest.raises(ValueError, match="not a radp demonstration dataset"):
        load_demos(tmp_path / "junk")


def test_cli_help():
    for args in ([], ["collect"], ["train"], ["eval"]):
        out = subprocess.run([sys.executable, "-m", "radp_bench.cli", *args, "--help"], capture_output=True, text=True)
        assert out.returncode == 0 and "usage" in out.stdout


@pytest.mark.parametrize("name", ["reach-v3-radp", "reach-v3-radp-x0", "reach-v3-dp"])
def test_shipped_checkpoints_load_and_fit_the_env(name):
    d = ROOT / "checkpoints" / name
    policy = Policy.from_pretrained(d)
    check_policy_for_env(policy, ReachObstacleEnv())
    assert policy.config.task == "reach-v3"
    assert sum(f.stat().st_size for f in d.iterdir()) < 20 * 2**20
    assert json.loads((d / "config.json").read_text())["policy"]["noise_levels"] == (
        "shared" if name.endswith("-dp") else "mixed")


def test_checkpoint_for_another_task_is_rejected():
    with pytest.raises(ValueError, match="obs_dim=4"):
        check_policy_for_env(tiny_policy(), ReachObstacleEnv())


class _Broken(torch.nn.Module):
    def forward(self, *a):
        raise RuntimeError("network exploded")


def test_evaluation_records_errors_and_continues():
    policy = tiny_policy(obs_dim=6, action_dim=3)
    policy.model = _Broken()
    rs = run_episodes("radp", policy, [0, 1], "static", batch=2)
    assert [r.failure for r in rs] == ["error: RuntimeError: network exploded"] * 2
    assert summarize(rs)["error_failures"] == 1.0


def test_expert_collides_in_static_episodes_and_metrics_are_consistent():
    rs = run_episodes("expert", None, [0, 1, 2], "static", batch=3)
    s = summarize(rs)
    assert s["collided_episodes"] == 1.0 and s["success"] == 0.0
    assert all(r.collision_steps > 0 and r.min_clearance < 0 and r.path_length > 0.1 for r in rs)
    assert s["arm_collided_episodes"] >= 0.0 and all(np.isfinite(r.min_arm_clearance) for r in rs)
    free = summarize(run_episodes("expert", None, [0, 1], "none", batch=2))
    assert free["success"] == 1.0


def test_wilson_interval():
    lo, hi = wilson(90, 100)
    assert 0.82 < lo < 0.83 and 0.94 < hi < 0.95
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0


@pytest.mark.parametrize("kind", GUIDE_KINDS)
def test_obstacle_guides_charge_the_expert_path_and_not_a_free_one(kind):
    envs = [ReachObstacleEnv("static") for _ in range(2)]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, [0, 1], strict=True)])
    guide = make_obstacle_guide(2, envs[0].dt, kind=kind)
    update_obstacle_guide(guide, kind, envs, obs)
    # the expert's next 16 targets run into the sphere once they are within its margin
    paths = [expert_path(env.tcp, env.goal) for env in envs]
    i = [int(np.argmin(np.linalg.norm(p - env.obstacle_state().center, axis=1))) for p, env in zip(paths, envs,
                                                                                                    strict=True)]
    into = torch.tensor(np.stack([p[j - 8 : j + 8] for p, j in zip(paths, i, strict=True)]), dtype=torch.float32)
    cost = guide(into)
    assert cost.shape == (2,) and bool((cost > 0).all()) and bool(torch.isfinite(cost).all())
    far = into + torch.tensor([0.0, 0.0, 0.3])  # 30 cm above, and above the goal: nothing to avoid
    if kind == "point+sight":
        update_obstacle_guide(guide, kind, envs, obs + np.array([0, 0, 0, 0, 0, 0.3]))
    if kind == "path":
        update_obstacle_guide(guide, kind, envs, obs + np.array([0, 0, 0.3, 0, 0, 0]))
    assert float(guide(far).abs().max()) == 0.0
    with pytest.raises(ValueError, match="guide kind"):
        make_obstacle_guide(2, 0.0125, kind="magnet")


def test_shipped_radp_avoids_a_static_obstacle_it_never_saw():
    """The shipped RA-DP checkpoint with the default guide: unguided it collides, guided it gets around."""
    policy = Policy.from_pretrained(ROOT / "checkpoints" / "reach-v3-radp")
    seeds = [20, 21, 22, 23]
    unguided = summarize(run_episodes("radp-unguided", policy, seeds, "static", batch=4, arm_check=False))
    guided = summarize(run_episodes("radp", policy, seeds, "static", eta=0.5, batch=4, arm_check=False))
    assert unguided["collided_episodes"] == 1.0
    assert guided["success"] >= 0.75 and guided["mean_min_clearance_m"] > 0
