"""Forward kinematics (pytorch-kinematics) and joint-space collision guidance for the Sawyer arm.

The Sawyer chain is built at run time from MetaWorld's own assets: a robot-only MJCF that includes
MetaWorld's ``basic_scene.xml``, ``xyz_base_dependencies.xml`` and ``xyz_base.xml`` (the arm on its
pedestal, no task objects, whose free joints pytorch-kinematics cannot parse). Only the XML text is built;
nothing is written into the installed package. Joints ``right_j0 .. right_j6`` (radians); the chain ends at
``right_hand``. Frames are in MetaWorld's world frame (metres).

Sphere approximation of the arm (:data:`SAWYER_SEGMENTS`): the arm is covered by the segments between
consecutive frame origins ``right_l0 -> right_l1 -> ... -> right_l6 -> right_hand``; each segment is a
capsule of the listed radius (used exactly by the fcl checks in :mod:`radp_guide.collision`) and, for
guidance, ``spheres_per_segment`` spheres of that radius evenly spaced along it (end points included).
The radii are conservative estimates of the link shells (5 to 8 cm).
"""

from __future__ import annotations

import contextlib
import functools
import os

import torch

from radp_guide._checks import as_data, integer, positive
from radp_guide.arm import ArmRepel
from radp_guide.geometry import Spheres, dist, squared_hinge

__all__ = [
    "SAWYER_JOINTS", "SAWYER_FRAMES", "SAWYER_SEGMENTS", "sawyer_mjcf", "sawyer_chain", "ForwardKinematics",
    "JointCollision", "LinkSpheres",
]

SAWYER_JOINTS = tuple(f"right_j{i}" for i in range(7))
SAWYER_FRAMES = (*(f"right_l{i}" for i in range(7)), "right_hand")
#: (from frame, to frame, capsule radius in metres)
SAWYER_SEGMENTS = (
    ("right_l0", "right_l1", 0.08),
    ("right_l1", "right_l2", 0.07),
    ("right_l2", "right_l3", 0.07),
    ("right_l3", "right_l4", 0.06),
    ("right_l4", "right_l5", 0.06),
    ("right_l5", "right_l6", 0.05),
    ("right_l6", "right_hand", 0.05),
)

_ROBOT_ONLY = """<mujoco>
  <include file="../scene/basic_scene.xml"/>
  <include file="../objects/assets/xyz_base_dependencies.xml"/>
  <worldbody><include file="../objects/assets/xyz_base.xml"/></worldbody>
</mujoco>"""


def sawyer_mjcf() -> tuple[str, str]:
    """(robot-only MJCF text, the folder its relative includes resolve from: MetaWorld's assets/sawyer_xyz)."""
    try:
        import metaworld
    except ImportError as e:  # pragma: no cover - metaworld is a dependency of the project
        raise ImportError("the Sawyer model is built from MetaWorld's assets: pip install metaworld") from e
    return _ROBOT_ONLY, os.path.join(os.path.dirname(metaworld.__file__), "assets", "sawyer_xyz")


@functools.lru_cache(maxsize=4)
def _chain(dtype: torch.dtype):
    import pytorch_kinematics as pk

    xml, folder = sawyer_mjcf()
    with contextlib.chdir(folder):  # MuJoCo resolves <include> relative to the working directory here
        chain = pk.build_serial_chain_from_mjcf(xml, "right_hand")
    return chain.to(dtype=dtype)


def sawyer_chain(dtype: torch.dtype = torch.float32):
    """The Sawyer arm as a ``pytorch_kinematics.SerialChain`` (cached per dtype)."""
    return _chain(dtype)


class ForwardKinematics:
    """Batched FK: joint trajectories (B, H, J) radians -> frame positions in metres.

    Args:
        chain: a pytorch-kinematics serial chain (default: :func:`sawyer_chain` in float32).
        link: frame name for ``__call__`` (default the chain's end, ``right_hand``).

    ``__call__(q)`` returns (B, H, 3) positions of ``link``; :meth:`positions` returns (B, H, F, 3) for
    several frames. (B, H) is flattened to (B*H,) for one batched FK call, then reshaped back.
    """

    def __init__(self, chain=None, link: str = "right_hand"):
        self.chain = chain if chain is not None else sawyer_chain()
        self.joints = tuple(self.chain.get_joint_parameter_names())
        self.in_dim = len(self.joints)
        self.link = link
        names = set(self.chain.get_frame_names(exclude_fixed=False))
        if link not in names:
            raise ValueError(f"link {link!r} is not a frame of the chain; frames: {sorted(names)}")

    def _check(self, q: torch.Tensor) -> None:
        if q.ndim != 3 or q.shape[-1] != self.in_dim:
            raise ValueError(f"joint trajectory must have shape (B, H, {self.in_dim}) in radians, got {tuple(q.shape)}")

    def positions(self, q: torch.Tensor, frames: tuple[str, ...]) -> torch.Tensor:
        """q (B, H, J) radians -> (B, H, F, 3) metres for the named frames."""
        self._check(q)
        B, H, J = q.shape
        chain = self.chain
        if chain.dtype != q.dtype or chain.device != str(q.device) and chain.device != q.device:
            chain = chain.to(dtype=q.dtype, device=q.device)
        tf = chain.forward_kinematics(q.reshape(B * H, J), end_only=False)
        missing = [f for f in frames if f not in tf]
        if missing:
            raise ValueError(f"frames {missing} not in the chain's FK output {sorted(tf)}")
        pos = torch.stack([tf[f].get_matrix()[:, :3, 3] for f in frames], dim=1)
        return pos.reshape(B, H, len(frames), 3)

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        return self.positions(q, (self.link,))[:, :, 0]


