"""Obstacle guides built from a typed spec and bound to a task's scene.

``GuideSpec(kind=ObstacleGuide.POINT_SIGHT)`` says which DSL expression to build; :class:`SceneGuide` builds it
for B environments of a task and fills its slots every tick from the environments' :class:`SphereScene` (centres,
radii, velocities: the radii come from the scene) and the task's named observation parts (``"ee"``,
``"goal"``). Environments with fewer spheres than the largest scene in the batch are padded with spheres far
outside any workspace, which cost exactly nothing (compact-support form) or ~0 (sigmoid form).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import torch

from radp_bench.task import ArmLinearization, SphereScene, Task
from radp_guide import AccelLimit, ArmRepel, LinearizedArm, Repel, RepelPath, RepelSwept, SafetyFilter, Spheres, Term

__all__ = ["ObstacleGuide", "RepelForm", "LevelWeight", "GuideSpec", "SceneGuide", "JointSceneGuide"]

_FAR = 1e3  # metres: where padding spheres sit
_PAD_RADIUS = 0.01


class ObstacleGuide(StrEnum):
    """Which obstacle expression to build (see :class:`GuideSpec`)."""

    POINT = "point"
    POINT_SIGHT = "point+sight"
    PATH = "path"
    POINT_SWEPT = "point+swept"


class RepelForm(StrEnum):
    METRIC = "metric"
    SIGMOID = "sigmoid"


class LevelWeight(StrEnum):
    """``signal``: weight each action's cost by ``policy.noise.signal_rate`` of its level; ``none``: unweighted."""

    SIGNAL = "signal"
    NONE = "none"


