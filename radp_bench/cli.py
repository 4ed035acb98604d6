"""The ``radp`` command line: ``radp collect``, ``radp train``, ``radp eval`` (``radp CMD --help`` for options).

Each subcommand's flags are the fields of one dataclass (tyro): ``radp eval`` is
:class:`radp_bench.evaluate.EvalConfig` itself, so flags and config cannot drift apart; enum options take their
values (``--guide point+sight``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import tyro

from radp_bench.evaluate import EvalConfig
from radp_core.training import TrainConfig

__all__ = ["main", "CollectArgs", "TrainArgs", "EvalConfig"]

_TRAIN_DEFAULTS = {f.name: f.default for f in fields(TrainConfig)}


@dataclass
class CollectArgs:
    """Collect obstacle-free expert demonstrations of a task into a zarr dataset."""

    task: str = "reach-v3"
    """registered task"""
    out: Path = Path("data/reach-v3.zarr")
    """output dataset folder"""
    n_episodes: int = 4000
    """demonstrations (the paper's count); seeds seed .. seed + n - 1"""
    episode_len: int = 64
    """steps per demonstration (the expert reaches in about 36 and then holds)"""
    seed: int = 0


@dataclass
class TrainArgs:
    """Train an RA-DP (per-action noise) or DP (shared noise) policy on a demonstration dataset."""

    task: str = "reach-v3"
    """registered task (its action bounds go into the checkpoint)"""
    data: Path = Path("data/reach-v3.zarr")
    method: Literal["radp", "dp"] = "radp"
    """radp: mixed per-action noise levels; dp: one shared level per sequence"""
    out: Path = Path("runs/reach-v3-radp")
    """output folder (metrics.csv, train_state/, policy/)"""
    prediction: Literal["sample", "epsilon"] = "epsilon"
    """network target: epsilon (what the shipped checkpoints use; the paper's x0 = sample fails on static obstacles,
    docs/results.md)"""
    export: Path | None = None
    """also copy the final policy here (e.g. checkpoints/reach-v3-radp)"""
    horizon: int = 16
    n_obs_steps: int = 2
    num_train_steps: int = 64
    down_dims: tuple[int, ...] = (64, 128, 256)
    steps: int = _TRAIN_DEFAULTS["steps"]
    batch_size: int = _TRAIN_DEFAULTS["batch_size"]
    lr: float = _TRAIN_DEFAULTS["lr"]
    seed: int = _TRAIN_DEFAULTS["seed"]
    checkpoint_every: int = _TRAIN_DEFAULTS["checkpoint_every"]
    resume: bool = False
    threads: int = 0
    """torch CPU threads (0 = torch's default)"""


def collect_cmd(args: CollectArgs) -> None:
    from radp_bench.data import collect_demos

    path = collect_demos(args.out, args.n_episodes, args.episode_len, args.seed, task=args.task)
    print(f"wrote {args.n_episodes} demonstrations to {path}")


def train_cmd(args: TrainArgs) -> None:
    import shutil

    import torch

    from radp_bench.data import load_demos
    from radp_bench.task import get_task
    from radp_core import Policy, PolicyConfig, ScheduleConfig, SequenceDataset, TrainConfig, UNetConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    task = get_task(args.task)
    obs, act, ends = load_demos(args.data)
    space = task.make_env().action_space
    pc = PolicyConfig(
        obs_dim=obs.shape[1], action_dim=act.shape[1], horizon=args.horizon, n_obs_steps=args.n_obs_steps,
        noise_levels="mixed" if args.method == "radp" else "shared",
        prediction=args.prediction,
        action_low=tuple(space.low.tolist()), action_high=tuple(space.high.tolist()), task=task.name,
    )
    torch.manual_seed(args.seed)  # the initial weights
    policy = Policy(pc, UNetConfig(down_dims=args.down_dims), ScheduleConfig(num_train_steps=args.num_train_steps))
    ds = SequenceDataset(obs, act, ends, args.horizon, args.n_obs_steps)
    tc = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                     out_dir=str(args.out), resume=args.resume, checkpoint_every=args.checkpoint_every)
    train(policy, ds, tc)
    if args.export is not None:
        args.export.mkdir(parents=True, exist_ok=True)
        for name in ("config.json", "model.safetensors"):
            shutil.copy2(args.out / "policy" / name, args.export / name)
        print(f"exported policy to {args.export}")


def eval_cmd(args: EvalConfig) -> None:
    from radp_bench.evaluate import run_eval

    summary = run_eval(args)
    print(json.dumps(summary, indent=2))


def main(argv: list[str] | None = None) -> None:
    try:
        args = tyro.extras.subcommand_cli_from_dict(
            {"collect": CollectArgs, "train": TrainArgs, "eval": EvalConfig}, args=argv,
            description="radp: RA-DP on MetaWorld tasks with unseen obstacles",
            config=(tyro.conf.EnumChoicesFromValues,),
        )
    except ValueError as e:  # a config's validation (__post_init__): say which option, exit 2 like argparse
        raise SystemExit(f"radp: error: {e}") from None
    {CollectArgs: collect_cmd, TrainArgs: train_cmd, EvalConfig: eval_cmd}[type(args)](args)


if __name__ == "__main__":
    main()