def segment_spheres(points: torch.Tensor, n: int) -> torch.Tensor:
    """points (..., S+1, 3) segment end points -> (..., S*n, 3) sphere centres evenly spaced on each segment."""
    t = torch.linspace(0.0, 1.0, n, dtype=points.dtype, device=points.device).view(n, 1)
    a, b = points[..., :-1, :].unsqueeze(-2), points[..., 1:, :].unsqueeze(-2)  # (..., S, 1, 3)
    return (a + (b - a) * t).flatten(-3, -2)


class _FKSpheres:
    """The arm's collision spheres of a joint trajectory: q (B, H, J) rad -> centres (B, H, S, 3), radii (1, 1, S)."""

    def __init__(self, fk: ForwardKinematics, segments, n: int):
        self.fk, self.n, self.in_dim = fk, n, fk.in_dim
        self.frames = (segments[0][0], *(s[1] for s in segments))
        self.link_radii = torch.tensor([s[2] for s in segments]).repeat_interleave(n)

    def __call__(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pts = self.fk.positions(q, self.frames)
        return segment_spheres(pts, self.n), self.link_radii.to(q).view(1, 1, -1)


class LinkSpheres:
    """The arm's collision spheres fixed in its link frames: q (B, H, J) rad -> centres (B, H, K, 3) m, radii.

    Args:
        fk: :class:`ForwardKinematics` of the arm; spheres: ``{frame: (centres (n, 3) m in that frame's
            coordinates, radii (n,) m)}`` (e.g. spheres fitted to each link's collision mesh).

    Each sphere's world centre is ``R_f(q) c + t_f(q)`` with the frame's FK pose; one batched FK call for all frames.
    """

    def __init__(self, fk: ForwardKinematics, spheres: dict):
        if not spheres:
            raise ValueError("LinkSpheres needs at least one frame with spheres")
        names = set(fk.chain.get_frame_names(exclude_fixed=False))
        missing = [f for f in spheres if f not in names]
        if missing:
            raise ValueError(f"frames {missing} are not frames of the chain; frames: {sorted(names)}")
        self.fk, self.in_dim, self.frames = fk, fk.in_dim, tuple(spheres)
        cs, rs, idx = [], [], []
        for i, f in enumerate(self.frames):
            c = torch.as_tensor(spheres[f][0], dtype=torch.float64).reshape(-1, 3)
            r = torch.as_tensor(spheres[f][1], dtype=torch.float64).reshape(-1)
            if r.shape[0] != c.shape[0] or not (r > 0).all():
                raise ValueError(f"frame {f!r}: centres must be (n, 3) m and radii (n,) m > 0, got "
                                 f"{tuple(c.shape)} and {tuple(r.shape)}")
            cs.append(c)
            rs.append(r)
            idx += [i] * len(r)
        self.local, self.radii = torch.cat(cs), torch.cat(rs)
        self.frame_index = torch.tensor(idx)

    def __len__(self) -> int:
        return self.radii.shape[0]

    def __call__(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.fk._check(q)
        B, H, J = q.shape
        chain = self.fk.chain
        if chain.dtype != q.dtype:
            chain = chain.to(dtype=q.dtype, device=q.device)
        tf = chain.forward_kinematics(q.reshape(B * H, J), end_only=False)
        mats = torch.stack([tf[f].get_matrix() for f in self.frames], dim=1)[:, self.frame_index]  # (N, K, 4, 4)
        p = (mats[..., :3, :3] @ self.local.to(q).unsqueeze(-1)).squeeze(-1) + mats[..., :3, 3]
        return p.reshape(B, H, -1, 3), self.radii.to(q).view(1, 1, -1)


class JointCollision(ArmRepel):
    """Keep the whole arm clear of obstacle spheres, for joint-space trajectories (B, H, 7) radians.

    FK maps each configuration to the arm's collision spheres (see the module docstring), and each pair
    (arm sphere i, obstacle j) costs ``omega * (relu(margin - s_ij) / margin)^2`` with the signed distance
    ``s_ij = ||p_i - c_j|| - r_i - R_j`` (metres): :class:`~radp_guide.arm.ArmRepel` with a forward-kinematics
    map. Slots ``centers``, ``radii``, ``velocities`` update the obstacles.

    Args:
        obstacles: :class:`~radp_guide.terms.Spheres`; fk: :class:`ForwardKinematics` (Sawyer by default);
        margin: metres; omega: weight; spheres_per_segment: >= 2; segments: (from, to, radius) triples;
        link_spheres: instead of segments, spheres fixed in the link frames, ``{frame: (centres (n, 3) m,
        radii (n,) m)}`` (:class:`LinkSpheres`, e.g. fitted to the collision meshes);
        swept: also check the straight joint-space segments from the measured configuration (slot ``measured``,
        (J,) or (B, J) rad) to each of the first ``swept`` planned configurations, at ``swept_samples`` interior
        points each, charged to that step. A position-controlled arm lags its command and cuts the corner
        between where it is and where it is sent; these segments are where it actually passes (0: off).
        anchor: None (default), or a configuration (J,) or (B, J) radians (slot ``anchor``) whose own cost is free:
            each pair (arm sphere k, obstacle j) is charged only ``relu(cost_hkj - cost_kj(anchor))``, the swept
            segments' pairs too (:class:`~radp_guide.arm.ArmRepel`'s ``anchor``, in joint space). An anchor at the
            configuration that grasps an object, or that holds it at its goal, lets the arm come as close to the
            obstacles as that configuration itself needs, instead of being pushed off it on every tick.
    """

    def __init__(self, obstacles: Spheres, fk: ForwardKinematics | None = None, margin: float = 0.05,
                 omega: float = 1.0, spheres_per_segment: int = 3, segments=SAWYER_SEGMENTS, name: str | None = None,
                 link_spheres: dict | None = None, swept: int = 0, swept_samples: int = 2, measured=None,
                 anchor=None):
        if not isinstance(obstacles, Spheres):
            raise ValueError(f"JointCollision needs a Spheres obstacle set, got {type(obstacles).__name__}")
        positive(margin, "margin", "metres")
        positive(omega, "omega", "dimensionless")
        n = integer(spheres_per_segment, "spheres_per_segment", low=2)
        fk = fk or ForwardKinematics()
        arm = LinkSpheres(fk, link_spheres) if link_spheres is not None else _FKSpheres(fk, segments, n)
        super().__init__(obstacles, arm, margin=margin, omega=omega, name=name or "joint_collision", anchor=anchor)
        self.fk, self.n, self.frames = fk, n, self.arm.frames
        self.link_radii = self.arm.radii if link_spheres is not None else self.arm.link_radii
        self.swept = integer(swept, "swept", low=0)
        self.swept_samples = integer(swept_samples, "swept_samples", low=1)
        self.measured = None
        if self.swept:
            self.slots = (*self.slots, "measured")
            if measured is not None:
                self._set_many({"measured": measured})

    def _set_anchor(self, value) -> None:
        q = as_data(value, "anchor")
        J = self.arm.in_dim
        if q.ndim not in (1, 2) or q.shape[-1] != J:
            raise ValueError(f"anchor must be a configuration ({J},) or (B, {J}) in radians, got {tuple(q.shape)}")
        self.anchor = q

    def _set_many(self, values):
        values = dict(values)
        if "measured" in values:
            q = as_data(values.pop("measured"), "measured")
            if q.ndim not in (1, 2) or q.shape[-1] != self.fk.in_dim:
                raise ValueError(f"measured must be ({self.fk.in_dim},) or (B, {self.fk.in_dim}) radians, got "
                                 f"{tuple(q.shape)}")
            self.measured = q
        if values:
            super()._set_many(values)

    def _slot_values(self):
        out = super()._slot_values()
        if self.swept:
            out["measured"] = self.measured
        return out

    def _cost(self, traj):
        cost = super()._cost(traj)
        if not self.swept or self.measured is None:
            return cost
        B, H, J = traj.shape
        L, S = min(self.swept, H), self.swept_samples
        q = self.measured.to(traj).expand(B, J).view(B, 1, 1, J)
        t = torch.arange(1, S + 1, dtype=traj.dtype, device=traj.device).view(1, 1, S, 1) / (S + 1)
        mids = q + t * (traj[:, :L].unsqueeze(2) - q)  # (B, L, S, J)
        p, r = self.arm(mids.reshape(B, L * S, J))  # (B, L*S, K, 3)
        c, R = self.obstacles.predicted(H, traj)  # (b, H, M, 3): the step's sphere positions
        c = c[:, :L].repeat_interleave(S, dim=1)  # (b, L*S, M, 3)
        gap = dist(p.unsqueeze(3), c.unsqueeze(2)) - r.unsqueeze(-1) - R.unsqueeze(2)
        hinge = squared_hinge(self.margin - gap, self.margin)  # (B, L*S, K, M)
        free = self._anchor_hinge(traj, c, R, None)
        if free is not None:
            hinge = torch.relu(hinge - free)
        extra = self.omega * hinge.sum((-1, -2))  # (B, L*S)
        return torch.cat([cost[:, :L] + extra.view(B, L, S).sum(-1), cost[:, L:]], dim=1)

    def arm_spheres(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q (B, H, J) -> centres (B, H, S, 3) metres and radii (S,) metres of the arm's spheres."""
        p, r = self.arm(q)
        return p, r.reshape(-1)