@dataclass(frozen=True)
class GuideSpec:
    """An obstacle guide.

    Attributes:
        kind: ``POINT`` = :class:`~radp_guide.obstacles.Repel` on the planned targets; ``POINT_SIGHT`` (default)
            adds :class:`~radp_guide.obstacles.RepelSwept` with ``anchor`` = the goal: the segments from every
            planned target to the goal must clear the spheres too, moving along with them at the end-effector's
            maximum speed (``sight_beyond_goal``: each sphere charges only what a segment costs beyond the goal's own
            cost, ``RepelSwept(beyond_anchor=True)``, so a sphere next to the goal is not a cost no plan can
            remove; ``sight_reach`` > 0: only the first ``sight_reach`` metres of each line are kept clear,
            ``RepelSwept(reach=)``; 0: the whole line; ``sight_margin``: that term's hinge margin in metres, 0: the
            guide's ``margin``); ``PATH`` = :class:`~radp_guide.obstacles.RepelPath` on the
            polyline from the current end-effector through the targets; ``POINT_SWEPT`` adds the fan of
            ``RepelSwept`` segments from the next target.
        form: the repulsion's form; margin: metres. lane: seconds, 0 (default): off; above 0 the point repulsion
            and the arm term charge each moving sphere's lane over the next ``lane`` seconds instead of the sphere
            (``Repel(lane=)``, ``ArmRepel(lane=)``): the plan steps out of a sphere's way instead of fleeing ahead
            of it.
        level_weight: see :class:`LevelWeight`.
        arm: also keep the whole arm clear (:class:`~radp_guide.arm.ArmRepel` through
            :class:`~radp_guide.arm.LinearizedArm`: spheres enclosing every arm geom, moved with the planned
            targets by the arm's linearised kinematics, refreshed every tick from the environment's
            ``arm_linearization()``); arm_margin: metres of that term's hinge; arm_weight: its weight;
            arm_min_gain: in [0, 1), the ``min_gain`` of that term and of the safety filter: (arm sphere, obstacle)
            pairs the tcp's displacement moves apart by less than this gain (the shoulder, the head) are left out
            (:class:`~radp_guide.arm.ArmRepel`, :class:`~radp_guide.shield.SafetyFilter`; 0: off; Cartesian tasks).
            arm_spheres: which spheres stand for the arm, the environment's ``arm_linearization(spheres=...)``:
            ``"enclosing"`` (default, bounding-box slabs) or ``"fitted"`` (fitted to the meshes: tighter).
        joint_swept: joint-space tasks (:class:`JointSceneGuide`): how many leading planned configurations also
            have their segment from the measured configuration checked (``JointCollision(swept=)``; 0: off);
            joint_lead: steps the guide sees moving spheres ahead of now (the arm reaches a commanded
            configuration about this many steps after the command: lag compensation; 0: off); joint_servo:
            joint-space tasks: ``"replace"``: charge the configurations the arm will pass, predicted from the
            planned commands by the task's servo model (:class:`~radp_guide.motion.ServoModel` from the measured
            positions of this step and the last), instead of the commands themselves (it models the lag that
            ``joint_swept`` and ``joint_lead`` approximate: use it with both at 0); ``"add"``: charge both (the
            lead, if any, then moves the spheres of both terms); ``"off"`` (default): the commands only.
        smooth_weight: Cartesian tasks (:class:`SceneGuide`): weight of a smoothness term on the plan,
            :class:`~radp_guide.motion.AccelLimit` of the planned targets; 0: off. smooth_accel: that term's
            ``a_max``, m/s^2 (the plan's finite-difference acceleration is free below it). smooth_anchor: also
            charge the first targets' acceleration from the measured tcp of this tick and the last (slots
            ``current``, ``previous``); without it only the plan's own second differences are charged (the queue
            carries a smooth plan from tick to tick).
        shield: Cartesian tasks: also filter every executed command with a control-barrier safety filter
            (:class:`~radp_guide.shield.SafetyFilter`, :attr:`SceneGuide.shield`): the tcp and, with ``arm``, every
            arm sphere of the same linearised arm, kept ``shield_margin`` metres clear of the scene's spheres one
            step ahead, each gap shrinking by at most the fraction ``shield_gamma`` (in (0, 1]) per step;
            ``shield_smoothing`` (in [0, 1)) blends each executed displacement with the previous one before the
            barriers (:class:`~radp_guide.shield.SafetyFilter`'s ``smoothing``; 0: off).
    """

    kind: ObstacleGuide = ObstacleGuide.POINT_SIGHT
    form: RepelForm = RepelForm.METRIC
    margin: float = 0.05
    level_weight: LevelWeight = LevelWeight.SIGNAL
    arm: bool = False
    arm_margin: float = 0.03
    arm_weight: float = 1.0
    arm_min_gain: float = 0.0
    sight_beyond_goal: bool = False
    sight_reach: float = 0.0
    sight_margin: float = 0.0
    lane: float = 0.0
    arm_spheres: str = "enclosing"
    joint_swept: int = 6
    joint_lead: int = 0
    smooth_weight: float = 0.0
    smooth_accel: float = 5.0
    smooth_anchor: bool = False
    joint_servo: str = "off"
    shield: bool = False
    shield_margin: float = 0.01
    shield_gamma: float = 0.3
    shield_smoothing: float = 0.0

    def __post_init__(self) -> None:
        for name, enum in (("kind", ObstacleGuide), ("form", RepelForm), ("level_weight", LevelWeight)):
            try:
                object.__setattr__(self, name, enum(getattr(self, name)))
            except ValueError:
                raise ValueError(f"GuideSpec.{name} must be one of {[e.value for e in enum]}, "
                                 f"got {getattr(self, name)!r}") from None
        if not (np.isfinite(self.sight_reach) and self.sight_reach >= 0):
            raise ValueError(f"GuideSpec.sight_reach must be a finite length >= 0 metres (0: the whole line), "
                             f"got {self.sight_reach}")
        if not (np.isfinite(self.sight_margin) and self.sight_margin >= 0):
            raise ValueError(f"GuideSpec.sight_margin must be a finite length >= 0 metres (0: the guide's margin), "
                             f"got {self.sight_margin}")
        if not (np.isfinite(self.lane) and self.lane >= 0):
            raise ValueError(f"GuideSpec.lane must be a finite time >= 0 seconds (0: off), got {self.lane}")
        if self.sight_reach > 0 and self.sight_beyond_goal:
            raise ValueError("GuideSpec.sight_reach and sight_beyond_goal cannot be combined (a cut line does not end "
                             "at the goal)")
        if self.arm_spheres not in ("enclosing", "fitted"):
            raise ValueError(f"GuideSpec.arm_spheres must be one of ['enclosing', 'fitted'], got {self.arm_spheres!r}")
        if self.joint_servo not in ("off", "replace", "add"):
            raise ValueError(f"GuideSpec.joint_servo must be one of ['off', 'replace', 'add'], "
                             f"got {self.joint_servo!r}")
        for name in ("joint_swept", "joint_lead"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"GuideSpec.{name} must be an int >= 0, got {v!r}")
        for name in ("margin", "arm_margin", "arm_weight", "smooth_accel"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"GuideSpec.{name} must be a finite number > 0, got {getattr(self, name)}")
        if not (np.isfinite(self.arm_min_gain) and 0 <= self.arm_min_gain < 1):
            raise ValueError(f"GuideSpec.arm_min_gain must be in [0, 1) (dimensionless gain; 0: off), "
                             f"got {self.arm_min_gain}")
        if not (np.isfinite(self.shield_margin) and self.shield_margin >= 0):
            raise ValueError(f"GuideSpec.shield_margin must be a finite number >= 0 metres, got {self.shield_margin}")
        if not (np.isfinite(self.shield_gamma) and 0 < self.shield_gamma <= 1):
            raise ValueError(f"GuideSpec.shield_gamma must be in (0, 1] (the barrier's decay rate per step), "
                             f"got {self.shield_gamma}")
        if not (np.isfinite(self.shield_smoothing) and 0 <= self.shield_smoothing < 1):
            raise ValueError(f"GuideSpec.shield_smoothing must be in [0, 1) (the previous executed displacement's "
                             f"weight), got {self.shield_smoothing}")
        if not (np.isfinite(self.smooth_weight) and self.smooth_weight >= 0):
            raise ValueError(f"GuideSpec.smooth_weight must be a finite weight >= 0 (0: off), got {self.smooth_weight}")


