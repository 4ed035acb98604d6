"""Training with per-action noise levels (RA-DP, Section III-B) or one shared level (DP).

Per batch, noise levels ``k`` (B, H) in 1..K are drawn by :func:`sample_levels`:

- ``"mixed"`` (RA-DP): with probability ``mix_ratio`` a sequence gets independent levels per action,
  otherwise the staircase ``tau, 2 tau, ..., K`` that the queue sampler feeds the network at every tick.
- ``"shared"`` (DP): one level per sequence, the standard DDPM objective.

Loss: MSE on the network's target, x0 for ``prediction="sample"`` (paper Eq. 3) or eps for ``"epsilon"``.
Optimiser AdamW, linear warm-up then cosine decay, EMA of the weights (the EMA is what gets saved), seeded.

Distributed: run the same script under ``torchrun --nproc_per_node N``; :func:`train` picks up
``WORLD_SIZE``/``RANK`` from the environment, initialises ``gloo`` (CPU) or ``nccl`` (CUDA), wraps the network
in DistributedDataParallel and gives each rank its own data stream; rank 0 logs and writes checkpoints.

Outputs in ``out_dir``: ``metrics.csv`` (step, loss, lr, seconds; each row flushed when logged; also sent to
TensorBoard or wandb with ``TrainConfig.log``),
``policy/`` (EMA weights, :meth:`Policy.from_pretrained` format, saved atomically) and
``train_state/state.safetensors``: ONE file holding raw and EMA weights, optimiser and LR-scheduler state, the
RNG states of every rank, and as JSON metadata the step, the running loss and both configs; it is replaced
atomically, so a crash at any moment leaves the previous checkpoint or the new one. ``resume=True`` continues
from it (bit-identical to an uninterrupted run on the same machine), after checking that the policy and
training settings match, and trims ``metrics.csv`` back to the resumed step (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import io
import json
import math
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from safetensors.torch import save as save_bytes
from torch.nn.parallel import DistributedDataParallel
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm.auto import tqdm

from radp_core.atomic import fault, locked, write_bytes, write_text
from radp_core.config_io import to_json_object
from radp_core.policy import Policy
from radp_guide._checks import check_fields

__all__ = ["TrainConfig", "SequenceDataset", "sample_levels", "train"]

#: the metrics sinks of TrainConfig.log and the package each one needs (csv: none)
_LOGGERS = {"csv": "", "tensorboard": "tensorboard", "wandb": "wandb"}

#: rank r of a run with seed s draws from generator seed ``s * _RANK_SEED_STRIDE + r`` (a prime, so the
#: streams of different (seed, rank) pairs never coincide for fewer than that many ranks)
_RANK_SEED_STRIDE = 1009


@dataclass
class TrainConfig:
    """Optimisation settings.

    Attributes:
        steps: optimiser steps (total, across a resume).
        batch_size: sequences per step and per rank.
        lr: peak learning rate; weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps before the cosine decay to 0.
        ema_decay: EMA decay per step (saved weights are the EMA).
        grad_clip: max gradient norm.
        seed: seeds weights, data order and noise.
        log_every: steps between metrics rows; checkpoint_every: steps between checkpoints (0 = only at end).
        snapshot_every: steps between exported EMA policies kept in ``out_dir/snapshots/step_NNNNNN`` (0 = none):
            for evaluating a run periodically, as the paper does (MetaWorld, Table I).
        out_dir: output folder; resume: continue from ``out_dir/train_state`` if it exists.
        device: ``"cpu"``, ``"cuda"`` or ``"auto"``.
        progress: show a tqdm progress bar (rank 0).
        log: where the metrics rows also go: ``"csv"`` (only ``metrics.csv``, the default), ``"tensorboard"``
            (event files in ``out_dir/tensorboard``; the ``tensorboard`` package, ``pip install 'radp[tensorboard]'``)
            or ``"wandb"`` (a Weights & Biases run in ``out_dir``, resumed with the training; ``pip install
            'radp[wandb]'``; ``WANDB_MODE=offline`` without network). ``metrics.csv`` is always written.
    """

    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_decay: float = 0.995
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 1000
    snapshot_every: int = 0
    out_dir: str = "runs/train"
    resume: bool = False
    device: str = "auto"
    progress: bool = True
    log: str = "csv"

    def __post_init__(self) -> None:
        check_fields(self)
        if self.log not in _LOGGERS:
            raise ValueError(f"log must be one of {sorted(_LOGGERS)}, got {self.log!r}")
        if _LOGGERS[self.log] and importlib.util.find_spec(_LOGGERS[self.log]) is None:
            raise ValueError(f"log={self.log!r} needs the {_LOGGERS[self.log]!r} package, which is not installed: "
                             f"pip install 'radp[{self.log}]' (or use log='csv')")
        for name in ("steps", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup_steps < 0 or self.checkpoint_every < 0 or self.snapshot_every < 0:
            raise ValueError("warmup_steps, checkpoint_every and snapshot_every must be >= 0")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive finite number, got {self.lr}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.device not in ("cpu", "cuda", "auto"):
            raise ValueError(f"device must be 'cpu', 'cuda' or 'auto', got {self.device!r}")


class SequenceDataset:
    """Training windows cut from episodes.

    Args:
        obs: (T, Do) observations of all episodes concatenated (environment units).
        actions: (T, D) actions, ``actions[t]`` taken after ``obs[t]`` (environment units).
        episode_ends: (E,) exclusive end index of each episode in the concatenation (increasing, last = T).
        horizon: H; n_obs_steps: N.

    Sample t gives observations ``obs[t-N+1 .. t]`` and actions ``actions[t .. t+H-1]``, both padded by
    repeating the first/last element of the episode.
    """

    def __init__(self, obs, actions, episode_ends, horizon: int, n_obs_steps: int):
        obs = np.asarray(obs, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        ends = np.asarray(episode_ends, dtype=np.int64)
        if obs.ndim != 2 or actions.ndim != 2 or obs.shape[0] != actions.shape[0]:
            raise ValueError(
                f"obs must be (T, Do) and actions (T, D) with the same T; got {obs.shape} and {actions.shape}"
            )
        if ends.ndim != 1 or ends.size == 0 or ends[-1] != obs.shape[0] or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
            raise ValueError(f"episode_ends must be increasing positive ends with the last = T={obs.shape[0]}")
        if not (np.isfinite(obs).all() and np.isfinite(actions).all()):
            raise ValueError("dataset obs/actions contain NaN or inf")
        starts = np.concatenate([[0], ends[:-1]])
        t = np.arange(obs.shape[0])
        ep = np.searchsorted(ends, t, side="right")
        s, e = starts[ep], ends[ep]
        self.obs_idx = np.clip(t[:, None] + np.arange(-n_obs_steps + 1, 1)[None], s[:, None], None)
        self.act_idx = np.clip(t[:, None] + np.arange(horizon)[None], None, e[:, None] - 1)
        self.obs = torch.from_numpy(obs)
        self.actions = torch.from_numpy(actions)

    def __len__(self) -> int:
        return self.obs_idx.shape[0]

    def batch(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """idx (B,) -> obs (B, N, Do), actions (B, H, D)."""
        i = idx.numpy()
        return self.obs[self.obs_idx[i]], self.actions[self.act_idx[i]]


def sample_levels(
    B: int, H: int, K: int, mode: str, mix_ratio: float, generator: torch.Generator
) -> torch.Tensor:
    """Training noise levels (B, H) in 1..K; see the module docstring for the modes."""
    if K % H:
        raise ValueError(f"K={K} must be a multiple of H={H}")
    if mode == "shared":
        return torch.randint(1, K + 1, (B, 1), generator=generator).expand(B, H).contiguous()
    if mode != "mixed":
        raise ValueError(f"mode must be 'mixed' or 'shared', got {mode!r}")
    indep = torch.randint(1, K + 1, (B, H), generator=generator)
    stair = (K // H) * torch.arange(1, H + 1).expand(B, H)
    pick = torch.rand(B, 1, generator=generator) < mix_ratio
    return torch.where(pick, indep, stair)


def _dist_info() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _lr_lambda(warmup: int, total: int):
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return f


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, meta = {}, {"param_groups": sd["param_groups"], "state": {}}
    for pid, st in sd["state"].items():
        meta["state"][str(pid)] = []
        for name, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{name}"] = v.contiguous()
                meta["state"][str(pid)].append(name)
    return tensors, meta


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state = {int(pid): {n: tensors[f"opt.{pid}.{n}"] for n in names} for pid, names in meta["state"].items()}
    return {"state": state, "param_groups": meta["param_groups"]}


_STATE_FORMAT = "radp-train-state"
_STATE_VERSION = 1
STATE_NAME = "state.safetensors"
METRICS_NAME = "metrics.csv"
_METRICS_HEADER = ["step", "loss", "lr", "seconds"]
#: TrainConfig fields a resume may change (the rest must match the run being resumed)
_RESUMABLE = ("steps", "log_every", "checkpoint_every", "snapshot_every", "out_dir", "resume", "device", "progress",
              "log")


def _save_state(path: Path, progress: dict, config: TrainConfig, policy: Policy, model, ema, opt, sched,
                gen: torch.Generator, rank: int, world: int) -> None:
    """The whole training state as ONE safetensors file (tensors + JSON metadata), replaced atomically.

    Called on every rank (the data generators of all ranks are gathered); rank 0 writes.
    """
    states = [gen.get_state()]
    if world > 1:
        states = [None] * world
        dist.all_gather_object(states, gen.get_state())
    if rank != 0:
        return
    path.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.contiguous() for k, v in model.state_dict().items()}
    tensors.update({f"ema.{k}": v.contiguous() for k, v in ema.module.state_dict().items()})
    opt_t, opt_meta = _flatten_optimizer(opt)
    tensors.update(opt_t)
    tensors.update({f"rng.data.{r}": st for r, st in enumerate(states)})
    tensors["rng.torch"] = torch.get_rng_state()
    tensors.update({f"data.{k}": v.contiguous() for k, v in _normalizers(policy).items()})
    meta = {**progress, "optimizer": opt_meta, "scheduler": sched.state_dict(), "ema_n_averaged": int(ema.n_averaged),
            "train_config": to_json_object(config), "policy_config": to_json_object(policy.config),
            "checkpoint_config": _math_config(policy)}
    blob = save_bytes({k: v.cpu() for k, v in tensors.items()},
                      metadata={"format": _STATE_FORMAT, "version": str(_STATE_VERSION), "state": json.dumps(meta)})
    write_bytes(path / STATE_NAME, blob)


def _optimisation(model, config: TrainConfig, rank: int):
    """The EMA copy, optimiser, learning-rate schedule and data generator of a run (rank ``rank``)."""
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay), use_buffers=True)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(config.warmup_steps, config.steps))
    gen = torch.Generator().manual_seed(config.seed * _RANK_SEED_STRIDE + rank)
    return ema, opt, sched, gen


def restore_state(state_dir: str | Path, config: TrainConfig, policy: Policy) -> dict[str, torch.Tensor]:
    """What ``train(..., resume=True)`` restores from ``state_dir`` before its first step, for a policy whose
    normalisers are fitted on the run's data: every check of a resume, then the model, EMA and optimiser tensors
    it restored (``model.*``, ``ema.*``, ``opt.*``). ``ValueError`` naming the file for any state a resume
    refuses (the fuzz benchmark's contract, benchmarks/fuzz_checkpoints.py)."""
    model = policy.model
    ema, opt, sched, gen = _optimisation(model, config, 0)
    _load_state(Path(state_dir), config, policy, model, ema, opt, sched, gen, 0, 1)
    out = {f"model.{k}": v for k, v in model.state_dict().items()}
    out.update({f"ema.{k}": v for k, v in ema.module.state_dict().items()})
    out.update({f"opt.{i}.{k}": v for i, st in opt.state_dict()["state"].items() for k, v in st.items()
                if torch.is_tensor(v)})
    return out


def _math_config(policy: Policy) -> dict:
    """Every setting of the policy that changes the math: its config, the network's and the noise schedule's."""
    return {"policy": to_json_object(policy.config), "unet": to_json_object(policy.unet_config),
            "schedule": to_json_object(policy.schedule_config)}


def _normalizers(policy: Policy) -> dict[str, torch.Tensor]:
    """The normaliser statistics fitted on the dataset (a resume on other data fits other ones)."""
    return {k: v.detach().cpu() for k, v in policy.state_dict().items() if k.split(".")[0].endswith("_normalizer")}


def _load_state(path: Path, config: TrainConfig, policy: Policy, model, ema, opt, sched,
                gen: torch.Generator, rank: int, world: int) -> dict:
    """Restore what :func:`_save_state` wrote; ``ValueError`` naming the file on any inconsistency."""
    f = path / STATE_NAME
    try:
        with safe_open(str(f), framework="pt") as h:
            header = h.metadata() or {}
        tensors = load_file(str(f))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise ValueError(f"{f} is not a readable training state (truncated or corrupt): {e}") from None
    if header.get("format") != _STATE_FORMAT or header.get("version") != str(_STATE_VERSION):
        raise ValueError(f"{f} is not a radp training state of version {_STATE_VERSION} "
                         f"(format {header.get('format')!r}, version {header.get('version')!r})")
    try:
        meta = json.loads(header["state"])
    except (KeyError, TypeError, json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{f}: metadata is incomplete or not JSON ({e})") from None
    schema = {"step": int, "world": int, "ema_n_averaged": int, "running_loss": (int, float), "seconds": (int, float),
              "optimizer": dict, "scheduler": dict, "train_config": dict, "policy_config": dict}
    if not isinstance(meta, dict):
        raise ValueError(f"{f}: metadata 'state' must be a JSON object, got {type(meta).__name__}")
    wrong = sorted(k for k, t in schema.items() if not isinstance(meta.get(k), t) or isinstance(meta.get(k), bool))
    if wrong:
        raise ValueError(f"{f}: metadata is incomplete or of the wrong types ({wrong}); it cannot be resumed")
    saved_policy, saved_train, step = meta["policy_config"], meta["train_config"], meta["step"]
    saved_math, now_math = meta.get("checkpoint_config"), _math_config(policy)
    if not isinstance(saved_math, dict):
        raise ValueError(f"{f} was written by an older radp without its network and noise-schedule settings, so a "
                         "resume cannot be checked against them; start a fresh out_dir")
    if saved_policy != now_math["policy"] or saved_math != now_math:
        def saved(sec: str) -> dict:
            v = saved_math.get(sec)
            return v if isinstance(v, dict) else {}

        diff = sorted(f"{sec}.{k}" for sec in now_math for k in now_math[sec] if saved(sec).get(k) != now_math[sec][k])
        diff = diff or ["policy_config"]
        raise ValueError(f"{f} belongs to a policy with other settings (differs in {diff}: e.g. --num-train-steps "
                         "changes the noise schedule); resume with the same settings, or start a fresh out_dir")
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise ValueError(f"{f} holds NaN or inf in {len(bad)} tensor(s), e.g. {bad[:3]}: a diverged or corrupt run; "
                         "resume from an earlier copy or start a fresh out_dir")
    fitted = _normalizers(policy)
    if any(f"data.{k}" not in tensors or not torch.equal(tensors[f"data.{k}"], v) for k, v in fitted.items()):
        raise ValueError(f"{f} was trained on other data (the normaliser statistics of --data differ from the ones "
                         "the run was fitted on); resume with the same dataset, or start a fresh out_dir")
    now = to_json_object(config)
    diff = sorted(k for k in now if k not in _RESUMABLE and saved_train.get(k) != now[k])
    if diff:
        was = ", ".join(f"{k}={saved_train.get(k)!r}" for k in diff)
        raise ValueError(f"{f} was trained with other settings: {was} (now "
                         f"{', '.join(f'{k}={now[k]!r}' for k in diff)}); a resume may only change {_RESUMABLE}")
    if not isinstance(step, int) or not 0 < step <= config.steps:
        raise ValueError(f"{f} is at step {step!r}, outside 1..steps={config.steps}")
    if meta.get("world") != world:
        raise ValueError(f"{f} was written by a run of {meta.get('world')!r} processes; resume it with as many "
                         f"(this run has {world})")
    try:
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, strict=True)
        ema.module.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}, strict=True)
        ema.n_averaged.fill_(meta["ema_n_averaged"])
        opt.load_state_dict(_unflatten_optimizer(tensors, meta["optimizer"]))
        sched.load_state_dict(meta["scheduler"])
        gen.set_state(tensors[f"rng.data.{rank}"])
        torch.set_rng_state(tensors["rng.torch"])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError, IndexError) as e:
        raise ValueError(f"{f}: cannot restore the training state: {type(e).__name__}: {e}") from None
    return meta


