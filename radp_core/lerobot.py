"""A LeRobot ``DiffusionPolicy``'s network as a radp :class:`~radp_core.Policy`: Guided-DP with no retraining.

:class:`LeRobotDiffusion` wraps the trained pieces of a LeRobot (>= 0.4) diffusion policy, its denoising U-Net,
its conditioning, its noise schedule and the normalisation statistics of its preprocessor, behind the interface
radp's samplers use (``predict_x0``, the normalisers, the schedule). So ``make_sampler("guided-dp", policy,
guide=Repel(...) + 0.5 * SpeedLimit(...))`` guides it at every DDIM step, and the real-time protocol
(:mod:`radp_core.realtime`), :class:`~radp_core.realtime.AsyncControlLoop` and ``radp_bench``'s evaluation run it
like a radp DP checkpoint::

    from radp_core.lerobot import LeRobotDiffusion
    policy = LeRobotDiffusion.from_lerobot("outputs/train/.../pretrained_model", obs_dim=6, state_index=[0, 1, 2],
                                           env_index=[3, 4, 5], action_low=lo, action_high=hi)

What maps where:

- observation: radp's flat observation (B, Do) is split into LeRobot's ``observation.state`` (``state_index``)
  and ``observation.environment_state`` (``env_index``), normalised as LeRobot's preprocessor does (its
  ``normalizer_processor`` step: MIN_MAX ``2 (x - min) / (max - min + eps) - 1``, MEAN_STD ``(x - mean) /
  (std + eps)`` or IDENTITY, per feature type), and conditioned with the policy's own
  ``_prepare_global_conditioning``;
- noise level ``n`` (radp, 0 = clean) is LeRobot's (diffusers') timestep ``n - 1``; the schedule is rebuilt from
  the policy's config and checked against its scheduler's ``alphas_cumprod``;
- time: LeRobot's action sequence begins at the oldest of its ``n_obs_steps`` observations, radp's at the
  current tick, so :attr:`LeRobotDiffusion.action_offset` = ``n_obs_steps - 1``: the samplers denoise the whole
  sequence and execute, plan and guide only its actions from the current tick on.

Only one noise level per sequence: RA-DP's queue (per-action levels) needs a network trained for it, so
``make_sampler("radp", ...)`` refuses this policy. lerobot itself is imported only by :meth:`from_lerobot`
(never by radp otherwise); radp does not depend on it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torch import nn

from radp_core.normalizer import MinMaxNormalizer
from radp_core.policy import Policy, PolicyConfig
from radp_core.schedule import NoiseSchedule, ScheduleConfig

__all__ = ["LeRobotDiffusion", "normalizer_bounds"]

STATE, ENV_STATE, ACTION = "observation.state", "observation.environment_state", "action"
_FEATURE_TYPE = {STATE: "STATE", ENV_STATE: "ENV", ACTION: "ACTION"}


def normalizer_bounds(mode: str, stats: dict[str, torch.Tensor], eps: float, dim: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(low, high), each (dim,), of the :class:`MinMaxNormalizer` that equals LeRobot's normalisation ``mode``.

    radp's normaliser is ``2 (x - low) / (high - low) - 1``; LeRobot's MIN_MAX is the same map with ``high = min +
    (max - min + eps)``, MEAN_STD ``(x - mean) / (std + eps)`` is it with ``low, high = mean -+ (std + eps)``, and
    IDENTITY is ``low, high = -1, 1``.
    """
    if mode == "MIN_MAX":
        lo = stats["min"].double()
        return lo.float(), (lo + (stats["max"].double() - lo + eps)).float()
    if mode == "MEAN_STD":
        half = stats["std"].double() + eps
        return (stats["mean"].double() - half).float(), (stats["mean"].double() + half).float()
    if mode == "IDENTITY":
        return -torch.ones(dim), torch.ones(dim)
    raise ValueError(f"LeRobot normalisation mode {mode!r} is not supported (MIN_MAX, MEAN_STD, IDENTITY)")


class _Network(nn.Module):
    """radp's network call ``(x (B, H, D), levels (B, H), obs_hist (B, N, Do)) -> (B, H, D)`` on LeRobot's U-Net."""

    def __init__(self, unet: nn.Module, condition: Callable[[dict], torch.Tensor], state_index: Sequence[int],
                 env_index: Sequence[int]):
        super().__init__()
        self.unet, self.condition = unet, condition
        self.register_buffer("state_index", torch.as_tensor(list(state_index), dtype=torch.long), persistent=False)
        self.register_buffer("env_index", torch.as_tensor(list(env_index), dtype=torch.long), persistent=False)

    def forward(self, x: torch.Tensor, levels: torch.Tensor, obs_hist: torch.Tensor, features=None) -> torch.Tensor:
        if levels.shape[1] > 1 and bool((levels != levels[:, :1]).any()):
            raise ValueError("a LeRobot DiffusionPolicy takes one noise level per sequence; per-action levels (RA-DP's "
                             "queue) need a network trained for them: use the dp or guided-dp sampler")
        batch = {STATE: obs_hist[..., self.state_index]}
        if self.env_index.numel():
            batch[ENV_STATE] = obs_hist[..., self.env_index]
        return self.unet(x, levels[:, 0] - 1, global_cond=self.condition(batch))


