"""The ``radp`` command line: ``radp collect``, ``radp export-dataset``, ``radp train``, ``radp eval`` (``radp CMD
--help`` for options).

Each subcommand's flags are the fields of one dataclass (tyro): ``radp eval`` is
:class:`radp_bench.evaluate.EvalConfig` itself, nested configs as dotted flags (``--radp.guide.avoid.arm.weight 3``;
an optional component is switched with its subcommand, ``radp.guide.avoid.smooth:smooth-config`` on,
``...:none`` off), so flags and config cannot drift apart. ``radp eval --preset NAME`` and ``--config FILE``
(TOML or JSON, the schema of the saved ``"config"``) set the defaults that the other flags then override.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Literal

import tyro

from radp_bench.evaluate import EvalConfig
from radp_core.atomic import check_writable, recover
from radp_core.training import TrainConfig
from radp_guide._checks import check_fields

__all__ = ["main", "CollectArgs", "ExportArgs", "TrainArgs", "EvalConfig"]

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
    overwrite: bool = False
    """replace --out if it holds a dataset (a folder of other files is never replaced)"""
    format: Literal["zarr", "lerobot"] = "zarr"
    """zarr (radp's layout) or lerobot (a LeRobotDataset v3 folder: parquet + meta JSONs)"""

    def __post_init__(self) -> None:  # every option checked before any episode is collected
        check_fields(self)
        from radp_bench.data import check_output
        from radp_bench.task import get_task

        _option(get_task, "--task", self.task)
        if self.n_episodes < 1:
            raise ValueError(f"--n-episodes must be >= 1, got {self.n_episodes}")
        if self.episode_len < 2:
            raise ValueError(f"--episode-len must be >= 2 steps, got {self.episode_len}")
        _option(check_output, "--out", self.out, self.overwrite)
        check_writable(self.out, "--out")


@dataclass
class ExportArgs:
    """Convert demonstrations between radp's zarr and a LeRobotDataset v3 folder (either way)."""

    data: Path
    """source dataset (zarr or LeRobotDataset v3 folder)"""
    out: Path
    """output dataset folder"""
    format: Literal["lerobot", "zarr"] = "lerobot"
    task: str | None = None
    """the registered task of a LeRobot dataset radp did not write (its features are mapped to this task's
    observation parts); radp's own datasets name their task"""
    overwrite: bool = False
    """replace --out if it holds a dataset"""

    def __post_init__(self) -> None:
        check_fields(self)
        from radp_bench.data import check_output
        from radp_bench.task import get_task

        if self.task is not None:
            _option(get_task, "--task", self.task)
        recover(self.data)
        if not self.data.exists():
            raise ValueError(f"--data: dataset {str(self.data)!r} does not exist")
        _option(check_output, "--out", self.out, self.overwrite)
        check_writable(self.out, "--out")


def _option(check, flag: str, *args):
    """Run a validation, prefixing its ``ValueError`` with the CLI option it is about."""
    try:
        return check(*args)
    except ValueError as e:
        raise ValueError(f"{flag}: {e}") from None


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
    mix_ratio: float = 0.6
    """radp: probability of independent per-action levels in a training batch (else the queue's staircase; the
    paper's Table III, best 0.6)"""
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
    snapshot_every: int = _TRAIN_DEFAULTS["snapshot_every"]
    """steps between EMA policies kept in OUT/snapshots/step_NNNNNN, for periodic evaluation (0 = none)"""
    resume: bool = False
    threads: int = 0
    """torch CPU threads (0 = torch's default)"""
    log: Literal["csv", "tensorboard", "wandb"] = "csv"
    """metrics also to TensorBoard (OUT/tensorboard) or wandb (extras radp[tensorboard] / radp[wandb]);
    metrics.csv is always written"""

    def __post_init__(self) -> None:  # every option checked before the dataset is read or a step is taken
        check_fields(self)
        from radp_bench.task import get_task
        from radp_core import Policy, ScheduleConfig, UNetConfig

        _option(get_task, "--task", self.task)
        recover(self.data)  # a collect killed between its two renames: the previous dataset back in place
        if not self.data.exists():
            raise ValueError(f"--data: dataset {str(self.data)!r} does not exist (run `radp collect --out "
                             f"{self.data}` first)")
        for flag, v, low in (("--horizon", self.horizon, 1), ("--n-obs-steps", self.n_obs_steps, 1),
                             ("--num-train-steps", self.num_train_steps, 1), ("--threads", self.threads, 0)):
            if v < low:
                raise ValueError(f"{flag} must be >= {low}, got {v}")
        _option(lambda: ScheduleConfig(num_train_steps=self.num_train_steps).check_horizon(self.horizon),
                "--num-train-steps")
        _option(lambda: UNetConfig(down_dims=self.down_dims).check_horizon(self.horizon), "--down-dims")
        _option(self.train_config, "--steps/--batch-size/--lr/--checkpoint-every/--snapshot-every")
        if not (isinstance(self.mix_ratio, float | int) and 0.0 <= self.mix_ratio <= 1.0):
            raise ValueError(f"--mix-ratio must be a probability in [0, 1], got {self.mix_ratio}")
        if self.method == "dp" and self.mix_ratio != 0.6:
            raise ValueError("--mix-ratio applies to --method radp (DP trains with one shared level per sequence)")
        if self.out.exists() and not self.out.is_dir():
            raise ValueError(f"--out: {str(self.out)!r} exists and is not a folder")
        check_writable(self.out / "metrics.csv", "--out")
        if self.export is not None:
            _option(Policy.check_save_target, "--export", self.export)
            check_writable(self.export, "--export")
        if self.resume and not (self.out / "train_state" / "state.safetensors").is_file():
            raise ValueError(f"--resume: {str(self.out)!r} has no train_state/state.safetensors to resume from")

    def policy_config(self, obs_dim: int, action_dim: int, low, high, task: str):
        """The :class:`~radp_core.PolicyConfig` these options train (dims and bounds from the data and the env)."""
        from radp_core import PolicyConfig

        return PolicyConfig(obs_dim=obs_dim, action_dim=action_dim, horizon=self.horizon,
                            n_obs_steps=self.n_obs_steps, noise_levels="mixed" if self.method == "radp" else "shared",
                            mix_ratio=float(self.mix_ratio), prediction=self.prediction,
                            action_low=tuple(low), action_high=tuple(high), task=task)

    def train_config(self) -> TrainConfig:
        return TrainConfig(steps=self.steps, batch_size=self.batch_size, lr=self.lr, seed=self.seed,
                           out_dir=str(self.out), resume=self.resume, checkpoint_every=self.checkpoint_every,
                           snapshot_every=self.snapshot_every, log=self.log)


def collect_cmd(args: CollectArgs) -> None:
    from radp_bench.data import collect_demos

    path = collect_demos(args.out, args.n_episodes, args.episode_len, args.seed, task=args.task,
                         overwrite=args.overwrite, format=args.format)
    print(f"wrote {args.n_episodes} demonstrations to {path} ({args.format})")


def export_cmd(args: ExportArgs) -> None:
    from radp_bench.data import convert_dataset, load_demos

    path = convert_dataset(args.data, args.out, args.format, task=args.task, overwrite=args.overwrite)
    _, _, ends = load_demos(path, args.task)
    print(f"wrote {len(ends)} episodes, {int(ends[-1])} frames to {path} ({args.format})")


def train_cmd(args: TrainArgs) -> None:
    import torch

    from radp_bench.data import load_demos
    from radp_bench.task import get_task
    from radp_core import Policy, ScheduleConfig, SequenceDataset, UNetConfig, train

    if args.threads:
        torch.set_num_threads(args.threads)
    task = get_task(args.task)
    obs, act, ends = load_demos(args.data, task.name)
    space = task.make_env().action_space
    pc = args.policy_config(obs.shape[1], act.shape[1], space.low.tolist(), space.high.tolist(), task.name)
    torch.manual_seed(args.seed)  # the initial weights
    unet = UNetConfig(down_dims=args.down_dims, points=task.point_encoder())
    policy = Policy(pc, unet, ScheduleConfig(num_train_steps=args.num_train_steps))
    ds = SequenceDataset(obs, act, ends, args.horizon, args.n_obs_steps)
    policy = train(policy, ds, args.train_config())
    if args.export is not None:
        card = _model_card(policy, args, len(ends), len(obs))
        policy.save_pretrained(args.export, model_card=card)  # atomic, like the run's own policy/
        print(f"exported policy to {args.export}")


def _model_card(policy, args: TrainArgs, episodes: int, frames: int) -> str:
    """The exported checkpoint's README.md: the config summary, the command, the data and the final loss."""
    import csv
    import shlex

    with open(args.out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    last = rows[-1] if rows else {}
    command = "radp " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["train"] else "radp train ..."
    return (policy.default_model_card() + f"\n## Training\n\n```bash\n{command}\n```\n\n"
            f"Data: `{args.data}` ({episodes} demonstrations, {frames} frames). Method {args.method}, "
            f"{args.steps} steps at batch {args.batch_size}, lr {args.lr}, seed {args.seed}; final training loss "
            f"{last.get('loss', 'n/a')} at step {last.get('step', 'n/a')} (`{args.out}/metrics.csv`).\n\n"
            "## Results\n\nEvaluate with `radp eval --radp.checkpoint PATH` (or `--dp.checkpoint`); strict success "
            "and how it is measured: docs/results.md.\n")


def eval_cmd(args: EvalConfig) -> None:
    from radp_bench.evaluate import print_summary, run_eval

    try:
        summary = run_eval(args, progress=sys.stderr.isatty() or bool(__import__("os").environ.get("RADP_PROGRESS")),
                           check=False)  # main() ran args.check()
    except KeyboardInterrupt:
        raise SystemExit(130) from None
    print_summary(summary, args.out)
    broken = [cell for cell, r in summary["results"].items() if r.get("error_failures", 0) == 1.0]
    if broken:  # every episode of a cell raised: a result that would otherwise read as "success 0 %"
        print(f"radp: error: every episode of {broken} ended in an error (see 'failure' in {args.out})",
              file=sys.stderr)
        raise SystemExit(1)


_EVAL_HELP = """Evaluate methods on a task: strict success, failure splits, smoothness; one JSON with every episode.

Without flags it runs the best tested setting (presets scene-v2: RA-DP and Guided-DP, each with its own guide and
sampler). --preset NAME (scene-v2, presets-v2, franka) or --config FILE (TOML or JSON: the "config" object of an
output JSON, or a part of it) set the defaults; every other flag overrides them. --task T alone takes T's preset.
Ctrl-C writes the finished batches to --out; rerun with --resume to continue."""


def _eval_defaults(argv: list[str]) -> tuple[EvalConfig, list[str]]:
    """``--preset``, ``--config`` and ``--task`` read first: the EvalConfig the other flags override."""
    from radp_bench.evaluate import load_config, preset, task_default

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset")
    pre.add_argument("--config")
    pre.add_argument("--task")
    known, rest = pre.parse_known_args(argv)
    if known.preset is not None and known.config is not None:
        raise ValueError("--preset and --config: give one (a config file may start from a preset's saved config)")
    if known.preset is not None:
        base = preset(known.preset)
    elif known.config is not None:
        base = load_config(known.config, None if known.task is None else task_default(known.task))
    else:
        base = task_default(known.task or "reach-v3")
    if known.task is not None:
        rest = ["--task", known.task, *rest]
    return base, rest


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv[:1] == ["eval"]:
            base, rest = _eval_defaults(argv[1:])
            args = tyro.cli(EvalConfig, args=rest, default=base, prog="radp eval", description=_EVAL_HELP,
                            config=(tyro.conf.EnumChoicesFromValues, tyro.conf.CascadeSubcommandArgs))
            args.check()  # checkpoints loaded, each method run two steps: every combination, before any episode
        else:
            args = tyro.extras.subcommand_cli_from_dict(
                {"collect": CollectArgs, "export-dataset": ExportArgs, "train": TrainArgs, "eval": EvalConfig},
                args=argv,
                description="radp: RA-DP on MetaWorld tasks with unseen obstacles (radp eval --help: its own options)",
                config=(tyro.conf.EnumChoicesFromValues,),
            )
            if isinstance(args, EvalConfig):
                args.check()
    except ValueError as e:  # a config's validation (__post_init__, check()): say which option, exit 2 like argparse
        print(f"radp: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    try:
        {CollectArgs: collect_cmd, ExportArgs: export_cmd, TrainArgs: train_cmd,
         EvalConfig: eval_cmd}[type(args)](args)
    except ValueError as e:  # bad input found while working (a corrupt dataset or checkpoint): a message, no trace
        print(f"radp: error: {e}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
