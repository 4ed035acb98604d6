"""Guides built from a typed spec and bound to a task's environments.

:class:`GuideSpec` says which guide a guided method uses: ``avoid`` (a
:class:`~radp_guide.recipe.AvoidConfig`, the Cartesian avoidance of a scene of spheres) or ``joint`` (a
:class:`~radp_guide.recipe.JointConfig`, a joint-space arm's), each nesting its terms' configs. The task builds it
(:meth:`radp_bench.task.Task.guide`): :class:`SceneGuide` adapts B environments of a Cartesian task to the
library's :class:`~radp_guide.recipe.SceneAvoidance` (their scenes, end-effectors, goals and arm linearisations as
plain arrays every tick); :class:`JointSceneGuide` is the joint-space guide.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np
import torch

from radp_bench.perception import PerceivedScenes, PerceptionConfig
from radp_guide import AvoidConfig, JointConfig, SceneAvoidance, Spheres, SphereScene, Term
from radp_guide._checks import check_fields
from radp_guide.scene import FAR, sphere_slots

if TYPE_CHECKING:
    from radp_bench.task import Task

__all__ = ["LevelWeight", "GraspConfig", "GuideSpec", "SceneGuide", "JointSceneGuide", "ShieldGuard", "DeltaGuard",
           "DeltaPointGuide", "Offset"]


class LevelWeight(StrEnum):
    """``signal``: weight each action's cost by ``policy.noise.signal_rate`` of its level; ``none``: unweighted."""

    SIGNAL = "signal"
    NONE = "none"


@dataclass(frozen=True)
class GraspConfig:
    """How the guide treats an object the policy grasps (a task with ``guide_anchor`` and ``in_grasp_zone``: the
    grasp-and-lift, issue #30): the delta-action guide (:class:`DeltaPointGuide`, MetaWorld's) and the joint-space
    guide (:class:`JointSceneGuide`, the Franka's) take it.

    The policy learned its grasp from obstacle-free demonstrations, and a guide that pushes the hand a few
    centimetres aside while it descends onto the object makes it close its gripper on nothing: the grasp-and-lift's
    validation missed the goal in 70-80 % of the episodes with obstacles moving past, against 24 % with ``zone``.

    Attributes:
        zone: metres, or None: while the tcp is within this horizontal distance of the object and the object is
            not carried yet (the task's ``in_grasp_zone``: the grasp-and-lift's puck is carried once lifted or held
            in the closed gripper), the guide charges nothing there (the repulsion and the line of sight): the grasp
            is the policy's. The safety filter still keeps every protected point at its margin. The joint-space
            guide: its collision terms charge nothing there (the speed and joint limits stay).
        anchor: the repulsion charges each body point only what it costs beyond its cost with the tcp where the
            task's ``guide_anchor`` says (the grasp of the object until it is carried, then the goal with the object
            held): :class:`~radp_guide.shapes.RepelPoints`' ``obstacle_anchor``. The joint-space guide: each
            collision pair only beyond its cost at the task's ``joint_anchor`` configuration (the same two).
        height: metres, or None: the zone ends this high above the object (the tcp's height over the object's
            centre; None: at any height), so the hand is still guided where it waits above the object before its
            descent (the Franka's pre-grasp is 12 cm up, beside obstacles on the carrying path).
    """

    zone: float | None = 0.08
    anchor: bool = True
    height: float | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if self.zone is not None and not 0 < self.zone <= 0.5:
            raise ValueError(f"GraspConfig.zone must be None or in (0, 0.5] metres, got {self.zone}")
        if self.height is not None and not 0 < self.height <= 0.5:
            raise ValueError(f"GraspConfig.height must be None or in (0, 0.5] metres above the object, got "
                             f"{self.height}")


