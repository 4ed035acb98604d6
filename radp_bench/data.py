"""Expert demonstrations for reach-v3, stored as a zarr group (the layout of diffusion_policy's replay buffer).

Layout of ``PATH.zarr``::

    data/obs       (T, 6) float32   [tcp xyz, goal xyz], metres
    data/action    (T, 3) float32   absolute tcp target, metres
    meta/episode_ends (E,) int64    exclusive end of each episode in data/*
    attrs: task, n_episodes, episode_len, seed, expert

The expert is MetaWorld's scripted ``SawyerReachV3Policy`` applied to the tcp (its observation's hand slot
holds the tcp), its delta converted to an absolute target ``tcp + delta * action_scale``.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import zarr
from tqdm.auto import tqdm

from radp_bench.envs.reach_obstacle import ReachObstacleEnv

__all__ = ["expert_target", "collect_demos", "load_demos"]

from metaworld.policies import SawyerReachV3Policy  # noqa: E402

_EXPERT = SawyerReachV3Policy()


def expert_target(obs: np.ndarray, action_scale: float = 0.01) -> np.ndarray:
    """obs (6,) [tcp, goal] -> (3,) absolute tcp target from MetaWorld's scripted reach policy."""
    mw_obs = np.zeros(39)
    mw_obs[:3], mw_obs[-3:] = obs[:3], obs[3:6]
    with warnings.catch_warnings():  # the policy warns that its gain saturates; the env clips, as intended
        warnings.simplefilter("ignore")
        delta = _EXPERT.get_action(mw_obs)[:3]
    return obs[:3] + np.clip(delta, -1, 1) * action_scale


def collect_demos(path: str | Path, n_episodes: int = 4000, episode_len: int = 64, seed: int = 0,
                  progress: bool = True) -> Path:
    """Roll out the expert obstacle-free for ``n_episodes`` seeds ``seed .. seed+n-1``; write ``path``."""
    if n_episodes < 1 or episode_len < 2:
        raise ValueError(f"need n_episodes >= 1 and episode_len >= 2, got {n_episodes}, {episode_len}")
    env = ReachObstacleEnv(obstacle="none")
    obs_all = np.zeros((n_episodes * episode_len, 6), np.float32)
    act_all = np.zeros((n_episodes * episode_len, 3), np.float32)
    for e in tqdm(range(n_episodes), desc="collect", disable=not progress, dynamic_ncols=True):
        o, _ = env.reset(seed=seed + e)
        for t in range(episode_len):
            a = expert_target(o, env.action_scale)
            obs_all[e * episode_len + t], act_all[e * episode_len + t] = o, a
            o, *_ = env.step(a)
    ends = np.arange(1, n_episodes + 1, dtype=np.int64) * episode_len
    root = zarr.open_group(str(path), mode="w")
    chunk = min(len(obs_all), 8192)
    root.create_array("data/obs", data=obs_all, chunks=(chunk, 6))
    root.create_array("data/action", data=act_all, chunks=(chunk, 3))
    root.create_array("meta/episode_ends", data=ends)
    root.attrs.update(task="reach-v3", n_episodes=n_episodes, episode_len=episode_len, seed=seed,
                      expert="metaworld.policies.SawyerReachV3Policy on tcp")
    return Path(path)


def load_demos(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a dataset written by :func:`collect_demos`: obs (T, 6), actions (T, 3), episode_ends (E,)."""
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
