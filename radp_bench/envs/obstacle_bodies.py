"""Obstacles as MuJoCo bodies (issue #30): cameras see them, contact with them is counted exactly.

A scene's obstacles were analytic spheres the simulator never saw. :func:`with_obstacle_slots` adds a pool of
world-fixed bodies to a MuJoCo model as it is compiled (``mujoco.MjSpec``): ``slots`` bodies per shape kind
(sphere, box, capsule, cylinder), named ``obstacle_<kind>_<i>``, each with one geom. :class:`ObstacleBodies` then
places them every step: position, orientation and size are written into the model (for the next ``mj_step``) and
into ``data``'s body and geom poses (for cameras, ray casts and renders now), without recomputing anything else,
so the robot's state is bit for bit what it was without them. An unused slot is parked far below the floor
(:data:`PARKED`), out of every camera's range.

**Contact.** The scene obstacles do not collide physically (``contype = conaffinity = 0``): the arm passes
through a sphere it touches, as before, and every contact is counted exactly by the environment's whole-arm
clearance (python-fcl on the robot's own geometry). This keeps the physics, and with it every earlier table,
bit-identical (``tests/test_obstacle_bodies.py``), and keeps counting from being cut short by a collision that
pushes the arm off. MetaWorld's own walls (``reach-wall-v3`` and the other ``-wall`` tasks) are part of its model
and do collide.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

__all__ = ["KINDS", "PARKED", "with_obstacle_slots", "ObstacleBodies"]

#: shape kinds and their MuJoCo geom types
KINDS = {"sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "box": mujoco.mjtGeom.mjGEOM_BOX,
         "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}
#: metres, world frame: where an unused slot waits
PARKED = (0.0, 0.0, -10.0)
_RGBA = (0.1, 0.8, 0.2, 0.6)
_COMPILED: dict[tuple, mujoco.MjModel] = {}  # (model file, slots) -> the compiled model, copied for every env


def _name(kind: str, i: int) -> str:
    return f"obstacle_{kind}_{i}"


def add_slots(spec: mujoco.MjSpec, slots: dict[str, int]) -> None:
    """Add ``slots[kind]`` parked, non-colliding obstacle bodies of each kind to ``spec``'s world body (appended
    after every existing body and geom, so their ids are unchanged)."""
    for kind, n in slots.items():
        if kind not in KINDS:
            raise ValueError(f"obstacle slot kind must be one of {list(KINDS)}, got {kind!r}")
        for i in range(int(n)):
            body = spec.worldbody.add_body(name=_name(kind, i), pos=list(PARKED))
            body.add_geom(name=_name(kind, i) + "_geom", type=KINDS[kind], size=[0.05, 0.05, 0.05], contype=0,
                          conaffinity=0, group=0, rgba=list(_RGBA))


def with_obstacle_slots(env_cls: type, slots: dict[str, int]) -> type:
    """``env_cls`` (a gymnasium ``MujocoEnv`` class, e.g. a MetaWorld environment) with its model compiled with
    :func:`add_slots` (gymnasium's ``_initialize_simulation``, from the same XML through ``mujoco.MjSpec``).

    MetaWorld's goal-observable classes call ``super(type(self), self).__init__()``, so the override goes one level
    below them: between the class and its base, and the class's own attributes are copied above it."""

    def _initialize_simulation(self):
        key = (self.fullpath, tuple(sorted(slots.items())))
        if key not in _COMPILED:  # compiling the spec takes ~0.2 s; a copy of the compiled model ~1 ms
            spec = mujoco.MjSpec.from_file(self.fullpath)
            add_slots(spec, slots)
            _COMPILED[key] = spec.compile()
        model = copy.deepcopy(_COMPILED[key])  # each env its own: ObstacleBodies.place writes into its model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    (parent,) = env_cls.__bases__
    inner = type(f"{parent.__name__}WithObstacles", (parent,), {"_initialize_simulation": _initialize_simulation})
    own = {k: v for k, v in vars(env_cls).items() if k not in ("__dict__", "__weakref__")}
    return type(f"{env_cls.__name__}WithObstacles", (inner,), own)


class ObstacleBodies:
    """The obstacle slots of a model made by :func:`with_obstacle_slots`, placed by :meth:`place`.

    Args:
        model, data: the MuJoCo model and its data.
        fixed: names of obstacle bodies the model has of its own (MetaWorld's ``"wall"``): never placed, but part
            of :attr:`body_names`.

    Attributes:
        slots: ``{kind: n}`` the model holds; body_names: every slot's body name and then ``fixed`` (a depth
        sensor's ``keep``: what the cameras are prompted to see as obstacles).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, fixed: tuple[str, ...] = ()):
        self.model, self.data = model, data
        self.slots: dict[str, int] = {}
        self._ids: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # kind -> (S,) body ids, (S,) their geom ids
        for kind in KINDS:
            bodies = []
            while True:
                b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, _name(kind, len(bodies)))
                if b < 0:
                    break
                bodies.append(b)
            b = np.array(bodies, dtype=np.int64)
            self._ids[kind], self.slots[kind] = (b, model.body_geomadr[b].astype(np.int64)), len(bodies)
        for name in fixed:
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) < 0:
                raise ValueError(f"fixed obstacle body {name!r} is not in the model")
        self.fixed = tuple(fixed)
        self.body_names = tuple(_name(k, i) for k, n in self.slots.items() for i in range(n)) + self.fixed
        if not self.body_names:
            raise ValueError("the model has no obstacle slots: build its environment with with_obstacle_slots")

    def geom(self, kind: str, i: int) -> int:
        """The geom id of slot ``i`` of ``kind`` (the i-th obstacle of that kind :meth:`place` was given)."""
        return int(self._ids[kind][1][i])

    def place(self, kind: str, centers, sizes, quats=None) -> None:
        """Put the ``kind`` obstacles at ``centers`` (M, 3) m with ``sizes`` (M, 3) m (MuJoCo's geom size: a
        sphere's radius first; a box's half-sizes; a capsule's or cylinder's radius and half-length) and
        orientations ``quats`` (M, 4) w-x-y-z (None: upright); park the kind's other slots. ``ValueError`` when
        M exceeds the kind's slots."""
        if kind not in self._ids:
            raise ValueError(f"obstacle kind must be one of {list(KINDS)}, got {kind!r}")
        b, g = self._ids[kind]  # (S,) body and geom ids
        c = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(sizes, dtype=np.float64)
        s = s.reshape(len(c), -1) if s.size else np.zeros((0, 3))
        s = np.concatenate([s, np.repeat(s[:, :1], 3 - s.shape[1], axis=1)], axis=1) if s.shape[1] < 3 else s
        q = np.tile([1.0, 0.0, 0.0, 0.0], (len(c), 1)) if quats is None else np.asarray(quats, np.float64)
        q = q.reshape(-1, 4)
        if len(c) > len(b):
            raise ValueError(f"{len(c)} {kind} obstacles but the model has {len(b)} {kind} slots "
                             "(with_obstacle_slots(..., slots=))")
        m, d = self.model, self.data
        n = len(c)
        pos = np.tile(np.asarray(PARKED), (len(b), 1))
        pos[:n] = c
        quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(b), 1))
        mat = np.tile(np.eye(3).ravel(), (len(b), 1))
        for j in range(n):  # the placed ones (a few): sizes, bounds, orientations
            quat[j] = q[j] / np.linalg.norm(q[j])
            mujoco.mju_quat2Mat(mat[j], quat[j])
            m.geom_size[g[j]] = s[j]
            m.geom_rbound[g[j]] = _rbound(kind, s[j])
            m.geom_aabb[g[j]] = np.concatenate([np.zeros(3), _half_extent(kind, s[j])])
        m.body_pos[b], m.body_quat[b] = pos, quat  # every slot at once: the parked ones too
        d.xpos[b], d.xquat[b], d.xmat[b] = pos, quat, mat
        d.xipos[b], d.ximat[b] = pos, mat
        d.geom_xpos[g], d.geom_xmat[g] = pos, mat


def _rbound(kind: str, s: np.ndarray) -> float:
    if kind == "sphere":
        return float(s[0])
    if kind == "box":
        return float(np.linalg.norm(s))
    return float(s[0] + s[1]) if kind == "capsule" else float(np.hypot(s[0], s[1]))


def _half_extent(kind: str, s: np.ndarray) -> np.ndarray:
    if kind == "sphere":
        return np.full(3, s[0])
    if kind == "box":
        return s[:3].copy()
    return np.array([s[0], s[0], s[1] + (s[0] if kind == "capsule" else 0.0)])
