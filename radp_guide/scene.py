"""Plain-array descriptions of a scene and of a linearised arm, and the padding that batches them.

:class:`SphereScene` is what an environment says about its obstacles now; :class:`ArmLinearization` is what it
says about its arm (spheres and their gains w.r.t. the end-effector). :func:`sphere_slots` and :func:`arm_slots`
stack B of them into the ``(B, M, ...)`` float32 tensors the terms' slots hold, padding short scenes with spheres
far outside any workspace, which cost exactly nothing (compact-support forms) or ~0 (sigmoid form).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["SphereScene", "ArmLinearization", "sphere_slots", "arm_slots", "FAR", "PAD_RADIUS"]

FAR = 1e3  #: metres: where padding spheres sit
PAD_RADIUS = 0.01  #: metres: their radius


@dataclass(frozen=True)
class SphereScene:
    """The obstacles of one environment now: M spheres (M may be 0).

    Attributes:
        centers: (M, 3) metres; radii: (M,) metres, each > 0; velocities: (M, 3) m/s (default: at rest).
    """

    centers: np.ndarray
    radii: np.ndarray
    velocities: np.ndarray | None = None

    def __post_init__(self) -> None:
        try:
            c, r = (np.asarray(a, dtype=np.float64) for a in (self.centers, self.radii))
            v = np.zeros_like(c) if self.velocities is None else np.asarray(self.velocities, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"a scene needs numeric centers (M, 3) m, radii (M,) m, velocities (M, 3) m/s: {e}") \
                from None
        if c.ndim != 2 or c.shape[1] != 3 or r.shape != (c.shape[0],) or v.shape != c.shape:
            raise ValueError(f"a scene needs centers (M, 3) m, radii (M,) m, velocities (M, 3) m/s; got "
                             f"{c.shape}, {r.shape}, {v.shape}")
        if not (np.isfinite(c).all() and np.isfinite(r).all() and np.isfinite(v).all()):
            raise ValueError("a scene's centers (m), radii (m) and velocities (m/s) must be finite")
        if (r <= 0).any() or (r > 2).any():
            raise ValueError(f"a scene's radii must be in (0, 2] metres, got {r.tolist()}")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "radii", r)
        object.__setattr__(self, "velocities", v)

    @classmethod
    def empty(cls) -> SphereScene:
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))

    def __len__(self) -> int:
        return self.radii.shape[0]


@dataclass(frozen=True)
class ArmLinearization:
    """The arm as K spheres, linearised about its configuration now (what ``LinearizedArm`` needs).

    Attributes:
        centers: (K, 3) m now; radii: (K,) m; gains: (K, 3, 3), sphere displacement per tcp displacement;
        tcp: (3,) m now.
    """

    centers: np.ndarray
    radii: np.ndarray
    gains: np.ndarray
    tcp: np.ndarray


def _stack_scenes(scenes: Sequence[SphereScene], M: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    B = len(scenes)
    c, r, v = np.full((B, M, 3), FAR), np.full((B, M), PAD_RADIUS), np.zeros((B, M, 3))
    for i, s in enumerate(scenes):
        if len(s) > M:
            raise ValueError(f"scenes[{i}] has {len(s)} spheres; this guide was built for at most {M}")
        c[i, : len(s)], r[i, : len(s)], v[i, : len(s)] = s.centers, s.radii, s.velocities
    return c, r, v


def sphere_slots(scenes: Sequence[SphereScene], M: int, lead: float = 0.0) -> dict[str, torch.Tensor]:
    """The ``centers`` (B, M, 3) m, ``radii`` (B, M) m and ``velocities`` (B, M, 3) m/s slots of B scenes, float32;
    scenes with fewer than M spheres padded with far, still spheres; centres moved ``lead`` seconds ahead along
    their velocities."""
    c, r, v = _stack_scenes(scenes, M)
    f32 = np.float32
    return {"centers": torch.from_numpy((c + v * lead if lead else c).astype(f32)),
            "radii": torch.from_numpy(r.astype(f32)), "velocities": torch.from_numpy(v.astype(f32))}


def arm_slots(arms: Sequence[ArmLinearization]) -> dict[str, torch.Tensor]:
    """The :class:`~radp_guide.arm.LinearizedArm` slots of B arms, float32: ``base`` (B, K, 3) m, ``gains``
    (B, K, 3, 3), ``tcp`` (B, 3) m, ``arm_radii`` (B, K) m (every arm must have the same K spheres)."""
    arms = list(arms)
    ks = {len(a.radii) for a in arms}
    if len(ks) != 1:
        raise ValueError(f"every arm needs the same number of spheres, got {sorted(ks)}")
    f32 = np.float32  # NumPy's cast and a shared-memory tensor: a third of torch.tensor's per-call cost
    return {"base": torch.from_numpy(np.stack([a.centers for a in arms]).astype(f32)),
            "gains": torch.from_numpy(np.stack([a.gains for a in arms]).astype(f32)),
            "tcp": torch.from_numpy(np.stack([a.tcp for a in arms]).astype(f32)),
            "arm_radii": torch.from_numpy(np.stack([a.radii for a in arms]).astype(f32))}