def _stack_scenes(scenes: Sequence[SphereScene], M: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, M, 3) centres, (B, M) radii, (B, M, 3) velocities; short scenes padded with far, still spheres."""
    B = len(scenes)
    c, r, v = np.full((B, M, 3), _FAR), np.full((B, M), _PAD_RADIUS), np.zeros((B, M, 3))
    for i, s in enumerate(scenes):
        if len(s) > M:
            raise ValueError(f"environment {i} has {len(s)} spheres; this guide was built for at most {M}")
        c[i, : len(s)], r[i, : len(s)], v[i, : len(s)] = s.centers, s.radii, s.velocities
    return c, r, v


def _sphere_slots(scenes: Sequence[SphereScene], M: int, lead: float = 0.0) -> dict[str, torch.Tensor]:
    """The ``centers`` (B, M, 3), ``radii`` (B, M), ``velocities`` (B, M, 3) slots of the scenes (float32; centres
    moved ``lead`` seconds ahead along their velocities)."""
    c, r, v = _stack_scenes(scenes, M)
    f32 = torch.float32
    return {"centers": torch.tensor(c + v * lead if lead else c, dtype=f32), "radii": torch.tensor(r, dtype=f32),
            "velocities": torch.tensor(v, dtype=f32)}


class SceneGuide:
    """A :class:`GuideSpec` built for B environments of ``task``; call :meth:`update` every tick.

    Args:
        spec: the guide; task: gives the observation parts; scenes: the B environments' scenes at reset (their
        largest sphere count sets M); dt: seconds per control step; max_speed: the end-effector's max speed per
        axis (m/s, the sight line's travel speed); level_weight: ``levels (B, H) -> (B, H)`` weights, used when
        ``spec.level_weight`` is ``SIGNAL``; arms: with ``spec.arm``, a function returning the B environments'
        :class:`~radp_bench.task.ArmLinearization` now (called at construction and every :meth:`update`).

    Attributes:
        term: the DSL expression (a :class:`~radp_guide.algebra.Term`), the samplers' ``guide``.
        shield: with ``spec.shield``, the :class:`~radp_guide.shield.SafetyFilter` of the executed command (the
            samplers' ``action_filter``), sharing the term's spheres and arm map (refreshed by :meth:`update`);
            else None.
    """

    def __init__(self, spec: GuideSpec, task: Task, scenes: Sequence[SphereScene], dt: float, max_speed: float,
                 level_weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 arms: Callable[[], Sequence[ArmLinearization]] | None = None):
        self.spec, self.task = spec, task
        if spec.arm and arms is None:
            raise ValueError("GuideSpec.arm needs the environments' arm_linearization (arms=)")
        self.arms = arms if spec.arm else None
        self.B, self.M = len(scenes), max(1, max(len(s) for s in scenes))
        sph = Spheres(*_sphere_slots(scenes, self.M).values(), dt=dt)
        kw = dict(form=spec.form.value, margin=spec.margin)
        K = ObstacleGuide
        term: Term = (RepelPath(sph, current=torch.zeros(self.B, 3), **kw) if spec.kind is K.PATH
                      else Repel(sph, lane=spec.lane, **kw))
        if spec.kind is K.POINT_SWEPT:
            term = term + RepelSwept(sph, **kw)
        elif spec.kind is K.POINT_SIGHT:
            term = term + RepelSwept(sph, anchor=torch.zeros(self.B, 3), anchor_speed=max_speed,
                                     beyond_anchor=spec.sight_beyond_goal, reach=spec.sight_reach or None,
                                     **{**kw, "margin": spec.sight_margin or spec.margin})
        arm_map = None
        if self.arms is not None:
            arm_map = LinearizedArm(**self._arm_data())
            term = term + ArmRepel(sph, arm_map, margin=spec.arm_margin, omega=spec.arm_weight, name="arm",
                                      min_gain=spec.arm_min_gain, lane=spec.lane)
        self.shield = None
        if spec.shield:
            self.shield = SafetyFilter(sph, bodies=() if arm_map is None else (arm_map,), margin=spec.shield_margin,
                                       gamma=spec.shield_gamma, max_step=max_speed * dt,
                                       smoothing=spec.shield_smoothing, min_gain=spec.arm_min_gain,
                                       current=torch.zeros(self.B, 3))
        self._last_ee: torch.Tensor | None = None
        if spec.smooth_weight > 0:
            z = torch.zeros(self.B, 3) if spec.smooth_anchor else None
            smooth = AccelLimit(spec.smooth_accel, dt, current=z, previous=None if z is None else z.clone(),
                                name="smooth", free_start=not spec.smooth_anchor)
            term = term + spec.smooth_weight * smooth
        if spec.level_weight is LevelWeight.SIGNAL:
            if level_weight is None:
                raise ValueError("GuideSpec.level_weight='signal' needs the policy's signal rate (level_weight=)")
            term = term * level_weight
        self.term = term

    def _arm_data(self) -> dict[str, torch.Tensor]:
        arms = list(self.arms())
        f32 = torch.float32
        return {"base": torch.tensor(np.stack([a.centers for a in arms]), dtype=f32),
                "gains": torch.tensor(np.stack([a.gains for a in arms]), dtype=f32),
                "tcp": torch.tensor(np.stack([a.tcp for a in arms]), dtype=f32),
                "radii": torch.tensor(np.stack([a.radii for a in arms]), dtype=f32)}

    def update(self, scenes: Sequence[SphereScene], obs: np.ndarray) -> None:
        """Write the scenes of the B environments and, per kind, the ee or the goal of obs (B, Do) into the slots."""
        self.term.update(**_sphere_slots(scenes, self.M))
        ee = torch.as_tensor(self.task.part(obs, "ee"), dtype=torch.float32)
        if self.shield is not None:
            self.shield.set(current=ee)
        if self.spec.kind is ObstacleGuide.PATH:
            self.term.update(current=ee)
        elif self.spec.kind is ObstacleGuide.POINT_SIGHT:
            self.term.update(anchor=torch.as_tensor(self.task.part(obs, "goal"), dtype=torch.float32))
        if self.arms is not None:
            arm = self._arm_data()
            arm["arm_radii"] = arm.pop("radii")
            self.term.update(**arm)
        if self.spec.smooth_weight > 0 and self.spec.smooth_anchor:  # from the tcp now and one tick ago
            prev = ee if self._last_ee is None or self._last_ee.shape != ee.shape else self._last_ee
            self.term.update(current=ee, previous=prev)
            self._last_ee = ee.clone()


class JointSceneGuide:
    """The guide of a joint-space task, bound to its scenes: one line of the DSL,

    ``(JointCollision(spheres, fk, link_spheres) + SpeedLimit(v_max, dt, per_axis=True) + JointLimits(low, high))
    * level_weight``

    i.e. every link sphere of the arm (placed by forward kinematics of each planned configuration) kept
    ``spec.arm_margin`` clear of every obstacle sphere (weight ``spec.arm_weight``), Franka-style per-joint speed
    limits from the last command (slot ``current``, refreshed from the observation's ``"command"`` part), and
    the joint ranges with ``limit_margin`` to spare.

    Args:
        spec: :class:`GuideSpec` (uses ``arm_margin``, ``arm_weight``, ``joint_swept``, ``level_weight``; the
            Cartesian ``kind``, ``form`` and ``margin`` do not apply);
        task: its observation parts; scenes: the B environments' scenes at reset;
        fk: a :class:`~radp_guide.kinematics.ForwardKinematics` of the arm;
        link_spheres: ``{frame: (centres (n, 3), radii (n,))}`` metres;
        v_max: (J,) rad/s; dt: seconds per step; low, high: (J,) rad; level_weight: as for
        :class:`SceneGuide`; limit_margin: rad.
    """

    def __init__(self, spec: GuideSpec, task: Task, scenes: Sequence[SphereScene], fk, link_spheres: dict,
                 v_max, dt: float, low, high, level_weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
                 limit_margin: float = 0.05, swept: int = 0, lead_steps: int = 0, servo=None):
        from radp_guide import JointCollision, JointLimits, ServoModel, SpeedLimit

        if spec.smooth_weight > 0:
            raise ValueError("GuideSpec.smooth_weight is a term on Cartesian tcp targets; a joint-space task's guide "
                             "has none (use 0)")
        if spec.shield:
            raise ValueError("GuideSpec.shield filters Cartesian tcp commands; a joint-space task's guide has no "
                             "safety filter (use False)")
        if spec.arm_min_gain > 0:
            raise ValueError("GuideSpec.arm_min_gain applies to the linearised arm of a Cartesian task; a joint-space "
                             "task's forward kinematics moves every link exactly (use 0)")
        if spec.lane > 0:
            raise ValueError("GuideSpec.lane applies to a Cartesian task's point repulsion and linearised arm; a "
                             "joint-space task's guide sees moving spheres through joint_lead (use 0)")
        if spec.joint_servo != "off" and servo is None:
            raise ValueError("GuideSpec.joint_servo needs the task's servo coefficients (servo=(a, b))")
        self.spec, self.task, self.swept, self.lead = spec, task, swept, lead_steps * dt
        self.B, self.M = len(scenes), max(1, max(len(s) for s in scenes))
        f32 = torch.float32
        sph = Spheres(*_sphere_slots(scenes, self.M).values(), dt=dt)
        J = len(np.asarray(low).reshape(-1))
        collide: Term = JointCollision(sph, fk=fk, link_spheres=link_spheres, margin=spec.arm_margin,
                                       omega=spec.arm_weight, swept=swept, measured=torch.zeros(self.B, J))
        self.servo, self._last_q = None, None
        if spec.joint_servo != "off":
            self.servo = ServoModel(torch.as_tensor(np.asarray(servo[0]), dtype=f32),
                                    torch.as_tensor(np.asarray(servo[1]), dtype=f32), measured=torch.zeros(self.B, J))
            if spec.joint_servo == "replace":
                collide = collide.through(self.servo)
            else:
                collide = collide + JointCollision(sph, fk=fk, link_spheres=link_spheres, margin=spec.arm_margin,
                                                   omega=spec.arm_weight,
                                                   name="joint_collision_servo").through(self.servo)
        term: Term = (collide
                      + SpeedLimit(torch.as_tensor(np.asarray(v_max), dtype=f32), dt, dim=J, per_axis=True,
                                   current=torch.zeros(self.B, J), name="speed")
                      + JointLimits(torch.as_tensor(np.asarray(low), dtype=f32),
                                    torch.as_tensor(np.asarray(high), dtype=f32), margin=limit_margin))
        if spec.level_weight is LevelWeight.SIGNAL:
            if level_weight is None:
                raise ValueError("GuideSpec.level_weight='signal' needs the policy's signal rate (level_weight=)")
            term = term * level_weight
        self.term = term

    @classmethod
    def for_franka(cls, spec: GuideSpec, task: Task, scenes: Sequence[SphereScene], level_weight=None):
        """The Panda's guide: its pytorch-kinematics chain and the spheres fitted to its collision meshes."""
        from radp_bench.envs.franka_reach import (
            CONTROL_DT,
            FRANKA_SERVO_A,
            FRANKA_SERVO_B,
            FRANKA_VMAX,
            franka_chain,
            franka_link_spheres,
            joint_ranges,
        )
        from radp_guide import ForwardKinematics

        low, high = joint_ranges()
        return cls(spec, task, scenes, ForwardKinematics(franka_chain(), link="panda0_link7"), franka_link_spheres(),
                   FRANKA_VMAX, CONTROL_DT, low, high, level_weight, swept=spec.joint_swept,
                   lead_steps=spec.joint_lead, servo=(FRANKA_SERVO_A, FRANKA_SERVO_B))

    def update(self, scenes: Sequence[SphereScene], obs: np.ndarray) -> None:
        """Write the B scenes into the sphere slots and the last commands of obs (B, Do) into ``current``."""
        f32 = torch.float32
        q = torch.as_tensor(self.task.part(obs, "q"), dtype=f32)
        if self.servo is not None:  # where the arm is now and was one step ago (at rest on the first tick)
            prev = q if self._last_q is None or self._last_q.shape != q.shape else self._last_q
            self.servo.set_state(q, prev)
            self._last_q = q.clone()
        self.term.update(**_sphere_slots(scenes, self.M, self.lead),
                         current=torch.as_tensor(self.task.part(obs, "command"), dtype=f32),
                         **({"measured": q} if self.swept else {}))
