"""Extending radp as a user would: a new guidance term and a new task, each in at most two files.

- The term: ``StayBelow`` below, a subclass of ``radp_guide.Term`` (this file is its only file besides its test).
- The task: ``tests/toy_point.py`` (environment + ``Task`` + ``@register_task``); this file is its test.
Both then work with the library's samplers, rollout loop and evaluation, unchanged.
"""

import numpy as np
import pytest
import torch
from conftest import IdentityDenoiser, tiny_policy
from toy_point import PointTask

from radp_bench.evaluate import RunConfig, run_episodes, summarize
from radp_bench.rollout import SamplerController, rollout
from radp_bench.task import get_task, task_names
from radp_core import QueueSampler
from radp_guide import GuidanceStepConfig, Term


class StayBelow(Term):
    """A toy term: ``(relu(x_axis - limit) / scale)^2`` per step, for trajectories (B, H, D)."""

    slots = ("limit",)

    def __init__(self, limit: float, axis: int = 0, scale: float = 0.1, name=None):
        super().__init__(name)
        self.limit, self.axis, self.scale = float(limit), axis, scale

    def _set(self, key, value):
        self.limit = float(value)

    def _cost(self, traj):
        return (torch.relu(traj[..., self.axis] - self.limit) / self.scale).pow(2)


def test_a_new_task_registers_and_runs_through_evaluation():
    assert "point-reach" in task_names() and isinstance(get_task("point-reach"), PointTask)
    s = summarize(run_episodes("expert", None, [0, 1, 2], run=RunConfig(batch=3), task="point-reach"))
    assert s["success"] == 1.0 and s["mean_steps"] == 40
    policy = tiny_policy(obs_dim=4, action_dim=2, action_low=(-1.5, -1.5), action_high=(1.5, 1.5))
    s = summarize(run_episodes("radp-unguided", policy, [0, 1], run=RunConfig(batch=2), task="point-reach"))
    assert s["episodes"] == 2 and s["error_failures"] == 0.0
    with pytest.raises(ValueError, match="obstacle kinds"):
        run_episodes("expert", None, [0], "static", task="point-reach")


def test_a_new_term_composes_updates_and_guides_a_sampler():
    term = StayBelow(0.0) + 0.5 * StayBelow(0.2, axis=1, name="y_below")
    x = torch.tensor([[[0.1, 0.4], [-0.1, 0.0]]])
    assert term.breakdown(x)["stay_below"].item() == pytest.approx(1.0)
    assert term.breakdown(x)["y_below"].item() == pytest.approx(0.5 * 4.0)
    term.update(limit=1.0)  # both leaves have the slot
    assert float(term(x)) == 0.0
    term.update(limit=0.0)
    torch.autograd.gradcheck(lambda t: StayBelow(0.0)(t), (x.double().requires_grad_(),))

    # guiding RA-DP on the toy task: the planned points are pushed below x = limit
    task = PointTask()
    policy = tiny_policy(obs_dim=4, action_dim=2, action_low=(-1.5, -1.5), action_high=(1.5, 1.5))
    policy.obs_normalizer.fit(torch.rand(100, 4) * 2 - 1)
    policy.action_normalizer.fit(torch.rand(100, 2) * 3 - 1.5)
    policy.model = IdentityDenoiser()
    seeds = list(range(8))

    def xs(guide):
        sampler = QueueSampler(policy, guide=guide, step=GuidanceStepConfig(eta=1.0, max_norm=10.0), seed=0)
        res = rollout(task, [task.make_env() for _ in seeds], seeds, SamplerController(sampler), record=True)
        return np.array([r.trajectory for r in res])[..., 0], sampler

    free, _ = xs(None)
    guided, sampler = xs(StayBelow(0.0))
    assert sampler.stats.guided > 0
    assert np.maximum(guided, 0).mean() < 0.5 * np.maximum(free, 0).mean()
