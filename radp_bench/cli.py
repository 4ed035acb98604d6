"""The ``radp`` command line: ``radp collect``, ``radp train``, ``radp eval`` (``radp CMD --help`` for options)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

__all__ = ["main", "CollectArgs", "TrainArgs", "EvalArgs"]


@dataclass
class CollectArgs:
    """Collect obstacle-free expert demonstrations of reach-v3 into a zarr dataset."""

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

    data: Path = Path("data/reach-v3.zarr")
    method: Literal["radp", "dp"] = "radp"
    """radp: mixed per-action levels + x0 loss; dp: one shared level + the standard eps loss"""
    out: Path = Path("runs/reach-v3-radp")
    """output folder (metrics.csv, train_state/, policy/)"""
    prediction: Literal["auto", "sample", "epsilon"] = "auto"
    """network target; auto: x0 (sample) for radp as in the paper, eps for dp"""
    export: Path | None = None
    """also copy the final policy here (e.g. checkpoints/reach-v3-radp)"""
    horizon: int = 16
    n_obs_steps: int = 2
    num_train_steps: int = 64
    down_dims: tuple[int, ...] = (64, 128, 256)
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0
    checkpoint_every: int = 500
    resume: bool = False
    threads: int = 0
    """torch CPU threads (0 = torch's default)"""


@dataclass
class EvalArgs:
    """Evaluate samplers on radp/ReachObstacle-v0 and write a JSON of per-episode and aggregate metrics."""

    radp_checkpoint: Path = Path("checkpoints/reach-v3-radp")
    dp_checkpoint: Path = Path("checkpoints/reach-v3-dp")
    methods: tuple[str, ...] = ("radp", "guided-dp")
    """any of radp (guided queue), guided-dp, dp (unguided), radp-unguided, expert"""
    obstacles: tuple[str, ...] = ("none", "static", "dynamic")
    episodes: int = 100
    seed: int = 10_000
    """first test seed (validation seeds used for tuning start at 0)"""
    obstacle_speed: float = 0.3
    eta_radp: float = 1.0
    eta_dp: float = 1.0
    repel_form: Literal["metric", "sigmoid"] = "metric"
    guide: Literal["point", "point+sight", "path", "point+swept"] = "point+sight"
    """obstacle guide, see radp_bench.evaluate.make_obstacle_guide (the same for every method)"""
    level_weight: Literal["signal", "none"] = "signal"
    """weight each action's guidance cost by sqrt(alpha_bar) of its noise level (uniform, so inert, for DP)"""
    batch: int = 50
    """environments simulated in lock-step (the samplers are batched)"""
    out: Path = Path("runs/eval.json")
    threads: int = 0
    tune_etas: tuple[float, ...] = ()
    """if given, pick eta (and the Repel form) per guided method by success on validation seeds first"""
    tune_forms: tuple[str, ...] = ("metric",)
    tune_guides: tuple[str, ...] = ()
    """if given with tune_etas, the guide kind is tuned too (else --guide is used)"""
    val_episodes: int = 20
    """validation seeds 0 .. val_episodes-1 (disjoint from the test seeds)"""


def collect_cmd(args: CollectArgs) -> None:
    from radp_bench.data import collect_demos

    path = collect_demos(args.out, args.n_episodes, args.episode_len, args.seed)
    print(f"wrote {args.n_episodes} demonstrations to {path}")


def train_cmd(args: TrainArgs) -> None:
    import shutil

    import torch

    from radp_bench.data import load_demos
    from radp_bench.envs.reach_obstacle import ReachObstacleEnv
    from radp_core import Policy, PolicyConfig, ScheduleConfig, SequenceDataset, TrainConfig, UNetConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    obs, act, ends = load_demos(args.data)
    space = ReachObstacleEnv().action_space
    pc = PolicyConfig(
        obs_dim=obs.shape[1], action_dim=act.shape[1], horizon=args.horizon, n_obs_steps=args.n_obs_steps,
        noise_levels="mixed" if args.method == "radp" else "shared",
        prediction=args.prediction if args.prediction != "auto" else ("sample" if args.method == "radp" else "epsilon"),
        action_low=tuple(space.low.tolist()), action_high=tuple(space.high.tolist()), task="reach-v3",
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


def eval_cmd(args: EvalArgs) -> None:
    from radp_bench.evaluate import run_eval_cli

    summary = run_eval_cli(args)
    print(json.dumps(summary, indent=2))


def main(argv: list[str] | None = None) -> None:
    args = tyro.extras.subcommand_cli_from_dict(
        {"collect": CollectArgs, "train": TrainArgs, "eval": EvalArgs}, args=argv,
        description="radp: RA-DP on MetaWorld reach with unseen obstacles",
    )
    {CollectArgs: collect_cmd, TrainArgs: train_cmd, EvalArgs: eval_cmd}[type(args)](args)


if __name__ == "__main__":
    main()