@dataclass(frozen=True)
class GuideSpec:
    """A guided method's guide: exactly one of ``avoid`` (Cartesian tasks) and ``joint`` (joint-space tasks).

    Attributes:
        avoid: the Cartesian obstacle avoidance (:class:`~radp_guide.recipe.AvoidConfig`: repulsion, line of sight,
            arm, smoothness, safety filter; each None = off); None on a joint-space task.
        joint: the joint-space avoidance (:class:`~radp_guide.recipe.JointConfig`); None on a Cartesian task.
        level_weight: see :class:`LevelWeight`.
        perception: the obstacles from depth cameras, as point spheres (:class:`~radp_bench.perception.
            PerceptionConfig`), for the terms and the safety filter alike (a joint-space guide: its collision terms,
            where the task's environments have cameras and obstacle bodies); None: the environment's scene itself
            (the oracle: exact centres, radii and velocities).
        grasp: an object the policy grasps (:class:`GraspConfig`); None: off. Tasks with an object to grasp only
            (``in_grasp_zone``: ``mw-pick-place-obstacles``, ``franka-pick``).
    """

    avoid: AvoidConfig | None = AvoidConfig()
    joint: JointConfig | None = None
    level_weight: LevelWeight = LevelWeight.SIGNAL
    perception: PerceptionConfig | None = None
    grasp: GraspConfig | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        try:
            object.__setattr__(self, "level_weight", LevelWeight(self.level_weight))
        except ValueError:
            raise ValueError(f"GuideSpec.level_weight must be one of {[e.value for e in LevelWeight]}, "
                             f"got {self.level_weight!r}") from None
        if self.avoid is not None and not isinstance(self.avoid, AvoidConfig):
            raise ValueError(f"GuideSpec.avoid must be an AvoidConfig or None, got {self.avoid!r}")
        if self.joint is not None and not isinstance(self.joint, JointConfig):
            raise ValueError(f"GuideSpec.joint must be a JointConfig or None, got {self.joint!r}")
        if (self.avoid is None) == (self.joint is None):
            raise ValueError("GuideSpec needs exactly one of avoid (a Cartesian task's AvoidConfig) and joint (a "
                             "joint-space task's JointConfig)")

    @property
    def margin(self) -> float:
        """Metres: the end-effector repulsion's margin (Cartesian), else the joint collision margin; the rollout's
        reaction clock starts there."""
        return self.avoid.repel.margin if self.avoid is not None else 0.05

    def level_weights(self, signal_rate: Callable[[torch.Tensor], torch.Tensor] | None):
        """The weight function the guide is multiplied by: ``signal_rate`` for ``SIGNAL``, None for ``NONE``."""
        if self.level_weight is LevelWeight.SIGNAL:
            if signal_rate is None:
                raise ValueError("GuideSpec.level_weight='signal' needs the policy's signal rate (level_weight=)")
            return signal_rate
        return None


class SceneGuide:
    """The Cartesian guide of B environments of a task: :class:`~radp_guide.recipe.SceneAvoidance` of
    ``spec.avoid``, fed from the environments every tick (:meth:`update`).

    Args:
        spec: the guide (``spec.avoid`` must be set); task: gives the observation parts ``"ee"`` and ``"goal"``;
        scenes: the B environments' scenes at reset (their largest sphere count sets M); dt: seconds per control
        step; max_speed: the end-effector's max speed per axis (m/s); level_weight: ``levels (B, H) -> (B, H)``,
        used when ``spec.level_weight`` is ``SIGNAL``; arms: with ``spec.avoid.arm``, a function returning the B
        environments' :class:`~radp_guide.scene.ArmLinearization` now (called at construction and every update);
        perceive: a :class:`~radp_bench.perception.PerceivedScenes` (``spec.perception``): every update reads the
        scenes from it, and the scenes handed to :meth:`update` (the environments' own) are not used.

    Attributes:
        term: the DSL expression (the samplers' ``guide``); shield: the safety filter or None (see
        :class:`~radp_guide.recipe.SceneAvoidance`); avoidance: the library object itself.
    """

    def __init__(self, spec: GuideSpec, task: Task, scenes: Sequence[SphereScene], dt: float, max_speed: float,
                 level_weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 arms: Callable[[], Sequence] | None = None, perceive: PerceivedScenes | None = None):
        if spec.avoid is None:
            raise ValueError(f"task {task.name!r} is Cartesian: its guide needs GuideSpec.avoid (an AvoidConfig), "
                             "not GuideSpec.joint")
        if spec.grasp is not None:
            raise ValueError(f"GuideSpec.grasp is for tasks that grasp an object (mw-pick-place-obstacles, "
                             f"franka-pick); task {task.name!r} has none: leave it None")
        self.spec, self.task = spec, task
        self.arms = arms if spec.avoid.arm is not None else None
        self.perceive = perceive
        if perceive is not None:
            scenes = perceive()
        self.avoidance = SceneAvoidance(spec.avoid, scenes, dt, max_speed,
                                        arms=None if self.arms is None else self.arms(),
                                        level_weight=spec.level_weights(level_weight),
                                        capacity=1 if perceive is None else perceive.M)
        self.term, self.shield, self.B, self.M = (self.avoidance.term, self.avoidance.shield, self.avoidance.B,
                                                  self.avoidance.M)
        self.lead = 0.0  # seconds the term sees the spheres ahead (a delayed plan's first action executes then)

    def update(self, scenes: Sequence[SphereScene] | None, obs: np.ndarray) -> None:
        """The scenes of the B environments (with ``perceive``: what their cameras see now, and ``scenes`` is not
        used, may be None), and the ee and the goal of obs (B, Do), into the slots."""
        if self.perceive is not None:
            scenes = self.perceive()
        elif scenes is None:
            raise ValueError("SceneGuide.update needs the B scenes (it perceives none: GuideSpec.perception is None)")
        self.avoidance.update(scenes, self.task.part(obs, "ee"), self.task.part(obs, "goal"),
                              arms=None if self.arms is None else self.arms(), lead=self.lead)


