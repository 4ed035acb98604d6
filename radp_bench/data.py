"""Expert demonstrations of a task, stored as a zarr group (the layout of diffusion_policy's replay buffer).

Layout of ``PATH.zarr``::

    data/obs       (T, Do) float32  the task's observations (reach-v3: [tcp xyz, goal xyz], metres)
    data/action    (T, D) float32   the expert's actions (reach-v3: absolute tcp target, metres)
    meta/episode_ends (E,) int64    exclusive end of each episode in data/*
    attrs: task, n_episodes, episode_len, seed, expert

The reach-v3 expert is MetaWorld's scripted ``SawyerReachV3Policy`` applied to the tcp (its observation's hand
slot holds the tcp), its delta converted to an absolute target ``tcp + delta * action_scale``
(:func:`radp_bench.envs.reach_obstacle.expert_target`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr
from tqdm.auto import tqdm

from radp_bench.envs.reach_obstacle import expert_target
from radp_bench.task import get_task

__all__ = ["expert_target", "collect_demos", "load_demos"]


def collect_demos(path: str | Path, n_episodes: int = 4000, episode_len: int = 64, seed: int = 0,
                  progress: bool = True, task: str = "reach-v3") -> Path:
    """Roll out the task's expert obstacle-free for ``n_episodes`` seeds ``seed .. seed+n-1``; write ``path``."""
    if n_episodes < 1 or episode_len < 2:
        raise ValueError(f"need n_episodes >= 1 and episode_len >= 2, got {n_episodes}, {episode_len}")
    spec = get_task(task)
    env = spec.make_env("none")
    Do, D = env.observation_space.shape[0], env.action_space.shape[0]
    obs_all = np.zeros((n_episodes * episode_len, Do), np.float32)
    act_all = np.zeros((n_episodes * episode_len, D), np.float32)
    for e in tqdm(range(n_episodes), desc="collect", disable=not progress, dynamic_ncols=True):
        o, _ = env.reset(seed=seed + e)
        for t in range(episode_len):
            a = spec.expert(o[None])[0]
            obs_all[e * episode_len + t], act_all[e * episode_len + t] = o, a
            o, *_ = env.step(a)
    ends = np.arange(1, n_episodes + 1, dtype=np.int64) * episode_len
    root = zarr.open_group(str(path), mode="w")
    chunk = min(len(obs_all), 8192)
    root.create_array("data/obs", data=obs_all, chunks=(chunk, Do))
    root.create_array("data/action", data=act_all, chunks=(chunk, D))
    root.create_array("meta/episode_ends", data=ends)
    root.attrs.update(task=spec.name, n_episodes=n_episodes, episode_len=episode_len, seed=seed,
                      expert=f"{type(spec).__name__}.expert")
    return Path(path)


def load_demos(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a dataset written by :func:`collect_demos`: obs (T, Do), actions (T, D), episode_ends (E,)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"dataset path {str(p)!r} does not exist (run `radp collect --out {p}` first)")
    try:
        root = zarr.open_group(str(p), mode="r")
        obs, act = np.asarray(root["data/obs"]), np.asarray(root["data/action"])
        ends = np.asarray(root["meta/episode_ends"])
    except Exception as e:  # noqa: BLE001 - any zarr failure is a bad dataset path for the user
        raise ValueError(f"{str(p)!r} is not a radp demonstration dataset: {e}") from None
    return obs, act, ends
