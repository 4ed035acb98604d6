"""Every MetaWorld v3 task as a radp task (issue #14): registry, seeding, expert, errors, data collection."""

import gymnasium as gym
import numpy as np
import pytest

from radp_bench.data import collect_demos, load_demos
from radp_bench.rollout import ExpertController, rollout
from radp_bench.task import get_task, task_names


def test_all_fifty_tasks_are_registered_with_their_layout():
    names = [t for t in task_names() if t.startswith("mw-") and not t.startswith("mw-pc-")
             and t != "mw-pick-place-obstacles"]
    assert len(names) == 50 and "mw-button-press-v3" in names
    env = gym.make("radp/MetaWorld-v0", task_name="drawer-open-v3").unwrapped
    obs, _ = env.reset(seed=3)
    assert obs.shape == (39,) and env.action_space.shape == (4,)
    t = get_task("mw-drawer-open-v3")
    assert t.part(obs, "ee").shape == (3,) and t.part(obs, "goal").shape == (3,)


@pytest.mark.parametrize("name", ["mw-button-press-v3", "mw-drawer-open-v3"])
def test_metaworlds_expert_succeeds_and_episodes_end_at_success(name):
    t = get_task(name)
    rs = rollout(t, [t.make_env() for _ in range(3)], [0, 1, 2], ExpertController(t))
    assert all(r.goal_reached for r in rs) and all(r.steps < 500 for r in rs)


def test_seeds_give_their_own_reproducible_scene():
    t = get_task("mw-button-press-v3")
    a, b = t.make_env(), t.make_env()
    np.testing.assert_array_equal(a.reset(seed=7)[0], b.reset(seed=7)[0])
    assert not np.allclose(a.reset(seed=7)[0][36:], a.reset(seed=8)[0][36:])  # another goal


def test_bad_input_is_a_value_error_naming_it():
    env = get_task("mw-button-press-v3").make_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="task_name"):
        gym.make("radp/MetaWorld-v0", task_name="no-such-task-v3")
    with pytest.raises(ValueError, match="obstacle kinds"):
        get_task("mw-button-press-v3").make_env("static")


def test_collect_writes_metaworld_demonstrations(tmp_path):
    p = collect_demos(tmp_path / "bp.zarr", n_episodes=2, episode_len=30, seed=0, progress=False,
                      task="mw-button-press-v3")
    obs, act, ends = load_demos(p)
    assert obs.shape == (60, 39) and act.shape == (60, 4) and ends.tolist() == [30, 60]
    assert np.abs(act).max() <= 1.0 + 1e-6