class ShieldGuard:
    """A guide's safety filter as the control loop's per-tick guard (:data:`radp_core.realtime.Guard`): at every
    tick it filters the action about to execute with that tick's measured end-effector, whatever the policy's
    latency (instead of filtering a whole chunk, inside the policy call, with the state the call started from).

    Args:
        shield: a :class:`~radp_guide.shield.SafetyFilter` (e.g. :attr:`SceneGuide.shield`; its spheres and arm
            map are refreshed by whoever refreshes the guide, e.g. the rollout's ``guide.update`` before each tick).
        task: gives the observation part ``"ee"``.
        refresh: optional ``refresh(obs (B, Do))`` called first at every tick (a deployment loop refreshing the
            filter's own spheres and arm map from the latest measurement).

    With ``momentum`` > 0 (:class:`~radp_guide.recipe.ShieldConfig`'s) the guard also places the filter's barriers
    ahead of the measured end-effector: at ``ee + momentum * (ee - ee one tick ago)`` (m; the filter's ``settle`` slot),
    since an arm behind an integrating actuator (MetaWorld's mocap) keeps moving after its command changes: it
    trails its target by up to ~3 cm at 1 cm per step and overshoots a stop by about that much.
    """

    def __init__(self, shield, task: Task, refresh: Callable[[np.ndarray], None] | None = None,
                 max_change: float | None = None, momentum: float = 0.0):
        self.shield, self.task, self.refresh, self.max_change = shield, task, refresh, max_change
        self.momentum = float(momentum)
        self._last: np.ndarray | None = None
        self._prev_ee: np.ndarray | None = None  # (B, 3) m, the end-effector one tick ago

    def reset(self) -> None:
        self.shield.reset()
        self._last = self._prev_ee = None

    def __call__(self, action: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """action (B, 3) m, obs (B, Do) of this tick -> the filtered action (B, 3) m (with ``max_change``: first
        moved to within that many metres of the last action this guard let through)."""
        if self.refresh is not None:
            self.refresh(obs)
        a = np.asarray(action, dtype=np.float64)
        if self.max_change is not None and self._last is not None and self._last.shape == a.shape:
            step = a - self._last
            norm = np.linalg.norm(step, axis=-1, keepdims=True)
            a = np.where(norm > self.max_change, self._last + step * (self.max_change / np.maximum(norm, 1e-12)), a)
        f32 = np.float32  # the filter's data as the guide's slots hold them (float32), its arithmetic float64
        ee = np.asarray(self.task.part(obs, "ee"), dtype=np.float64)
        ahead = {}
        if self.momentum > 0:
            prev = ee if self._prev_ee is None or self._prev_ee.shape != ee.shape else self._prev_ee
            ahead = {"settle": (ee + self.momentum * (ee - prev)).astype(f32)}
            self._prev_ee = ee.copy()
        self.shield.set(current=ee.astype(f32), **ahead)
        cmd = a.astype(f32)
        out = self.shield.filter_array(cmd)  # NumPy in and out: no torch call on the control tick
        out = (cmd if out is None else out).astype(np.float64)
        self._last = out.copy()
        return out


class JointSceneGuide:
    """The guide of a joint-space task, bound to its scenes: one line of the DSL,

    ``(JointCollision(spheres, fk, link_spheres) [+ JointCollision(carried, fk, held)] + SpeedLimit(v_max, dt,
    per_axis=True) + JointLimits(low, high)) * level_weight``

    i.e. every link sphere of the arm (placed by forward kinematics of each planned configuration) kept
    ``spec.joint.margin`` clear of every obstacle sphere (weight ``spec.joint.weight``), per-joint speed limits
    from the last command (slot ``current``, refreshed from the observation's ``"command"`` part), and the joint
    ranges with ``limit_margin`` to spare. With ``held`` (an object the hand carries, e.g. the grasp-and-lift's
    cube) its spheres are charged too, but only in the environments where the task's ``carries(obs)`` says the
    object is held: before the grasp there is nothing there. With ``spec.grasp`` (:class:`GraspConfig`; its
    ``zone``, the task's ``in_grasp_zone``) the collision terms charge nothing while the hand is over the object
    it is about to grasp: the grasp is the policy's (the speed and joint limits stay); with its ``anchor``, every
    collision pair is charged only beyond its cost at the task's ``joint_anchor(obs)`` (the configuration grasping
    the object until it is carried, then holding it at the goal; :class:`~radp_guide.kinematics.JointCollision`'s
    ``anchor``).

    Args:
        spec: :class:`GuideSpec` with ``joint`` (a :class:`~radp_guide.recipe.JointConfig`) set;
        task: its observation parts ``"q"`` and ``"command"`` (and ``carries`` / ``in_grasp_zone`` /
        ``joint_anchor`` with ``held`` / ``spec.grasp``); scenes: the B environments' scenes at reset;
        fk: a :class:`~radp_guide.kinematics.ForwardKinematics` of the arm;
        link_spheres: ``{frame: (centres (n, 3), radii (n,))}`` metres;
        v_max: (J,) rad/s; dt: seconds per step; low, high: (J,) rad; level_weight: as for
        :class:`SceneGuide`; limit_margin: rad; servo: ``(a, b)`` coefficients of the task's servo model, needed
        by ``spec.joint.servo`` other than ``"off"``; perceive: a :class:`~radp_bench.perception.PerceivedScenes`
        (``spec.perception``): the obstacle spheres are the points the environments' depth cameras see, read at every
        :meth:`update` (None: ``scenes`` as given); action_dim: A, the plan's action dimension where it exceeds the J
        joints (a gripper command after them): the terms charge its first J values
        (:class:`~radp_guide.motion.Leading`; None: A = J); held: ``{frame: (centres (n, 3), radii (n,))}`` metres,
        the carried object's spheres in the link frames (None: no object).
    """

    def __init__(self, spec: GuideSpec, task: Task, scenes: Sequence[SphereScene], fk, link_spheres: dict,
                 v_max, dt: float, low, high, level_weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 limit_margin: float = 0.05, servo=None, perceive: PerceivedScenes | None = None,
                 action_dim: int | None = None, held: dict | None = None):
        from radp_guide import JointCollision, JointLimits, Leading, ServoModel, SpeedLimit

        j = spec.joint
        if j is None:
            raise ValueError(f"task {task.name!r} is joint space: its guide needs GuideSpec.joint (a JointConfig); "
                             "GuideSpec.avoid (repulsion, line of sight, safety filter, lanes) is for Cartesian tasks")
        if j.servo != "off" and servo is None:
            raise ValueError("JointConfig.servo needs the task's servo coefficients (servo=(a, b))")
        g = spec.grasp
        if g is not None:
            if not hasattr(task, "in_grasp_zone"):
                raise ValueError(f"GuideSpec.grasp needs a task with an object to grasp (in_grasp_zone); task "
                                 f"{task.name!r} has none: leave it None")
            if g.anchor and not hasattr(task, "joint_anchor"):
                raise ValueError(f"GraspConfig.anchor on a joint-space task needs its joint_anchor (the configuration "
                                 f"whose cost is free); task {task.name!r} has none: anchor=False")
        if held is not None and not hasattr(task, "carries"):
            raise ValueError(f"held spheres need a task that says when the object is carried (carries); task "
                             f"{task.name!r} has none")
        self.spec, self.task, self.swept, self.lead = spec, task, j.swept, j.lead * dt
        self.grasp = g
        self.perceive = perceive
        if perceive is not None:
            scenes = perceive()
        self.B = len(scenes)
        self.M = perceive.M if perceive is not None else max(1, max(len(s) for s in scenes))
        f32 = torch.float32
        J = len(np.asarray(low).reshape(-1))
        self.servo, self._last_q = None, None
        if j.servo != "off":
            self.servo = ServoModel(torch.as_tensor(np.asarray(servo[0]), dtype=f32),
                                    torch.as_tensor(np.asarray(servo[1]), dtype=f32), measured=torch.zeros(self.B, J))

        def collision(sph: Spheres, spheres: dict, name: str) -> Term:
            def one(suffix: str = "") -> Term:
                swept = {} if suffix else {"swept": j.swept, "measured": torch.zeros(self.B, J)}
                anchor = {"anchor": torch.zeros(self.B, J)} if g is not None and g.anchor else {}
                return JointCollision(sph, fk=fk, link_spheres=spheres, margin=j.margin, omega=j.weight,
                                      name=name + suffix, **swept, **anchor)

            if self.servo is None:
                return one()
            if j.servo == "replace":
                return one().through(self.servo)
            return one() + one("_servo").through(self.servo)

        slots = sphere_slots(scenes, self.M)
        collide = collision(Spheres(*slots.values(), dt=dt), link_spheres, "joint_collision")
        self._held = None
        if held is not None:  # its own sphere set: filled with the obstacles only where the object is carried
            self._held = Spheres(*slots.values(), dt=dt)
            collide = collide + collision(self._held, held, "held_collision")
        term: Term = (collide
                      + SpeedLimit(torch.as_tensor(np.asarray(v_max), dtype=f32), dt, dim=J, per_axis=True,
                                   current=torch.zeros(self.B, J), name="speed")
                      + JointLimits(torch.as_tensor(np.asarray(low), dtype=f32),
                                    torch.as_tensor(np.asarray(high), dtype=f32), margin=limit_margin))
        if action_dim is not None and action_dim != J:
            term = term.through(Leading(J, action_dim))
        weights = spec.level_weights(level_weight)
        self.term = term if weights is None else term * weights
        self.shield = None  # a joint-space guide filters no command

    def update(self, scenes: Sequence[SphereScene] | None, obs: np.ndarray) -> None:
        """Write the B scenes (with ``perceive``: what the cameras see now, and ``scenes`` is not read) into the
        sphere slots and the last commands of obs (B, Do) into ``current``."""
        if self.perceive is not None:
            scenes = self.perceive()
        f32 = torch.float32
        q = torch.as_tensor(self.task.part(obs, "q"), dtype=f32)
        if self.servo is not None:  # where the arm is now and was one step ago (at rest on the first tick)
            prev = q if self._last_q is None or self._last_q.shape != q.shape else self._last_q
            self.servo.set_state(q, prev)
            self._last_q = q.clone()
        slots = sphere_slots(scenes, self.M, self.lead)
        if self.grasp is not None and self.grasp.zone is not None:  # over the object: the grasp is the policy's
            slots = _far_where(slots, self.task.in_grasp_zone(obs, self.grasp.zone, self.grasp.height))
        extra = {"measured": q} if self.swept else {}
        if self.grasp is not None and self.grasp.anchor:  # the grasp's configuration, then the goal's, is free
            extra["anchor"] = torch.as_tensor(self.task.joint_anchor(obs), dtype=f32)
        self.term.update(**slots, current=torch.as_tensor(self.task.part(obs, "command"), dtype=f32), **extra)
        if self._held is not None:  # the slots above went to every sphere set; the object's only where carried
            self._held.set(**_far_where(slots, ~np.asarray(self.task.carries(obs), dtype=bool)))


def _far_where(slots: dict[str, torch.Tensor], rows) -> dict[str, torch.Tensor]:
    """Sphere slots (``centers`` (B, M, 3) m, ``radii``, ``velocities``) with the environments where ``rows`` (B,)
    bool moved far away and still (they charge nothing); new tensors, the inputs unchanged."""
    rows = torch.as_tensor(np.asarray(rows, dtype=bool))
    if not bool(rows.any()):
        return slots
    m = rows[:, None, None]
    return {**slots, "centers": torch.where(m, torch.full_like(slots["centers"], FAR), slots["centers"]),
            "velocities": torch.where(m, torch.zeros_like(slots["velocities"]), slots["velocities"])}


class Offset:
    """A map for :class:`~radp_guide.algebra.Through`: positions (B, H, 3) m -> the same moved by ``offset`` (3,) m
    (a point fixed below the hand while its orientation is fixed, e.g. the fingertips or a grasped object)."""

    in_dim = 3

    def __init__(self, offset):
        self.offset = torch.as_tensor(np.asarray(offset, dtype=np.float64).reshape(3), dtype=torch.float32)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.offset.to(x)


class OffsetPoints:
    """Protected points at fixed offsets from the end-effector, for :class:`~radp_guide.shield.SafetyFilter`'s
    ``bodies``: ``x + offsets_k`` (a translation, so each point's Jacobian is the identity).

    Args: offsets (K, 3) metres from the end-effector (e.g. the fingertips, a held object); radius: metres of each.
    """

    in_dim = 3

    def __init__(self, offsets, radius: float):
        self.offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
        self.radius = float(radius)
        if not np.isfinite(self.offsets).all() or not self.radius > 0:
            raise ValueError(f"OffsetPoints needs finite offsets (K, 3) m and a radius > 0 m, got {offsets}, {radius}")

    def __call__(self, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """traj (B, H, 3) m -> points (B, H, K, 3) m and radii (K,) m."""
        off = torch.as_tensor(self.offsets, dtype=traj.dtype)
        return traj.unsqueeze(2) + off, torch.full((len(self.offsets),), self.radius, dtype=traj.dtype)

    def linearize(self, x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At end-effector positions x (B, 3) m: points (B, K, 3) m, Jacobians (B, K, 3, 3) (identity), radii (B, K)
        m."""
        x = np.asarray(x, dtype=np.float64)
        B, K = x.shape[0], len(self.offsets)
        return (x[:, None] + self.offsets, np.broadcast_to(np.eye(3), (B, K, 3, 3)).copy(),
                np.full((B, K), self.radius))


class DeltaShield:
    """The safety filter of a task whose actions are position deltas (MetaWorld: ``a[:3]`` moves the hand by
    ``scale * a[:3]`` metres, ``a[3]`` is the gripper): the sampler's ``action_filter`` on (B, 4) actions.

    Each action's delta becomes the hand target ``ee + scale a[:3]``, the :class:`~radp_guide.shield.SafetyFilter`
    projects that target (its ``max_step`` is ``scale``: one unit of action per axis), and the filtered target goes
    back into the delta; the gripper command passes untouched. ``set_hand(ee)`` (B, 3) m is called every tick with
    the measured hand (:meth:`DeltaPointGuide.update`).
    """

    def __init__(self, shield, scale: float):
        self.shield, self.scale = shield, float(scale)
        self._ee: np.ndarray | None = None

    @property
    def last_changed(self) -> torch.Tensor:
        return self.shield.last_changed

    def set_hand(self, ee: np.ndarray) -> None:
        self._ee = np.asarray(ee, dtype=np.float32).astype(np.float64)
        self.shield.set(current=self._ee.astype(np.float32))

    def reset(self) -> None:
        self.shield.reset()

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        """(B, D >= 3) actions (delta units, gripper last) -> the same with ``a[:, :3]`` filtered."""
        if self._ee is None:
            raise ValueError("DeltaShield: the hand position (B, 3) m was never set (set_hand)")
        a = actions.detach().to(torch.float64).numpy()
        target = self._ee + self.scale * a[:, :3]
        out = self.shield.filter_array(target)
        if out is None:
            return actions
        filtered = actions.clone()
        filtered[:, :3] = torch.from_numpy((out - self._ee) / self.scale).to(actions.dtype)
        return filtered


class DeltaGuard:
    """A :class:`DeltaShield` as the control loop's per-tick guard (:data:`radp_core.realtime.Guard`), the
    delta-action counterpart of :class:`ShieldGuard`: at every tick the action about to execute is filtered from
    that tick's measured hand (``task.part(obs, "ee")``, m), whatever the policy's latency, instead of inside the
    policy call from the hand the call started from (which a delayed chunk has long left).

    The filtered deltas are clipped to ``[-limit, limit]`` per axis, the action box (MetaWorld's [-1, 1]): the
    filter's projection can push a target away by more than one step, and the loop bypasses a guard whose action
    leaves the box (with the simulator waiting the environment clips the same deltas).

    Args:
        shield: the :class:`DeltaShield` (its points refreshed by whoever refreshes the guide, e.g. the rollout's
            ``guide.update`` before each tick); task: gives the observation part ``"ee"``; limit: the action box's
            half-width per delta axis (action units).
    """

    def __init__(self, shield: DeltaShield, task: Task, limit: float = 1.0):
        self.shield, self.task, self.limit = shield, task, float(limit)

    def reset(self) -> None:
        self.shield.reset()

    def __call__(self, action: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """action (B, D >= 3) delta units (gripper last), obs (B, Do) of this tick -> the filtered action."""
        self.shield.set_hand(np.asarray(self.task.part(obs, "ee"), dtype=np.float64))
        a = torch.as_tensor(np.asarray(action, dtype=np.float64))
        out = self.shield(a).numpy().copy()
        out[:, :3] = np.clip(out[:, :3], -self.limit, self.limit)
        return out


class DeltaPointGuide:
    """The guide of a task whose actions are position deltas (MetaWorld: ``a[:3]`` moves the hand by
    ``action_scale * a[:3]``, ``a[3]`` the gripper), fed from depth (``spec.perception`` is required): every tick
    the B environments' clouds (:class:`~radp_bench.perception.PerceivedScenes`) go into one
    :class:`~radp_guide.shapes.RepelPoints` (each point a sphere of ``perception.point_radius``, moving at its
    segment's estimated velocity), which charges the positions a plan reaches from the measured hand
    (:class:`~radp_guide.motion.IntegrateDeltas`), moved by each of ``offsets`` (the body points: the fingers, the
    hand, a held object), with ``spec.avoid.repel.margin``; with ``spec.grasp`` (:class:`GraspConfig`) it leaves
    the grasp to the policy and charges only beyond the grasp's and the goal's own costs. With
    ``spec.avoid.sight`` (:class:`~radp_guide.recipe.SightConfig`) the lines from the planned hand positions to
    where the hand is headed (the task's ``guide_anchor``: the grasp until the object is carried, then the goal; else
    the observation's ``"goal"``) clear the same points too (:class:`~radp_guide.obstacles.RepelSwept`, each point
    a sphere): a wall between the hand and the goal charges the line, whose gradient is perpendicular to it, so the
    plan is steered over or round the wall instead of straight back. One line of the DSL::

        (RepelPoints(cloud, body=offsets, anchor=grasp_or_goal) + RepelSwept(cloud, anchor=heading))
            .through(IntegrateDeltas(scale)) * level_weight

    ``spec.avoid``'s other parts (the arm term, lanes, the fan, smoothness) are not used: the body points stand in
    for the arm.

    Args:
        spec: :class:`GuideSpec` with ``perception``; task: its observation part ``"ee"`` (the hand, metres);
        envs: the B environments (``mujoco_env``, ``dt``, ``obstacle_bodies``); scale: metres per unit action per
        step; offsets: (K, 3) metres below/around the hand to charge; level_weight: as for :class:`SceneGuide`.

    Attributes:
        term: the DSL expression on (B, H, 4) actions; shield: a :class:`DeltaShield` on the same perceived points
        (the hand and every offset point protected) where ``spec.avoid.shield`` is set, else None. It filters
        inside the sampler with the simulator waiting; under a latency, at every tick in the control loop
        (:class:`DeltaGuard`).
    """

    def __init__(self, spec: GuideSpec, task: Task, envs, scale: float, offsets=((0.0, 0.0, 0.0),),
                 level_weight: Callable[[torch.Tensor], torch.Tensor] | None = None):
        from radp_guide import IntegrateDeltas
        from radp_guide.shapes import RepelPoints

        if spec.perception is None or spec.avoid is None:
            raise ValueError("DeltaPointGuide needs GuideSpec.perception (the obstacles from depth) and "
                             "GuideSpec.avoid (its repulsion margin)")
        self.spec, self.task, self.B = spec, task, len(envs)
        self.perceive = PerceivedScenes(spec.perception, envs)
        P, dt = self.perceive.M, envs[0].dt
        self.delta = IntegrateDeltas(scale, in_dim=4, current=torch.zeros(self.B, 3))
        self.repel = RepelPoints(torch.zeros(self.B, P, 3), torch.zeros(self.B, P, dtype=torch.bool),
                                 radius=spec.perception.point_radius, margin=spec.avoid.repel.margin,
                                 velocities=torch.zeros(self.B, P, 3), dt=dt, body=offsets)
        self.grasp = spec.grasp
        if self.grasp is not None and not (hasattr(task, "guide_anchor") and hasattr(task, "in_grasp_zone")):
            raise ValueError(f"GuideSpec.grasp needs a task with an object to grasp (guide_anchor, in_grasp_zone); "
                             f"task {task.name!r} has none: leave it None")
        self.sight = None
        term = self.repel
        s = spec.avoid.sight
        if s is not None:  # the perceived points as spheres, the lines drawn to where the hand is headed
            from radp_guide import RepelSwept

            r = spec.perception.point_radius
            cloud = Spheres(torch.full((self.B, P, 3), FAR), torch.full((self.B, P), r), torch.zeros(self.B, P, 3),
                            dt=dt)
            self.sight = RepelSwept(cloud, margin=s.margin or spec.avoid.repel.margin,
                                    anchor=torch.zeros(self.B, 3), anchor_speed=s.speed or scale / dt,
                                    beyond_anchor=s.beyond_goal, reach=s.reach, name="sight")
            term = term + self.sight
        term = term.through(self.delta)
        weights = spec.level_weights(level_weight)
        self.term = term if weights is None else term * weights
        self.shield = None
        f = spec.avoid.shield
        if f is not None:  # the same perceived points, each a sphere, kept clear of the hand and every offset point
            from radp_guide import SafetyFilter

            r = spec.perception.point_radius
            self._spheres = Spheres(torch.full((self.B, P, 3), FAR), torch.full((self.B, P), r),
                                    torch.zeros(self.B, P, 3), dt=dt)
            offsets = [o for o in offsets if any(o)]
            filt = SafetyFilter(self._spheres, bodies=(OffsetPoints(offsets, r),) if offsets else (), margin=f.margin,
                                gamma=f.gamma, max_step=scale, smoothing=f.smoothing, current=torch.zeros(self.B, 3))
            self.shield = DeltaShield(filt, scale)
        self.lead = 0.0

    def update(self, scenes, obs: np.ndarray) -> None:
        """Read the cameras (``scenes``, the environments' own, is not used; may be None) and the hand of obs
        (B, Do) into the slots."""
        from radp_bench.perception import padded

        perceived = self.perceive()
        P = self.perceive.M
        pts, valid = padded([s.centers for s in perceived], P)
        vel, _ = padded([s.velocities for s in perceived], P)
        f32 = torch.float32
        g, extra, charged = self.grasp, {}, valid
        if g is not None and g.zone is not None:  # the grasp is the policy's: no repulsion there (the filter stays)
            charged = valid & ~self.task.in_grasp_zone(obs, g.zone, g.height)[:, None]
        heading = None  # where the hand is headed: the anchor of the repulsion and of the line of sight
        if (g is not None and g.anchor) or self.sight is not None:
            heading = torch.as_tensor(self.task.guide_anchor(obs) if hasattr(self.task, "guide_anchor")
                                      else self.task.part(obs, "goal"), dtype=f32)
        if g is not None and g.anchor:
            extra["obstacle_anchor"] = heading
        self.repel.update(obstacle_points=torch.as_tensor(pts, dtype=f32), obstacle_valid=torch.as_tensor(charged),
                          obstacle_velocities=torch.as_tensor(vel, dtype=f32), **extra)
        self.delta.set_state(torch.as_tensor(self.task.part(obs, "ee"), dtype=f32))
        if self.sight is not None:  # the grasp zone silences the lines too
            self.sight.update(**_kept(pts, vel, charged), anchor=heading)
        if self.shield is not None:
            self._spheres.set(**_kept(pts, vel, valid))
            self.shield.set_hand(self.task.part(obs, "ee"))


def _kept(pts: np.ndarray, vel: np.ndarray, keep: np.ndarray) -> dict[str, torch.Tensor]:
    """Sphere slots of padded points (B, P, 3) m and velocities (B, P, 3) m/s where ``keep`` (B, P): the others
    moved far away and still, float32 ``centers`` and ``velocities``."""
    k = np.asarray(keep)[..., None]
    return {"centers": torch.as_tensor(np.where(k, pts, FAR), dtype=torch.float32),
            "velocities": torch.as_tensor(np.where(k, vel, 0.0), dtype=torch.float32)}
