"""The policy: network + noise schedule + normalisers, and its safetensors checkpoint format.

A checkpoint is a folder with two files:

- ``config.json``: ``{"format": "radp-policy", "version": 2, "policy": {...}, "unet": {...},
  "schedule": {...}}``, plain JSON of the three config dataclasses. No class or module name is ever read
  from it; the classes are fixed here. Version 1 (before point-cloud observations) is read too: its ``unet``
  has no ``points`` key and means ``points: null``; nothing else differs.
- ``model.safetensors``: the network weights under ``model.*`` and the normaliser statistics under
  ``obs_normalizer.*`` / ``action_normalizer.*`` (float32); its metadata holds ``config_sha256``, the digest
  of the config it was saved with, checked on load; a file without it (an older radp) loads only with
  ``allow_legacy=True``.

Saving is atomic (the folder is written beside and renamed); the config schema is strict (every key present,
no unknown key, JSON types exact; :mod:`radp_core.config_io`).

Loading is strict: a missing, unexpected or mis-shaped tensor raises ``ValueError`` naming it before any
weight is copied, and nothing is unpickled.

A checkpoint may also hold ``README.md``, its model card (the Hugging Face Hub's convention: how it was trained,
on which data, with which results); it is kept when the folder is re-saved. ``Policy.from_pretrained("org/name")``
finds a checkpoint that is not a local folder in the Hugging Face Hub cache (``huggingface_hub.snapshot_download``:
downloaded once, then read from ``~/.cache/huggingface/hub``), and ``save_pretrained(..., push_to_hub="org/name")``
uploads one.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from radp_core.atomic import fault, interrupted_replacement, recover, replace_dir
from radp_core.config_io import from_json_object, read_json_object, to_json_object
from radp_core.network import ConditionalUnet1D, UNetConfig
from radp_core.normalizer import MinMaxNormalizer
from radp_core.schedule import NoiseSchedule, ScheduleConfig
from radp_guide._checks import check_fields

__all__ = ["PolicyConfig", "Policy", "CONFIG_NAME", "WEIGHTS_NAME", "CARD_NAME", "resolve_checkpoint"]

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
CARD_NAME = "README.md"  # the model card, optional
_HUB_FILES = [CONFIG_NAME, WEIGHTS_NAME, CARD_NAME]
_REPO_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")
_FORMAT = "radp-policy"
_VERSION = 2
_READS = (1, 2)  # config.json versions this radp reads (1: no unet.points, i.e. a state network)
_DIGEST = "config_sha256"  # metadata key of model.safetensors: the config it was saved with


def _digest(config: dict) -> str:
    """sha256 of the canonical JSON of a config dict (key order and whitespace do not matter)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()