def _open_metrics(path: Path, resumed_step: int):
    """metrics.csv opened for appending, holding its header and only the rows up to ``resumed_step``.

    Rows logged after the checkpoint that a run resumes from are dropped (that run re-logs those steps).
    """
    rows: list[list[str]] = []
    if resumed_step and path.is_file():
        with open(path, newline="") as fh:
            for row in csv.reader(fh):
                if row == _METRICS_HEADER or len(row) != len(_METRICS_HEADER):
                    continue
                try:
                    if int(row[0]) <= resumed_step:
                        rows.append(row)
                except ValueError:
                    continue
    buf = io.StringIO()
    csv.writer(buf).writerows([_METRICS_HEADER, *rows])
    write_text(path, buf.getvalue())
    return open(path, "a", newline="")  # noqa: SIM115 - closed by train()


class _Metrics:
    """Rank 0's metrics rows: ``metrics.csv`` always, and TensorBoard or wandb when ``config.log`` says so
    (imported here only, so neither is a dependency of radp)."""

    def __init__(self, out: Path, start: int, config: TrainConfig, policy: Policy):
        self.file = _open_metrics(out / METRICS_NAME, start)
        self.csv = csv.writer(self.file)
        self.tb = self.wandb = None
        if config.log == "tensorboard":
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: events a resumed run logs again replace the ones after its checkpoint
            self.tb = SummaryWriter(log_dir=str(out / "tensorboard"), purge_step=start + 1 if start else None)
        elif config.log == "wandb":
            import wandb

            run_id = out / "wandb_run_id"  # one wandb run per out_dir, resumed with the training
            if not run_id.is_file():
                write_text(run_id, uuid.uuid4().hex[:12])
            self.wandb = wandb.init(project=os.environ.get("WANDB_PROJECT", "radp"), dir=str(out),
                                    id=run_id.read_text().strip(), resume="allow", name=out.name,
                                    config={"train": to_json_object(config), **_math_config(policy)})

    def log(self, step: int, loss: float, lr: float, seconds: float) -> None:
        self.csv.writerow([step, f"{loss:.6f}", f"{lr:.3e}", f"{seconds:.1f}"])
        self.file.flush()  # a row is on disk once logged: a crash loses no logged row
        if self.tb is not None:
            self.tb.add_scalar("train/loss", loss, step)
            self.tb.add_scalar("train/lr", lr, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log({"train/loss": loss, "train/lr": lr, "train/seconds": seconds}, step=step)

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def train(policy: Policy, dataset: SequenceDataset, config: TrainConfig) -> Policy:
    """Fit ``policy`` (normalisers included) on ``dataset``; returns the policy holding the EMA weights.

    Runs unchanged under ``torchrun`` (DistributedDataParallel). Every rank returns the same weights. Rank 0 holds
    ``<out_dir>.lock`` (:func:`radp_core.atomic.locked`) for the whole run: a second run into the same ``out_dir``
    is refused before it reads or writes anything there.
    """
    rank, _ = _dist_info()
    with locked(Path(config.out_dir), "training output") if rank == 0 else contextlib.nullcontext():
        return _train(policy, dataset, config)


def _train(policy: Policy, dataset: SequenceDataset, config: TrainConfig) -> Policy:
    rank, world = _dist_info()
    device = torch.device("cuda" if config.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if config.device == "auto" else config.device))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    pc = policy.config
    if dataset.obs.shape[1] != pc.obs_dim or dataset.actions.shape[1] != pc.action_dim:
        raise ValueError(
            f"dataset has obs_dim {dataset.obs.shape[1]} / action_dim {dataset.actions.shape[1]}, "
            f"policy expects {pc.obs_dim} / {pc.action_dim}"
        )
    torch.manual_seed(config.seed)
    policy.fit_normalizers(dataset.obs, dataset.actions)
    policy.to(device).train()
    policy.model.requires_grad_(True)
    model = policy.model
    net = DistributedDataParallel(model) if world > 1 else model
    ema, opt, sched, gen = _optimisation(model, config, rank)
    out = Path(config.out_dir)
    start, resumed = 0, {}
    state_dir = out / "train_state"
    if config.resume and (state_dir / STATE_NAME).is_file():
        resumed = _load_state(state_dir, config, policy, model, ema, opt, sched, gen, rank, world)
        start = resumed["step"]
    elif config.resume and (state_dir / "state.json").is_file():
        raise ValueError(f"{state_dir} holds a training state of an older radp (state.json); it cannot be resumed")
    H, K = pc.horizon, policy.K
    obs_norm = policy.obs_normalizer
    act_norm = policy.action_normalizer
    writer = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        writer = _Metrics(out, start, config, policy)
    bar = tqdm(total=config.steps, initial=start, desc="train", disable=rank != 0 or not config.progress,
               dynamic_ncols=True)
    t0 = time.perf_counter() - resumed.get("seconds", 0.0)
    running = resumed.get("running_loss", 0.0)

    def checkpoint(done: int) -> None:
        progress = {"step": done, "running_loss": running, "seconds": time.perf_counter() - t0, "world": world}
        _save_state(state_dir, progress, config, policy, model, ema, opt, sched, gen, rank, world)
        fault("train:after-state")

    for step in range(start, config.steps):
        idx = torch.randint(0, len(dataset), (config.batch_size,), generator=gen)
        o, a = dataset.batch(idx)
        o, x0 = obs_norm.normalize(o.to(device)), act_norm.normalize(a.to(device))
        levels = sample_levels(config.batch_size, H, K, pc.noise_levels, pc.mix_ratio, gen).to(device)
        eps = torch.randn(x0.shape, generator=gen).to(device)
        xk = policy.noise.add_noise(x0, levels, eps)
        pred = net(xk, levels, o)
        target = x0 if pc.prediction == "sample" else eps
        loss = torch.nn.functional.mse_loss(pred, target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        sched.step()
        ema.update_parameters(model)
        running += loss.item()
        bar.update(1)
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            n = config.log_every if done % config.log_every == 0 else done % config.log_every
            if writer is not None:
                writer.log(done, running / n, sched.get_last_lr()[0], time.perf_counter() - t0)
            bar.set_postfix(loss=f"{running / n:.4f}")
            running = 0.0
        if config.checkpoint_every and done % config.checkpoint_every == 0 and done < config.steps:
            checkpoint(done)
            if rank == 0:
                _export(policy, ema, out / "policy")
        if config.snapshot_every and done % config.snapshot_every == 0 and rank == 0:
            _export(policy, ema, out / "snapshots" / f"step_{done:06d}")
    bar.close()
    if writer is not None:
        writer.close()
    checkpoint(config.steps)
    model.load_state_dict(ema.module.state_dict())
    policy.eval()
    if rank == 0:
        policy.save_pretrained(out / "policy")
    if world > 1:
        dist.barrier()
    return policy


def _export(policy: Policy, ema: AveragedModel, path: Path) -> None:
    raw = {k: v.clone() for k, v in policy.model.state_dict().items()}
    policy.model.load_state_dict(ema.module.state_dict())
    policy.save_pretrained(path)
    policy.model.load_state_dict(raw)