class LeRobotDiffusion(Policy):
    """A LeRobot diffusion policy's network, schedule and normalisation as a radp :class:`Policy` (DP samplers).

    Build it with :meth:`from_lerobot` (a LeRobot checkpoint folder or Hub id), or from the pieces (tests, other
    loaders):

    Args:
        unet: ``unet(x (B, H, D) normalised, timestep (B,) long, global_cond=(B, C)) -> (B, H, D)``, the policy's
            prediction (``prediction``: ``"epsilon"`` or ``"sample"``).
        condition: ``condition({"observation.state": (B, N, Ds), "observation.environment_state": (B, N, De)})
            -> (B, C)``, normalised inputs (the policy's ``_prepare_global_conditioning``).
        schedule: the :class:`ScheduleConfig` equal to the policy's noise scheduler.
        obs_dim: Do of radp's observation (environment units); state_index / env_index: which of its values are
            ``observation.state`` / ``observation.environment_state``, in that feature's order.
        obs_low, obs_high: (Do,) the normaliser bounds equal to LeRobot's (:func:`normalizer_bounds`; values of
            neither feature: -1, 1); action_norm_low, action_norm_high: (D,) the same for actions.
        action_low, action_high: (D,) bounds of executed actions, environment units (the robot's).
        horizon, n_obs_steps: the policy's; prediction: its ``prediction_type``; task: a name for the config.
    """

    supports_queue = False  # one noise level per sequence: make_sampler("radp", ...) refuses it

    def __init__(self, unet: nn.Module, condition: Callable[[dict], torch.Tensor], schedule: ScheduleConfig, *,
                 obs_dim: int, state_index: Sequence[int], env_index: Sequence[int], obs_low, obs_high,
                 action_norm_low, action_norm_high, action_low, action_high, horizon: int, n_obs_steps: int,
                 prediction: str, task: str = "lerobot"):
        nn.Module.__init__(self)
        D = len(action_low)
        idx = list(state_index) + list(env_index)
        if not state_index or len(set(idx)) != len(idx) or not all(0 <= i < obs_dim for i in idx):
            raise ValueError(f"state_index {list(state_index)} and env_index {list(env_index)} must be distinct "
                             f"indices into the observation (0 .. obs_dim - 1 = {obs_dim - 1}), state_index not empty")
        if schedule.num_train_steps < horizon:
            raise ValueError(f"the policy's num_train_timesteps K={schedule.num_train_steps} is below its horizon "
                             f"H={horizon}: H DDIM steps need K >= H")
        self.config = PolicyConfig(obs_dim=obs_dim, action_dim=D, horizon=horizon, n_obs_steps=n_obs_steps,
                                   noise_levels="shared", prediction=prediction,
                                   action_low=tuple(map(float, action_low)),
                                   action_high=tuple(map(float, action_high)), task=task)
        self.schedule_config = schedule
        self.unet_config = None
        self.tau = max(1, schedule.num_train_steps // horizon)
        self.action_offset = n_obs_steps - 1  # LeRobot's sequence starts at the oldest observation
        self.noise = NoiseSchedule(schedule)
        self.model = _Network(unet, condition, state_index, env_index)
        self.obs_normalizer = MinMaxNormalizer(obs_dim)
        self.action_normalizer = MinMaxNormalizer(D)
        for norm, lo, hi, name in ((self.obs_normalizer, obs_low, obs_high, "obs"),
                                   (self.action_normalizer, action_norm_low, action_norm_high, "action")):
            lo, hi = torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32)
            if lo.shape != norm.low.shape or hi.shape != norm.low.shape or not torch.isfinite(lo).all() \
                    or not torch.isfinite(hi).all():
                raise ValueError(f"{name} normaliser bounds must be finite, of shape {tuple(norm.low.shape)}")
            norm.low.copy_(lo)
            norm.high.copy_(hi)
        self.eval()

    def save_pretrained(self, directory, *args, **kwargs):
        raise ValueError("a LeRobotDiffusion is a view of a LeRobot checkpoint: save the LeRobot policy itself "
                         "(DiffusionPolicy.save_pretrained); radp checkpoints hold radp networks only")

    @classmethod
    def from_lerobot(cls, pretrained: str | Path, *, obs_dim: int, state_index: Sequence[int],
                     env_index: Sequence[int] = (), action_low, action_high, task: str = "lerobot",
                     device: str = "cpu") -> LeRobotDiffusion:
        """Load a LeRobot ``DiffusionPolicy`` checkpoint (a ``pretrained_model`` folder, or a Hub id) strictly.

        The normalisation is read from the folder's ``policy_preprocessor.json`` and the safetensors state of its
        ``normalizer_processor`` step (no pickle). ``obs_dim``, ``state_index``, ``env_index``, ``action_low``,
        ``action_high``: see the class. Raises ``ValueError`` when lerobot is missing, the folder is not a
        diffusion policy, or the features do not fit the indices.
        """
        try:
            from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
        except ImportError as e:
            raise ValueError(f"LeRobotDiffusion.from_lerobot needs lerobot (>= 0.4), which is not importable here "
                             f"({e}); install it in this environment (pip install lerobot; radp does not depend on "
                             "it, see benchmarks/lerobot_venv.sh)") from None
        root = Path(pretrained)
        if not root.is_dir():
            from huggingface_hub import snapshot_download

            root = Path(snapshot_download(str(pretrained)))
        policy = DiffusionPolicy.from_pretrained(str(root), strict=True).to(device).eval()
        cfg = policy.config
        if cfg.image_features:
            raise ValueError("LeRobotDiffusion maps state observations only; this policy also takes images "
                             f"{list(cfg.image_features)}")
        shapes = {STATE: cfg.robot_state_feature.shape[0], ACTION: cfg.action_feature.shape[0],
                  ENV_STATE: cfg.env_state_feature.shape[0] if cfg.env_state_feature is not None else 0}
        if (shapes[STATE], shapes[ENV_STATE], shapes[ACTION]) != (len(state_index), len(env_index), len(action_low)):
            raise ValueError(f"{root}: the policy takes {STATE} {shapes[STATE]}, {ENV_STATE} {shapes[ENV_STATE]} "
                             f"values and acts with {shapes[ACTION]}; got state_index of {len(state_index)}, env_index "
                             f"of {len(env_index)}, action bounds of {len(action_low)}")
        modes, stats, eps = _normalization(root)
        bounds = {}
        for key, n in shapes.items():
            if n:
                mode = modes.get(_FEATURE_TYPE[key], "IDENTITY")
                if mode != "IDENTITY" and not all(f"{key}.{s}" in stats for s in ("min", "max", "mean", "std")):
                    raise ValueError(f"{root}: the preprocessor has no statistics for {key!r}")
                bounds[key] = normalizer_bounds(mode, {s: stats.get(f"{key}.{s}") for s in
                                                       ("min", "max", "mean", "std")}, eps, n)
        obs_low, obs_high = -torch.ones(obs_dim), torch.ones(obs_dim)
        for key, index in ((STATE, state_index), (ENV_STATE, env_index)):
            if len(index):
                obs_low[list(index)], obs_high[list(index)] = bounds[key]
        schedule = ScheduleConfig(num_train_steps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                                  beta_start=cfg.beta_start, beta_end=cfg.beta_end, clip_sample=cfg.clip_sample,
                                  clip_range=cfg.clip_sample_range)
        theirs = policy.diffusion.noise_scheduler.alphas_cumprod.double()
        ours = NoiseSchedule(schedule).alpha_bar[1:]
        if theirs.shape != ours.shape or not torch.allclose(theirs, ours, atol=1e-6):
            raise ValueError(f"{root}: radp's rebuild of the noise schedule differs from the policy's scheduler "
                             "(alphas_cumprod); this schedule is not supported")
        return cls(policy.diffusion.unet, policy.diffusion._prepare_global_conditioning, schedule, obs_dim=obs_dim,
                   state_index=state_index, env_index=env_index, obs_low=obs_low, obs_high=obs_high,
                   action_norm_low=bounds[ACTION][0], action_norm_high=bounds[ACTION][1], action_low=action_low,
                   action_high=action_high, horizon=cfg.horizon, n_obs_steps=cfg.n_obs_steps,
                   prediction=cfg.prediction_type, task=task)


def _normalization(root: Path) -> tuple[dict[str, str], dict[str, torch.Tensor], float]:
    """The ``normalizer_processor`` step of a LeRobot policy's ``policy_preprocessor.json``: its norm_map
    (feature type -> mode), its statistics (``"<feature>.<stat>"`` tensors) and eps."""
    from safetensors.torch import load_file

    path = root / "policy_preprocessor.json"
    try:
        steps = json.loads(path.read_text())["steps"]
        step = next(s for s in steps if s.get("registry_name") == "normalizer_processor")
        config = step["config"]
        stats = load_file(str(root / step["state_file"]))
    except (OSError, KeyError, StopIteration, json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{path}: no readable normalizer_processor step with its state file ({type(e).__name__}: "
                         f"{e}); a LeRobot >= 0.4 checkpoint has one") from None
    return dict(config.get("norm_map", {})), stats, float(config.get("eps", 1e-8))