@dataclass
class PolicyConfig:
    """What the policy predicts and how it was trained.

    Attributes:
        obs_dim: Do, features of one observation (environment units).
        action_dim: D, features of one action (environment units).
        horizon: H, actions per predicted sequence (= queue length = DDIM steps).
        n_obs_steps: N, observations in the conditioning history.
        noise_levels: ``"mixed"`` (RA-DP: per-action levels, independent with probability ``mix_ratio``,
            otherwise the queue's staircase tau, 2 tau, ..., K) or ``"shared"`` (DP: one level per sequence).
        mix_ratio: probability of independent per-action levels in a ``"mixed"`` batch (paper's best: 0.6).
        prediction: ``"sample"`` (the network predicts clean actions x0, paper Eq. 3) or ``"epsilon"``
            (the standard DDPM noise prediction, converted to x0 for sampling and guidance).
        action_low, action_high: bounds (D,) of every executed action in environment units; empty means the
            range of the training actions.
        task: free-form name of the task the policy was trained on (checked by benchmarks).
    """

    obs_dim: int = 4
    action_dim: int = 2
    horizon: int = 16
    n_obs_steps: int = 2
    noise_levels: str = "mixed"
    mix_ratio: float = 0.6
    prediction: str = "sample"
    action_low: tuple[float, ...] = field(default_factory=tuple)
    action_high: tuple[float, ...] = field(default_factory=tuple)
    task: str = ""

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("obs_dim", "action_dim", "horizon", "n_obs_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.noise_levels not in ("mixed", "shared"):
            raise ValueError(f"noise_levels must be 'mixed' (RA-DP) or 'shared' (DP), got {self.noise_levels!r}")
        if not 0.0 <= self.mix_ratio <= 1.0:
            raise ValueError(f"mix_ratio must be a probability in [0, 1], got {self.mix_ratio}")
        if self.prediction not in ("sample", "epsilon"):
            raise ValueError(f"prediction must be 'sample' or 'epsilon', got {self.prediction!r}")
        self.action_low = tuple(float(v) for v in self.action_low)
        self.action_high = tuple(float(v) for v in self.action_high)
        for name in ("action_low", "action_high"):
            v = getattr(self, name)
            if v and len(v) != self.action_dim:
                raise ValueError(f"{name} must have action_dim={self.action_dim} entries, got {len(v)}")
            if any(not math.isfinite(x) for x in v):
                raise ValueError(f"{name} must be finite, got {v}")
        if bool(self.action_low) != bool(self.action_high):
            raise ValueError("give both action_low and action_high, or neither")
        if self.action_low and any(lo > hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            raise ValueError(f"action_low {self.action_low} must be <= action_high {self.action_high}")


def _check_device(map_location) -> torch.device:
    """``map_location`` as a device this machine has; ``ValueError`` naming it otherwise (before any file is read,
    so a missing GPU is never reported as a corrupt checkpoint)."""
    try:
        device = torch.device(map_location)
    except (RuntimeError, TypeError, ValueError) as e:
        raise ValueError(f"map_location={map_location!r} is not a torch device ('cpu', 'cuda', 'cuda:0', ...): {e}") \
            from None
    try:
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError, ValueError) as e:
        hint = " (torch.cuda.is_available() is False: use map_location='cpu')" if device.type == "cuda" and \
            not torch.cuda.is_available() else ""
        raise ValueError(f"map_location={map_location!r}: this machine has no such device{hint}: "
                         f"{str(e).splitlines()[0]}") from None
    return device


def _check_dims(policy: PolicyConfig, unet: UNetConfig, schedule: ScheduleConfig) -> int:
    tau = schedule.check_horizon(policy.horizon)
    unet.check_horizon(policy.horizon)
    if unet.points is not None:
        unet.points.check_obs_dim(policy.obs_dim)
    return tau


def resolve_checkpoint(name: str | Path, revision: str | None = None, cache_dir: str | Path | None = None,
                       local_files_only: bool = False) -> Path:
    """The local folder of a checkpoint: ``name`` itself when it is a folder (or a path that does not look like a
    Hub id), else the Hugging Face Hub repository ``name`` (``"org/name"``) through ``huggingface_hub``'s cache.

    Args:
        name: a folder, or a Hub model id ``"org/name"`` that is not a local folder.
        revision: the Hub branch, tag or commit (None: ``main``).
        cache_dir: the Hub cache (None: ``HF_HUB_CACHE``, normally ``~/.cache/huggingface/hub``).
        local_files_only: never contact the Hub; only what the cache holds (``HF_HUB_OFFLINE=1`` does the same).

    Raises ``ValueError`` naming the id and the cache when it is neither a folder nor found there.
    """
    p = Path(name)
    if p.exists() or not isinstance(name, str) or not _REPO_ID.match(name):
        return p
    recover(p)
    if p.exists():  # an interrupted local save, put back
        return p
    try:
        from huggingface_hub import snapshot_download
    except ImportError:  # pragma: no cover - a dependency of radp
        raise ValueError(f"checkpoint {name!r} is not a local folder, and huggingface_hub (to look it up on the Hub) "
                         "is not installed: pip install huggingface_hub") from None
    try:
        return Path(snapshot_download(name, revision=revision, cache_dir=cache_dir, local_files_only=local_files_only,
                                      allow_patterns=_HUB_FILES))
    except Exception as e:  # noqa: BLE001 - not found, offline, bad revision: one message for the user
        where = cache_dir if cache_dir is not None else "the default Hugging Face cache (HF_HUB_CACHE)"
        raise ValueError(f"checkpoint {name!r} does not exist as a local folder, and the Hub repository {name!r} "
                         f"(revision {revision or 'main'}) could not be found in {where} or downloaded: "
                         f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None


class Policy(nn.Module):
    """A trained (or to-be-trained) diffusion policy.

    Args:
        config: :class:`PolicyConfig`; unet: :class:`UNetConfig`; schedule: :class:`ScheduleConfig`.

    Attributes:
        model: the :class:`ConditionalUnet1D`.
        noise: the :class:`NoiseSchedule`.
        obs_normalizer, action_normalizer: :class:`MinMaxNormalizer` on (Do,) and (D,).
        tau: K / H, the level gap between queue slots.
    """

    def __init__(
        self,
        config: PolicyConfig,
        unet: UNetConfig | None = None,
        schedule: ScheduleConfig | None = None,
    ):
        super().__init__()
        self.config = config
        self.unet_config = unet or UNetConfig()
        self.schedule_config = schedule or ScheduleConfig()
        self.tau = _check_dims(config, self.unet_config, self.schedule_config)
        self.noise = NoiseSchedule(self.schedule_config)
        self.model = ConditionalUnet1D(config.action_dim, config.obs_dim, config.n_obs_steps, self.unet_config)
        self.obs_normalizer = MinMaxNormalizer(config.obs_dim)
        self.action_normalizer = MinMaxNormalizer(config.action_dim)

    # ------------------------------------------------------------------ shapes and units
    @property
    def K(self) -> int:
        return self.schedule_config.num_train_steps

    def action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(D,), (D,) bounds of executed actions in environment units."""
        if self.config.action_low:
            lo = torch.tensor(self.config.action_low)
            hi = torch.tensor(self.config.action_high)
            return lo, hi
        return self.action_normalizer.low.clone(), self.action_normalizer.high.clone()

    def check_obs(self, obs: torch.Tensor, name: str = "obs") -> torch.Tensor:
        """Validate one observation per environment: (B, Do) finite, environment units; returns float32."""
        obs = torch.as_tensor(obs, dtype=torch.float32)
        Do = self.config.obs_dim
        if obs.ndim != 2 or obs.shape[1] != Do:
            raise ValueError(
                f"{name} must have shape (B, obs_dim={Do}) in environment units, got {tuple(obs.shape)}"
                + (" (add a batch dimension: obs[None])" if obs.ndim == 1 and obs.shape[0] == Do else "")
            )
        if not torch.isfinite(obs).all():
            bad = (~torch.isfinite(obs)).nonzero()[:4].tolist()
            raise ValueError(f"{name} contains NaN or inf at (env, feature) indices {bad}")
        return obs

    @torch.no_grad()
    def fit_normalizers(self, obs: torch.Tensor, actions: torch.Tensor) -> Policy:
        """Fit both normalisers on training data: obs (T, Do) and actions (T, D), environment units.

        Per feature min / max, except a point cloud's coordinates (``unet.points``): one range per coordinate
        (x, y, z) over all points, so every point is normalised alike (:mod:`radp_core.encoder`)."""
        self.obs_normalizer.fit(obs)
        self.action_normalizer.fit(actions)
        pc = self.unet_config.points
        if pc is not None:
            for n in (self.obs_normalizer.low, self.obs_normalizer.high):
                xyz = n[pc.points_offset : pc.points_end].view(pc.n_points, 3)
                xyz.copy_((xyz.amin(0) if n is self.obs_normalizer.low else xyz.amax(0)).expand_as(xyz))
        return self

    # ------------------------------------------------------------------ network
    def predict_x0(self, x: torch.Tensor, levels: torch.Tensor, obs_hist: torch.Tensor,
                   features: tuple[torch.Tensor, ...] | None = None, network=None) -> torch.Tensor:
        """Predicted clean actions.

        Args:
            x: (B, H, D) noisy normalised actions; levels: (B, H) ints;
            obs_hist: (B, N, Do) normalised observation history;
            features: optional ``model.level_features(levels)`` computed earlier (RA-DP's fixed queue levels);
            network: optional stand-in for ``self.model`` with the same outputs (a frozen TorchScript copy,
                :func:`radp_core.fast.frozen_network`), called as ``network(x, levels, obs_hist, features)``.

        Returns:
            (B, H, D) clean normalised actions (clipped when the schedule says so).
        """
        if network is not None and features is not None:
            out = network(x, levels, obs_hist, features)
        else:
            out = self.model(x, levels, obs_hist) if features is None else self.model(x, levels, obs_hist, features)
        if self.config.prediction == "epsilon":
            out = self.noise.epsilon_to_sample(x, out, levels)
        return self.noise.clip(out)

    # ------------------------------------------------------------------ checkpoints
    def _config_dict(self) -> dict:
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "policy": to_json_object(self.config),
            "unet": to_json_object(self.unet_config),
            "schedule": to_json_object(self.schedule_config),
        }

    def save_pretrained(self, directory: str | Path, model_card: str | None = None,
                        push_to_hub: str | None = None, private: bool = True, token: str | None = None) -> Path:
        """Write ``config.json`` and ``model.safetensors`` (and ``README.md``) into ``directory``; returns the path.

        Atomic (:func:`radp_core.atomic.replace_dir`): the files are written into a sibling folder that then
        takes the place of ``directory``; a save that fails half-way leaves the old checkpoint as it was. The
        weights' metadata holds a digest of the config, so a folder whose two files come from different saves
        fails to load. A folder holding other files is never replaced (``ValueError``).

        Args:
            directory: the checkpoint folder.
            model_card: the text of ``README.md`` (Markdown: how it was trained, data, results). None keeps the
                folder's existing card, or writes a short one from the config.
            push_to_hub: a Hub model id ``"org/name"``: after the save, upload the folder there
                (``huggingface_hub.HfApi.upload_folder``; needs network and a token with write access: ``token``
                or ``hf auth login``). The repository is created if missing, ``private`` by default.
        """
        d = self.check_save_target(directory)
        if push_to_hub is not None and not (isinstance(push_to_hub, str) and _REPO_ID.match(push_to_hub)):
            raise ValueError(f"push_to_hub must be a Hub model id 'org/name', got {push_to_hub!r}")
        cfg = self._config_dict()
        if model_card is None:
            old = d / CARD_NAME
            model_card = old.read_text() if old.is_file() else self.default_model_card()
        tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in self.state_dict().items()}
        with replace_dir(d) as tmp:
            (tmp / CONFIG_NAME).write_text(json.dumps(cfg, indent=2) + "\n")
            fault("save_pretrained:between")
            save_file(tensors, str(tmp / WEIGHTS_NAME), metadata={"format": _FORMAT, _DIGEST: _digest(cfg)})
            (tmp / CARD_NAME).write_text(model_card)
        if push_to_hub is not None:
            from huggingface_hub import HfApi

            api = HfApi(token=token)
            api.create_repo(push_to_hub, private=private, exist_ok=True)
            api.upload_folder(repo_id=push_to_hub, folder_path=str(d), allow_patterns=_HUB_FILES,
                              commit_message="radp save_pretrained")
        return d

    def default_model_card(self) -> str:
        """A short ``README.md`` from the config alone (what ``save_pretrained`` writes when given no card)."""
        c = self.config
        kind = "RA-DP (per-action noise levels)" if c.noise_levels == "mixed" else "Diffusion Policy (shared level)"
        return (f"---\nlibrary_name: radp\ntags: [robotics, diffusion-policy, radp]\n---\n\n# radp policy: {c.task}\n\n"
                f"{kind}, {c.prediction} prediction. Observation {c.obs_dim} values, action {c.action_dim}, "
                f"horizon {c.horizon}, {c.n_obs_steps} observation steps, K = {self.K} noise levels.\n\n"
                "```python\nfrom radp_core import Policy\npolicy = Policy.from_pretrained(PATH_OR_HUB_ID)\n```\n")

    @staticmethod
    def check_save_target(directory: str | Path) -> Path:
        """``directory`` if :meth:`save_pretrained` may write there (new, or a checkpoint-only folder), else
        ``ValueError``: a checkpoint folder is replaced as a whole, so a folder of other files is refused."""
        d = Path(directory)
        if d.exists() and not d.is_dir():
            raise ValueError(f"checkpoint path {str(d)!r} exists and is not a folder")
        ours = (CONFIG_NAME, WEIGHTS_NAME, CARD_NAME)
        other = sorted(p.name for p in d.iterdir() if p.name not in ours) if d.is_dir() else []
        if other:
            raise ValueError(f"{str(d)!r} holds other files {other[:5]}; a checkpoint folder is replaced as a whole, "
                             "so save into a new or a checkpoint-only folder")
        return d

    @classmethod
    def read_config(cls, directory: str | Path) -> tuple[PolicyConfig, UNetConfig, ScheduleConfig]:
        """Parse and validate a checkpoint's ``config.json`` without touching the weights.

        The schema is strict (:mod:`radp_core.config_io`): a missing key, an unknown key or a value of the wrong
        JSON type raises ``ValueError`` naming the file, the section and the key.
        """
        return cls._read_config(Path(directory))[0]

    @classmethod
    def _read_config(cls, d: Path) -> tuple[tuple[PolicyConfig, UNetConfig, ScheduleConfig], dict]:
        if not d.exists():
            recover(d)  # a save killed between its two renames: the complete previous checkpoint back in place
        if not d.is_dir():
            old = interrupted_replacement(d)
            hint = f" (an interrupted save left the previous checkpoint at {str(old)!r})" if old else ""
            raise ValueError(f"checkpoint directory {str(d)!r} does not exist{hint}")
        path = d / CONFIG_NAME
        if not path.is_file():
            raise ValueError(f"checkpoint {str(d)!r} has no {CONFIG_NAME}")
        raw = read_json_object(path)
        if raw.get("format") != _FORMAT:
            raise ValueError(f"{path} is not a radp policy config (missing 'format': '{_FORMAT}')")
        version = raw.get("version")
        if isinstance(version, bool) or version not in _READS:
            raise ValueError(f"{path} has version {version!r}; this radp reads versions {list(_READS)}")
        unknown = sorted(set(raw) - {"format", "version", "policy", "unet", "schedule"})
        if unknown:
            raise ValueError(f"{path} has unknown top-level key(s) {unknown}")
        unet = raw.get("unet")
        if version == 1 and isinstance(unet, dict) and "points" not in unet:
            unet = {**unet, "points": None}  # version 1 had no point-cloud encoder (the digest is of the file as is)
        configs = (
            from_json_object(PolicyConfig, raw.get("policy"), str(path), "policy"),
            from_json_object(UNetConfig, unet, str(path), "unet"),
            from_json_object(ScheduleConfig, raw.get("schedule"), str(path), "schedule"),
        )
        try:
            _check_dims(*configs)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        return configs, raw

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location: str | torch.device = "cpu",
                        allow_legacy: bool = False, revision: str | None = None, cache_dir: str | Path | None = None,
                        local_files_only: bool = False) -> Policy:
        """Load a checkpoint folder strictly; raises ``ValueError`` on any mismatch or corrupt file.

        Args:
            directory: the folder (``config.json`` + ``model.safetensors``), or a Hub model id ``"org/name"`` that
                is not a local folder, found through the Hugging Face cache (:func:`resolve_checkpoint`;
                ``revision``, ``cache_dir`` and ``local_files_only`` go there).
            map_location: the device the policy is moved to (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...); one this
                machine lacks is a ``ValueError`` naming it, checked before the files are read.
            allow_legacy: load weights saved without the config digest (radp before it was recorded), with a
                warning. Without the digest nothing ties ``config.json`` to the weights (a config copied from
                another checkpoint loads silently), so by default such a folder is refused; re-save it with
                ``Policy.from_pretrained(d, allow_legacy=True).save_pretrained(d)`` after checking its config.
        """
        device = _check_device(map_location)
        d = resolve_checkpoint(directory, revision, cache_dir, local_files_only)
        (pc, uc, sc), raw = cls._read_config(d)
        wpath = d / WEIGHTS_NAME
        if not wpath.is_file():
            pickled = [p.name for p in d.iterdir() if p.suffix in (".bin", ".pt", ".pth", ".ckpt", ".pkl")]
            hint = f" (found {pickled}: pickled checkpoints are never loaded)" if pickled else ""
            raise ValueError(f"checkpoint {str(d)!r} has no {WEIGHTS_NAME}{hint}")
        try:
            with safe_open(str(wpath), framework="pt") as f:
                meta = f.metadata() or {}
            tensors = load_file(str(wpath), device="cpu")
        except (SafetensorError, OSError, ValueError, RuntimeError) as e:
            raise ValueError(
                f"{wpath} is not a readable safetensors file (truncated, pickled or corrupt): {e}"
            ) from None
        if _DIGEST not in meta:
            if not allow_legacy:
                raise ValueError(
                    f"{wpath} has no config digest (saved by an older radp): nothing ties {CONFIG_NAME} to these "
                    "weights, "
                    "so a config from another checkpoint would load silently. If its config is right, load it with "
                    "allow_legacy=True and re-save it (Policy.from_pretrained(d, allow_legacy=True).save_pretrained(d))"
                )
            warnings.warn(f"{wpath} has no config digest (an older radp): {CONFIG_NAME} is not checked against the "
                          "weights; re-save it with save_pretrained", UserWarning, stacklevel=2)
        elif meta[_DIGEST] != _digest(raw):
            raise ValueError(
                f"{wpath} was saved with another {CONFIG_NAME} than the one in {str(d)!r} (config digest mismatch: "
                "the two files come from different saves, or config.json was edited); re-save with save_pretrained"
            )
        for k, v in tensors.items():
            if v.dtype != torch.float32:
                raise ValueError(f"{wpath}: tensor {k!r} has dtype {v.dtype}, expected float32")
        policy = cls(pc, uc, sc)
        expected = policy.state_dict()
        missing = sorted(set(expected) - set(tensors))
        extra = sorted(set(tensors) - set(expected))
        if missing or extra:
            raise ValueError(f"{wpath}: missing tensors {missing[:8]}, unexpected tensors {extra[:8]}")
        for k, v in expected.items():
            if tuple(tensors[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"{wpath}: tensor {k!r} has shape {tuple(tensors[k].shape)}, expected {tuple(v.shape)}"
                )
            if not torch.isfinite(tensors[k]).all():
                raise ValueError(f"{wpath}: tensor {k!r} contains NaN or inf")
        policy.load_state_dict(tensors, strict=True)
        return policy.to(device).eval()
