"""Point-cloud observations: a DP3-style encoder (Ze et al. 2024, 3D Diffusion Policy) for RA-DP and DP alike.

An observation with a point cloud is still one flat vector (so the history, the normalisers, the datasets and the
samplers are unchanged): ``obs[points_offset : points_offset + 3 P]`` holds P points ``(x, y, z)`` in metres,
point after point, and ``obs[state_dims]`` the robot's proprioception. Any other entries of the vector ride along
for the environment's own use (MetaWorld's full state, which its scripted expert and the guides read) and never
reach the network.

The encoder is DP3's: a shared MLP on each point (3 -> 64 -> 128 -> 256, LayerNorm and ReLU after each layer),
a max over the points, a linear projection to ``out_dim`` with LayerNorm; beside it a small MLP on the
proprioception (``state_dims`` -> 64 -> ``state_out``). Their concatenation per observation step is the feature
the U-Net's global condition is built from (:class:`~radp_core.network.ConditionalUnet1D`). The max makes it
invariant to the order of the points, and to repeated points (a cloud with fewer than P points is padded with
copies of its own points: :func:`radp_bench.perception.fixed_size`).

Points are normalised with one scale and offset per coordinate shared by all points
(:meth:`radp_core.policy.Policy.fit_normalizers`), as DP3 fits its point-cloud normaliser over the last axis only:
per-index statistics would tie meaning to a point's position in the vector.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from radp_guide._checks import check_fields

__all__ = ["PointCloudConfig", "PointCloudEncoder"]


@dataclass
class PointCloudConfig:
    """Where the points and the proprioception are in the observation vector, and the encoder's widths.

    Attributes:
        n_points: P, points per observation (DP3 uses 512 on MetaWorld).
        points_offset: index of the first point's x in the observation vector; the points fill
            ``[points_offset, points_offset + 3 P)``.
        state_dims: indices of the proprioception in the observation vector (MetaWorld: hand xyz and gripper,
            0-3); may be empty.
        widths: the per-point MLP's layer widths (DP3: 64, 128, 256).
        out_dim: the point feature's width after the max and the projection (DP3: 64).
        state_hidden, state_out: the proprioception MLP's widths (DP3: 64, 64).
        layer_norm: LayerNorm after each per-point layer (DP3's MetaWorld setting: on).
    """

    n_points: int = 512
    points_offset: int = 39
    state_dims: tuple[int, ...] = (0, 1, 2, 3)
    widths: tuple[int, ...] = (64, 128, 256)
    out_dim: int = 64
    state_hidden: int = 64
    state_out: int = 64
    layer_norm: bool = True

    def __post_init__(self) -> None:
        check_fields(self)
        self.state_dims = tuple(int(i) for i in self.state_dims)
        self.widths = tuple(int(w) for w in self.widths)
        for name in ("n_points", "out_dim", "state_hidden", "state_out"):
            if getattr(self, name) < 1:
                raise ValueError(f"PointCloudConfig.{name} must be a positive int, got {getattr(self, name)}")
        if self.points_offset < 0:
            raise ValueError(f"PointCloudConfig.points_offset must be an index >= 0, got {self.points_offset}")
        if not self.widths or any(w < 1 for w in self.widths):
            raise ValueError(f"PointCloudConfig.widths must be a non-empty tuple of positive ints, got {self.widths}")
        points = set(range(self.points_offset, self.points_end))
        bad = [i for i in self.state_dims if i < 0 or i in points]
        if bad or len(set(self.state_dims)) != len(self.state_dims):
            raise ValueError(f"PointCloudConfig.state_dims must be distinct indices >= 0 outside the points "
                             f"[{self.points_offset}, {self.points_end}), got {self.state_dims}")

    @property
    def points_end(self) -> int:
        """One past the last point coordinate's index."""
        return self.points_offset + 3 * self.n_points

    @property
    def feature_dim(self) -> int:
        """Width of one observation step's feature: ``out_dim`` + ``state_out`` (or ``out_dim`` alone)."""
        return self.out_dim + (self.state_out if self.state_dims else 0)

    def check_obs_dim(self, obs_dim: int) -> None:
        """``ValueError`` unless the points and the proprioception fit in an observation of ``obs_dim`` values."""
        top = max([self.points_end, *(i + 1 for i in self.state_dims)])
        if obs_dim < top:
            raise ValueError(f"obs_dim={obs_dim} is too small for the point cloud: {self.n_points} points from index "
                             f"{self.points_offset} and state_dims {self.state_dims} need at least {top} values")


def _mlp(widths: list[int], layer_norm: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Linear(a, b), nn.LayerNorm(b) if layer_norm else nn.Identity(), nn.ReLU()]
    return nn.Sequential(*layers)


class PointCloudEncoder(nn.Module):
    """DP3's encoder on flat observation vectors (module docstring).

    Args:
        config: :class:`PointCloudConfig`.

    Shapes: ``forward(obs)``: obs (..., Do) normalised observations -> (..., ``config.feature_dim``).
    """

    def __init__(self, config: PointCloudConfig):
        super().__init__()
        self.config = config
        self.point_mlp = _mlp([3, *config.widths], config.layer_norm)
        self.project = nn.Sequential(nn.Linear(config.widths[-1], config.out_dim), nn.LayerNorm(config.out_dim))
        self.state_mlp = None
        if config.state_dims:
            self.state_mlp = nn.Sequential(nn.Linear(len(config.state_dims), config.state_hidden), nn.ReLU(),
                                           nn.Linear(config.state_hidden, config.state_out))
        self.register_buffer("state_index", torch.tensor(config.state_dims, dtype=torch.long), persistent=False)

    def points(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (..., Do) -> its points (..., P, 3)."""
        c = self.config
        return obs[..., c.points_offset : c.points_end].unflatten(-1, (c.n_points, 3))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs (..., Do) normalised -> features (..., feature_dim); invariant to the order of the points."""
        feat = self.project(self.point_mlp(self.points(obs)).amax(dim=-2))
        if self.state_mlp is None:
            return feat
        return torch.cat([feat, self.state_mlp(obs.index_select(-1, self.state_index))], dim=-1)
