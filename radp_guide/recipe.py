"""The headline obstacle avoidance as a recipe: one small config per term, one builder, one per-tick binding.

Each component of the avoidance has its own validated, frozen config, and :class:`AvoidConfig` nests them
(``None``: that component is off), so an option lives in exactly one place::

    AvoidConfig(repel=RepelConfig(lane=0.3),                 # Repel on the planned targets (lanes of 0.3 s)
                sight=SightConfig(),                         # + RepelSwept: the line from each target to the goal
                arm=ArmConfig(margin=0.015, weight=3.0, min_gain=0.5, lane=0.3),  # + 3 * ArmRepel (whole arm)
                shield=ShieldConfig(gamma=0.15, smoothing=0.92, min_gain=0.5))  # SafetyFilter of the command

:class:`SceneAvoidance` builds that DSL expression (``.term``) and the safety filter (``.shield``) for B
environments and refreshes every slot from plain arrays each tick (:meth:`SceneAvoidance.update`: the
environments' :class:`~radp_guide.scene.SphereScene` s, padded to one sphere count, the end-effector, the goal and
optionally each arm's :class:`~radp_guide.scene.ArmLinearization`). The term composes like any other::

    avoid = SceneAvoidance(headline_avoidance(), scenes, dt=env.dt, max_speed=env.max_speed, ee=ee, goal=goal)
    guide = avoid.term + 0.5 * SpeedLimit(v_max=0.5, dt=env.dt, current=ee)

:func:`headline_avoidance` is the published setting, a function of these public parts. :class:`JointConfig` is
the joint-space counterpart (the Franka's guide: ``JointCollision`` + ``SpeedLimit`` + ``JointLimits``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from radp_guide._checks import check_fields, integer, nonnegative, positive
from radp_guide.arm import ArmRepel, LinearizedArm
from radp_guide.geometry import Spheres
from radp_guide.motion import AccelLimit
from radp_guide.obstacles import Repel, RepelPath, RepelSwept
from radp_guide.scene import ArmLinearization, SphereScene, arm_slots, sphere_slots
from radp_guide.shield import SafetyFilter

__all__ = ["RepelConfig", "SightConfig", "ArmConfig", "SmoothConfig", "ShieldConfig", "AvoidConfig", "JointConfig",
           "SceneAvoidance", "headline_avoidance"]


def _unit_interval(value, name: str, units: str) -> float:
    v = nonnegative(value, name, units)
    if v >= 1:
        raise ValueError(f"{name} must be in [0, 1) ({units}), got {value}")
    return v


@dataclass(frozen=True)
class RepelConfig:
    """The end-effector's repulsion (:class:`~radp_guide.obstacles.Repel`, or ``RepelPath`` along the plan).

    Attributes:
        form: ``"metric"`` (compact-support hinge) or ``"sigmoid"``.
        margin: metres of the hinge (> 0).
        lane: seconds, 0: off; above 0 each moving sphere is charged by the segment it sweeps over the next
            ``lane`` seconds (``Repel(lane=)``): the plan steps out of its way instead of fleeing ahead of it.
        along: ``"points"`` (default): every planned target; ``"path"``: the polyline from the end-effector now
            through the targets (``RepelPath``; no lanes).
    """

    form: Literal["metric", "sigmoid"] = "metric"
    margin: float = 0.05
    lane: float = 0.0
    along: Literal["points", "path"] = "points"

    def __post_init__(self) -> None:
        check_fields(self)
        if self.form not in ("metric", "sigmoid"):
            raise ValueError(f"RepelConfig.form must be 'metric' or 'sigmoid', got {self.form!r}")
        if self.along not in ("points", "path"):
            raise ValueError(f"RepelConfig.along must be 'points' or 'path', got {self.along!r}")
        positive(self.margin, "RepelConfig.margin", "metres")
        nonnegative(self.lane, "RepelConfig.lane", "seconds; 0: off")
        if self.along == "path" and self.lane > 0:
            raise ValueError("RepelConfig.lane applies to along='points' (RepelPath has no lanes; use 0)")


@dataclass(frozen=True)
class SightConfig:
    """The line of sight to the goal (:class:`~radp_guide.obstacles.RepelSwept` with ``anchor`` = the goal): the
    segments from every planned target to the goal clear the spheres too, moving with them at the end-effector's
    maximum speed.

    Attributes:
        margin: metres of this term's hinge; None: the repulsion's margin.
        reach: metres, None: the whole line; else only the first ``reach`` metres of each line
            (``RepelSwept(reach=)``).
        beyond_goal: each sphere charges only what a line costs beyond the goal's own cost
            (``RepelSwept(beyond_anchor=True)``): a sphere next to the goal is not a cost no plan can remove.
        speed: m/s at which the end-effector is assumed to travel a line (moving spheres are advanced by the time it
            takes, ``RepelSwept(anchor_speed=)``); None: the end-effector's maximum speed.
    """

    margin: float | None = None
    reach: float | None = None
    beyond_goal: bool = False
    speed: float | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if self.margin is not None:
            positive(self.margin, "SightConfig.margin", "metres; None: the repulsion's margin")
        if self.reach is not None:
            positive(self.reach, "SightConfig.reach", "metres; None: the whole line")
        if not isinstance(self.beyond_goal, bool):
            raise ValueError(f"SightConfig.beyond_goal must be True or False, got {self.beyond_goal!r}")
        if self.speed is not None:
            positive(self.speed, "SightConfig.speed", "m/s; None: the end-effector's maximum speed")
        if self.reach is not None and self.beyond_goal:
            raise ValueError("SightConfig.reach and beyond_goal cannot be combined (a cut line does not end at the "
                             "goal)")


@dataclass(frozen=True)
class ArmConfig:
    """The whole arm kept clear (:class:`~radp_guide.arm.ArmRepel` through :class:`~radp_guide.arm.LinearizedArm`,
    refreshed every tick from the environments' :class:`~radp_guide.scene.ArmLinearization`).

    Attributes:
        margin: metres of the hinge (> 0).
        weight: the term's weight (> 0).
        min_gain: in [0, 1), 0: off; (arm sphere, obstacle) pairs the end-effector's displacement moves apart by
            less than this gain (the shoulder, the head) are left out.
        lane: seconds, as :attr:`RepelConfig.lane` (0: off).
        spheres: which spheres the environment gives for the arm (its ``arm_linearization(spheres=)``):
            ``"enclosing"`` (bounding-box slabs) or ``"fitted"`` (fitted to the meshes: tighter).
        beyond_goal: each pair is charged only beyond what it costs with the end-effector at the goal
            (``ArmRepel(anchor=goal)``): an arm that is near a sphere at the goal itself is not a cost no plan can
            remove.
    """

    margin: float = 0.03
    weight: float = 1.0
    min_gain: float = 0.0
    lane: float = 0.0
    spheres: Literal["enclosing", "fitted"] = "enclosing"
    beyond_goal: bool = False

    def __post_init__(self) -> None:
        check_fields(self)
        positive(self.margin, "ArmConfig.margin", "metres")
        positive(self.weight, "ArmConfig.weight", "dimensionless weight")
        _unit_interval(self.min_gain, "ArmConfig.min_gain", "dimensionless gain; 0: off")
        nonnegative(self.lane, "ArmConfig.lane", "seconds; 0: off")
        if self.spheres not in ("enclosing", "fitted"):
            raise ValueError(f"ArmConfig.spheres must be 'enclosing' or 'fitted', got {self.spheres!r}")


@dataclass(frozen=True)
class SmoothConfig:
    """A smoothness term on the plan (:class:`~radp_guide.motion.AccelLimit` of the planned targets).

    Attributes:
        weight: the term's weight (> 0).
        accel: m/s^2, the plan's acceleration is free below it (> 0).
        anchor: also charge the first targets' acceleration from the measured end-effector of this tick and the
            last (slots ``current``, ``previous``); else only the plan's own second differences.
    """

    weight: float = 1.0
    accel: float = 5.0
    anchor: bool = False

    def __post_init__(self) -> None:
        check_fields(self)
        positive(self.weight, "SmoothConfig.weight", "dimensionless weight")
        positive(self.accel, "SmoothConfig.accel", "m/s^2")
        if not isinstance(self.anchor, bool):
            raise ValueError(f"SmoothConfig.anchor must be True or False, got {self.anchor!r}")


@dataclass(frozen=True)
class ShieldConfig:
    """The control-barrier safety filter of every executed command (:class:`~radp_guide.shield.SafetyFilter`): the
    end-effector and, with an :class:`ArmConfig`, every arm sphere of the same linearised arm.

    Attributes:
        margin: metres kept beyond every surface (>= 0).
        gamma: the barrier's decay rate per step, in (0, 1] (smaller: a slower approach).
        smoothing: in [0, 1), the previous executed displacement's weight in a low-pass before the barriers (0: off).
        min_gain: in [0, 1), barriers of pairs the end-effector moves apart by less than this gain are dropped.
        momentum: control steps (>= 0; 0: off) of the measured end-effector velocity the barriers are placed
            ahead of it, for an arm that keeps moving after its command changes (MetaWorld's mocap); the control
            loop's guard (:class:`radp_bench.guides.ShieldGuard`) fills the filter's ``settle`` slot with it.
    """

    margin: float = 0.01
    gamma: float = 0.3
    smoothing: float = 0.0
    min_gain: float = 0.0
    momentum: float = 0.0

    def __post_init__(self) -> None:
        check_fields(self)
        nonnegative(self.margin, "ShieldConfig.margin", "metres")
        g = positive(self.gamma, "ShieldConfig.gamma", "dimensionless CBF rate in (0, 1]")
        if g > 1:
            raise ValueError(f"ShieldConfig.gamma must be in (0, 1] (dimensionless CBF rate), got {self.gamma}")
        _unit_interval(self.smoothing, "ShieldConfig.smoothing", "the previous displacement's weight")
        _unit_interval(self.min_gain, "ShieldConfig.min_gain", "dimensionless gain; 0: off")
        nonnegative(self.momentum, "ShieldConfig.momentum", "control steps")


@dataclass(frozen=True)
class AvoidConfig:
    """Obstacle avoidance of a Cartesian end-effector among spheres: which terms, each with its own config.

    Attributes:
        repel: the end-effector's repulsion (always on).
        sight: the line of sight to the goal (None: off).
        fan: also the segments from the next planned target to the others (``RepelSwept`` without an anchor, with
            the repulsion's form and margin).
        arm: the whole arm (None: off).
        smooth: the smoothness term (None: off).
        shield: the safety filter of the executed command (None: off).
    """

    repel: RepelConfig = RepelConfig()
    sight: SightConfig | None = SightConfig()
    fan: bool = False
    arm: ArmConfig | None = None
    smooth: SmoothConfig | None = None
    shield: ShieldConfig | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        for name, cls in (("repel", RepelConfig), ("sight", SightConfig), ("arm", ArmConfig),
                          ("smooth", SmoothConfig), ("shield", ShieldConfig)):
            v = getattr(self, name)
            if not (isinstance(v, cls) or (v is None and name != "repel")):
                raise ValueError(f"AvoidConfig.{name} must be a {cls.__name__}"
                                 f"{'' if name == 'repel' else ' or None (off)'}, got {v!r}")
        if not isinstance(self.fan, bool):
            raise ValueError(f"AvoidConfig.fan must be True or False, got {self.fan!r}")


@dataclass(frozen=True)
class JointConfig:
    """Obstacle avoidance of a joint-space arm: every link sphere (forward kinematics of each planned configuration)
    kept clear, with the arm's speed and joint limits (``JointCollision + SpeedLimit + JointLimits``).

    Attributes:
        margin: metres of the collision hinge (> 0).
        weight: its weight (> 0).
        swept: leading planned configurations whose segment from the measured one is also checked (0: off).
        lead: control steps the guide sees moving spheres ahead of now (lag compensation; 0: off).
        servo: ``"off"``: charge the commands; ``"replace"``: the configurations the arm will pass (the task's
            servo model) instead; ``"add"``: both.
    """

    margin: float = 0.03
    weight: float = 1.0
    swept: int = 6
    lead: int = 0
    servo: Literal["off", "replace", "add"] = "off"

    def __post_init__(self) -> None:
        check_fields(self)
        positive(self.margin, "JointConfig.margin", "metres")
        positive(self.weight, "JointConfig.weight", "dimensionless weight")
        integer(self.swept, "JointConfig.swept (planned configurations)", low=0)
        integer(self.lead, "JointConfig.lead (control steps)", low=0)
        if self.servo not in ("off", "replace", "add"):
            raise ValueError(f"JointConfig.servo must be one of ['off', 'replace', 'add'], got {self.servo!r}")


def headline_avoidance(lane: float = 0.3) -> AvoidConfig:
    """The published avoidance setting (docs/results.md, scene-v2): point repulsion and the arm term with lanes of
    ``lane`` seconds, the line of sight to the goal, the arm (fitted spheres, 1.5 cm, weight 3, min gain 0.5) and the
    safety filter (gamma 0.15, smoothing 0.92). RA-DP's lane is 0.3 s, Guided-DP's 0.6 s."""
    return AvoidConfig(repel=RepelConfig(lane=lane), sight=SightConfig(),
                       arm=ArmConfig(margin=0.015, weight=3.0, min_gain=0.5, lane=lane, spheres="fitted"),
                       shield=ShieldConfig(gamma=0.15, smoothing=0.92, min_gain=0.5))


class SceneAvoidance:
    """An :class:`AvoidConfig` built for B environments; call :meth:`update` every tick.

    Args:
        config: the avoidance.
        scenes: the B environments' :class:`~radp_guide.scene.SphereScene` now (their largest sphere count sets M;
            shorter scenes are padded).
        dt: seconds per control step; max_speed: the end-effector's maximum speed per axis, m/s (the line of
            sight's travel speed; the safety filter's step box is ``max_speed * dt``).
        arms: with ``config.arm``, the B :class:`~radp_guide.scene.ArmLinearization` s now.
        level_weight: None, or ``levels (B, H) -> (B, H)`` weights the whole expression is multiplied by (e.g. a
            policy's signal rate).
        capacity: at least this many sphere slots per environment (M), e.g. a perceived cloud's point budget,
            whatever the first scenes hold.

    Attributes:
        term: the DSL expression on planned end-effector targets ``(B, H, 3)`` metres; cost ``(B, H)``.
        shield: the :class:`~radp_guide.shield.SafetyFilter` of the executed ``(B, 3)`` command (None without
            ``config.shield``), sharing the term's spheres and arm map.
        B, M: environments and spheres per environment.
    """

    def __init__(self, config: AvoidConfig, scenes: Sequence[SphereScene], dt: float, max_speed: float,
                 arms: Sequence[ArmLinearization] | None = None,
                 level_weight: Callable[[torch.Tensor], torch.Tensor] | None = None, capacity: int = 1):
        if not isinstance(config, AvoidConfig):
            raise ValueError(f"config must be an AvoidConfig, got {type(config).__name__}")
        positive(dt, "dt", "seconds per control step")
        positive(max_speed, "max_speed", "m/s per axis")
        if config.arm is not None and arms is None:
            raise ValueError("AvoidConfig.arm needs the environments' arm linearisations (arms=, B ArmLinearization)")
        self.config = config
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be an int >= 1 (sphere slots per environment), got {capacity!r}")
        self.B, self.M = len(scenes), max(capacity, max((len(s) for s in scenes), default=0))
        if self.B == 0:
            raise ValueError("scenes must hold one SphereScene per environment (B >= 1), got none")
        sph = Spheres(*sphere_slots(scenes, self.M).values(), dt=dt)
        rep = config.repel
        kw = dict(form=rep.form, margin=rep.margin)
        term = (RepelPath(sph, current=torch.zeros(self.B, 3), **kw) if rep.along == "path"
                else Repel(sph, lane=rep.lane, **kw))
        if config.fan:
            term = term + RepelSwept(sph, **kw)
        if config.sight is not None:
            s = config.sight
            term = term + RepelSwept(sph, anchor=torch.zeros(self.B, 3), anchor_speed=s.speed or max_speed,
                                     beyond_anchor=s.beyond_goal, reach=s.reach,
                                     **{**kw, "margin": s.margin or rep.margin})
        arm_map = None
        if config.arm is not None:
            a = config.arm
            data = arm_slots(self._check_arms(arms))
            arm_map = LinearizedArm(data["base"], data["gains"], data["tcp"], data["arm_radii"])
            term = term + ArmRepel(sph, arm_map, margin=a.margin, omega=a.weight, name="arm", min_gain=a.min_gain,
                                   lane=a.lane, anchor=torch.zeros(self.B, 3) if a.beyond_goal else None)
        self.shield = None
        if config.shield is not None:  # on spheres of its own: the term's may be moved ahead (update's lead)
            f = config.shield
            own = Spheres(*sphere_slots(scenes, self.M).values(), dt=dt)
            self.shield = SafetyFilter(own, bodies=() if arm_map is None else (arm_map,), margin=f.margin,
                                       gamma=f.gamma, max_step=max_speed * dt, smoothing=f.smoothing,
                                       min_gain=f.min_gain, current=torch.zeros(self.B, 3))
        self._last_ee: torch.Tensor | None = None
        if config.smooth is not None:
            sm = config.smooth
            z = torch.zeros(self.B, 3) if sm.anchor else None
            smooth = AccelLimit(sm.accel, dt, current=z, previous=None if z is None else z.clone(), name="smooth",
                                free_start=not sm.anchor)
            term = term + sm.weight * smooth
        if level_weight is not None:
            term = term * level_weight
        self.term = term

    def _check_arms(self, arms) -> list[ArmLinearization]:
        arms = list(arms)
        if len(arms) != self.B or not all(isinstance(a, ArmLinearization) for a in arms):
            raise ValueError(f"arms must be {self.B} ArmLinearization (one per environment), got {len(arms)} items")
        return arms

    def update(self, scenes: Sequence[SphereScene], ee, goal, arms: Sequence[ArmLinearization] | None = None,
               lead: float = 0.0) -> None:
        """Refresh every slot: scenes (B of them, padded to M), ``ee`` (B, 3) m the end-effector now, ``goal``
        (B, 3) m, and with ``config.arm`` the B arm linearisations now. ``lead`` (s, >= 0): the term sees the
        spheres moved this far ahead along their velocities (a plan whose first action executes ``lead`` seconds
        from now); the safety filter always sees them now."""
        c = self.config
        if len(scenes) != self.B:
            raise ValueError(f"scenes must hold {self.B} SphereScene (one per environment), got {len(scenes)}")
        lead = nonnegative(lead, "lead", "seconds")
        now = sphere_slots(scenes, self.M)
        self.term.update(**(sphere_slots(scenes, self.M, lead) if lead else now))
        ee = self._point(ee, "ee")
        if self.shield is not None:
            self.shield.spheres.set(**now)
            self.shield.set(current=ee)
        if c.repel.along == "path":
            self.term.update(current=ee)
        if c.sight is not None or (c.arm is not None and c.arm.beyond_goal):
            self.term.update(anchor=self._point(goal, "goal"))
        if c.arm is not None:
            if arms is None:
                raise ValueError("AvoidConfig.arm needs the arm linearisations every tick (arms=)")
            self.term.update(**arm_slots(self._check_arms(arms)))
        if c.smooth is not None and c.smooth.anchor:  # from the end-effector now and one tick ago
            prev = ee if self._last_ee is None or self._last_ee.shape != ee.shape else self._last_ee
            self.term.update(current=ee, previous=prev)
            self._last_ee = ee.clone()

    def _point(self, x, name: str) -> torch.Tensor:
        t = torch.as_tensor(x, dtype=torch.float32)
        if tuple(t.shape) != (self.B, 3):
            raise ValueError(f"{name} must have shape (B={self.B}, 3) in metres, got {tuple(t.shape)}")
        return t
