"""The scene distribution of the reach task: 1-4 spheres placed where they matter, each with its own motion.

A scene is drawn per episode seed from :class:`SceneConfig` (``ReachObstacleEnv(obstacle="scene")``), given the
expert's obstacle-free motion for that seed (the executed tcp path and the arm's frame origins at each step,
from a shadow rollout of the scripted expert). Per sphere, independently:

- **radius** uniform in ``radius_range`` (default 3-10 cm);
- **placement** (uniform over ``placements``) of its reference point P with the step t_P at which the expert
  is there:

  - ``"path"``: on the tcp's path at a uniform fraction 0.2-0.8 of its arc length, up to half a radius off it;
  - ``"goal"``: just before the goal, on the side the arm approaches from, with the sphere's surface 3-5 cm from
    the goal (``goal_clearance`` plus up to 2 cm); t_P is the step the expert reaches the goal;
  - ``"sweep"``: on a link of the arm (forearm to hand, a uniform point of a uniform segment) at a uniform step of
    the motion, up to half a radius off it: across the sweep of the links, not only the tcp's path;

- **motion** (uniform over ``motions``), speed uniform in ``speed_range`` (default 0.2-0.6 m/s):

  - ``"static"``: at P;
  - ``"crossing"``: on a straight line perpendicular to the path's tangent at t_P, through P at t_P;
  - ``"oncoming"``: head-on along the path (against the arm's motion), through P at t_P;
  - ``"intruding"``: moves into the path from the side (perpendicular, from up to ``intrude_distance``) and stops
    at P, arriving by 0.6 t_P; then stays.

The number of spheres is drawn first; then each sphere is rejected and redrawn (up to ``max_tries``) when it
would make the goal unreachable (its surface comes within ``goal_clearance`` of the goal at any step of the
episode), touches the arm or tcp at the start (within ``start_clearance``), or would touch the arm holding at
the goal (capsules while the expert arrives and holds; the real geometry for a sphere that comes to rest).
Everything is seeded by the episode seed
(``default_rng([seed, salt])``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from radp_guide._checks import check_fields

__all__ = ["SceneConfig", "SceneDraw", "sample_scene", "PLACEMENTS", "MOTIONS"]

PLACEMENTS = ("path", "goal", "sweep")
MOTIONS = ("static", "crossing", "oncoming", "intruding")


@dataclass(frozen=True)
class SceneConfig:
    """The scene distribution (lengths in metres, speeds in m/s).

    Attributes:
        n_min, n_max: number of spheres, uniform in [n_min, n_max].
        radius_range: (min, max) sphere radius.
        placements: subset of :data:`PLACEMENTS`; motions: subset of :data:`MOTIONS`.
        speed_range: (min, max) speed of a moving sphere.
        goal_clearance: minimum distance from any sphere's surface to the goal, at every step.
        start_clearance: minimum distance from any sphere's surface to the arm and tcp at the start.
        intrude_distance: the farthest an intruding sphere starts from its stop point.
        episode_steps: steps over which goal reachability is checked.
        max_tries: redraws of one sphere before giving up (``RuntimeError``; not reached with the defaults).
        exact_rest_check: a sphere that comes to rest (static, intruding) is checked against the arm at the goal
            only by ``goal_gap`` (the real geometry), not also by the coarse capsules (off for the reach task, whose
            scenes were drawn with both; on for the Franka, whose capsules through the frame origins are coarse).
        sweep_window: the fraction of the expert's motion a ``"sweep"`` sphere's step t_P is drawn from (the
            default, the whole motion); sweep_segments: the arm segments [first, last] it is placed on (default:
            the third to the last, forearm to hand).
    """

    n_min: int = 1
    n_max: int = 4
    radius_range: tuple[float, float] = (0.03, 0.10)
    placements: tuple[str, ...] = PLACEMENTS
    motions: tuple[str, ...] = MOTIONS
    speed_range: tuple[float, float] = (0.2, 0.6)
    goal_clearance: float = 0.03
    start_clearance: float = 0.03
    intrude_distance: float = 0.25
    episode_steps: int = 500
    max_tries: int = 200
    exact_rest_check: bool = False
    sweep_window: tuple[float, float] = (0.0, 1.0)
    sweep_segments: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if not 1 <= self.n_min <= self.n_max:
            raise ValueError(f"need 1 <= n_min <= n_max spheres, got {self.n_min}, {self.n_max}")
        lo, hi = self.radius_range
        if not 0 < lo <= hi <= 0.2:
            raise ValueError(f"radius_range must be 0 < min <= max <= 0.2 metres, got {self.radius_range}")
        slo, shi = self.speed_range
        if not 0 <= slo <= shi <= 2.0:
            raise ValueError(f"speed_range must be 0 <= min <= max <= 2 m/s, got {self.speed_range}")
        wlo, whi = self.sweep_window
        if not 0.0 <= wlo < whi <= 1.0:
            raise ValueError(f"sweep_window must be 0 <= start < end <= 1 (fractions of the motion), got "
                             f"{self.sweep_window}")
        if self.sweep_segments is not None and not 0 <= self.sweep_segments[0] <= self.sweep_segments[1]:
            raise ValueError(f"sweep_segments must be (first, last) segment indices with 0 <= first <= last, got "
                             f"{self.sweep_segments}")
        for name, allowed in (("placements", PLACEMENTS), ("motions", MOTIONS)):
            v = getattr(self, name)
            if not v or any(x not in allowed for x in v):
                raise ValueError(f"{name} must be a non-empty subset of {allowed}, got {v}")
        for name in ("goal_clearance", "start_clearance", "intrude_distance"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite distance >= 0 metres")


@dataclass
class SceneDraw:
    """One drawn scene: M spheres at the start of the episode.

    Attributes:
        centers: (M, 3) m at step 0; radii: (M,) m; velocities: (M, 3) m/s; stop_steps: (M,) the step after which
        a sphere stops (inf: never); placements, motions: (M,) labels.
    """

    centers: np.ndarray
    radii: np.ndarray
    velocities: np.ndarray
    stop_steps: np.ndarray
    placements: tuple[str, ...]
    motions: tuple[str, ...]

    def positions(self, step: np.ndarray | float, dt: float) -> np.ndarray:
        """Centres (..., M, 3) after ``step`` control steps (intruding spheres stop)."""
        s = np.minimum(np.asarray(step, dtype=np.float64)[..., None], self.stop_steps)  # (..., M)
        return self.centers + self.velocities * (s * dt)[..., None]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


def _perpendicular(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    v -= v.dot(t) * t
    return _unit(v)


def _capsule_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points p (N, 3) to segments a-b (S, 3) -> (N, S)."""
    ab = b - a
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - closest, axis=-1)


def sample_scene(rng: np.random.Generator, tcp_path: np.ndarray, arm_frames: np.ndarray, arm_radii,
                 goal: np.ndarray, dt: float, cfg: SceneConfig,
                 start_gap: Callable[[np.ndarray, float], float] | None = None,
                 goal_gap: Callable[[np.ndarray, float], float] | None = None,
                 keep_out: Callable[[np.ndarray, float], bool] | None = None) -> SceneDraw:
    """Draw a scene (see the module docstring).

    Args:
        rng: the episode's generator; tcp_path: (T, 3) m, the expert's executed tcp positions, step 0 first;
        arm_frames: (T, F, 3) m, the arm's frame origins at those steps (consecutive frames joined by capsules of
        ``arm_radii`` (F-1,) m); goal: (3,) m; dt: seconds per step; cfg: :class:`SceneConfig`;
        start_gap: optional exact check ``(center (3,), radius) -> distance (m)`` from a sphere to the robot's real
        geometry at the start (the capsules of ``arm_frames`` are checked in any case); goal_gap: the same for
        the robot holding at the goal (the last pose of ``arm_frames``); keep_out: optional
        ``(centres (S, 3) m at every step of the episode, radius) -> True`` to redraw a sphere whose motion comes
        somewhere it must not (e.g. a robot's fixed base).
    """
    tcp_path = np.asarray(tcp_path, np.float64)
    arm_frames = np.asarray(arm_frames, np.float64)
    arm_radii = np.asarray(arm_radii, np.float64)
    goal = np.asarray(goal, np.float64)
    T = len(tcp_path)
    seg = np.linalg.norm(np.diff(tcp_path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    reached = np.flatnonzero(np.linalg.norm(tcp_path - goal, axis=1) <= 0.05)
    t_goal = int(reached[0]) if len(reached) else T - 1
    moving = max(int(np.searchsorted(arc, arc[-1] * 0.999)), 2)  # the expert's motion, without the hold
    steps = np.arange(cfg.episode_steps + 1, dtype=np.float64)

    def one_sphere():
        r = float(rng.uniform(*cfg.radius_range))
        place = str(rng.choice(cfg.placements))
        motion = str(rng.choice(cfg.motions))
        if place == "path":
            i = int(np.searchsorted(arc, rng.uniform(0.2, 0.8) * arc[-1]))
            i = min(max(i, 1), T - 1)
            tangent = _unit(tcp_path[i] - tcp_path[i - 1])
            p = tcp_path[i] + _perpendicular(tangent, rng) * rng.uniform(0.0, 0.5 * r)
            t_p = i
        elif place == "goal":
            approach = _unit(tcp_path[0] - goal)
            u = _unit(approach + rng.normal(scale=0.5, size=3))
            p = goal + u * (r + cfg.goal_clearance + rng.uniform(0.005, 0.02))
            tangent, t_p = -approach, t_goal
        else:
            lo, hi = cfg.sweep_window  # the default (0, 1): a step in 1 .. moving
            t_p = min(int(rng.integers(max(int(lo * moving), 1), int(hi * moving) + 1)), T - 1)
            first, last = cfg.sweep_segments or (2, arm_frames.shape[1] - 2)
            k = int(rng.integers(first, last + 1))  # default: forearm .. hand segments
            a, b = arm_frames[t_p, k], arm_frames[t_p, k + 1]
            tangent = _unit(tcp_path[t_p] - tcp_path[t_p - 1])
            p = a + (b - a) * rng.uniform() + _perpendicular(_unit(b - a), rng) * rng.uniform(0.0, 0.5 * r)
        speed = float(rng.uniform(*cfg.speed_range))
        stop = math.inf
        if motion == "static" or speed == 0.0:
            v, c = np.zeros(3), p
        elif motion == "crossing":
            v = _perpendicular(tangent, rng) * speed
            c = p - v * t_p * dt
        elif motion == "oncoming":
            v = -tangent * speed
            c = p - v * t_p * dt
        else:  # intruding: from the side, stops at p by 0.6 t_p
            d = min(cfg.intrude_distance, speed * max(0.6 * t_p, 1.0) * dt)
            side = _perpendicular(tangent, rng)
            v, c = -side * speed, p + side * d
            stop = d / speed / dt
        return SceneDraw(c[None], np.array([r]), v[None], np.array([stop]), (place,), (motion,))

    def valid(sphere: SceneDraw) -> bool:
        gap = np.linalg.norm(sphere.positions(steps, dt) - goal, axis=-1) - sphere.radii  # (S, 1)
        if gap.min() < cfg.goal_clearance:
            return False
        if keep_out is not None and keep_out(sphere.positions(steps, dt)[:, 0], float(sphere.radii[0])):
            return False
        c = sphere.centers
        start = np.concatenate([_capsule_distance(c, arm_frames[0, :-1], arm_frames[0, 1:]) - arm_radii,
                                np.linalg.norm(c - tcp_path[0], axis=-1)[:, None]], axis=1)
        if (start - sphere.radii[:, None]).min() < cfg.start_clearance:
            return False
        if start_gap is not None and start_gap(c[0], float(sphere.radii[0])) < cfg.start_clearance:
            return False
        # the arm must fit at the goal: clear of the sphere while the expert would arrive and hold there
        late = sphere.positions(np.arange(t_goal, t_goal + 41, 5, dtype=np.float64), dt)[:, 0]  # (9, 3)
        rest = late[-1] if sphere.motions[0] in ("static", "intruding") else None
        if not (cfg.exact_rest_check and rest is not None and goal_gap is not None):
            at_goal = _capsule_distance(late, arm_frames[-1, :-1], arm_frames[-1, 1:]) - arm_radii
            if (at_goal - sphere.radii[0]).min() < cfg.goal_clearance:
                return False
        return rest is None or goal_gap is None or goal_gap(rest, float(sphere.radii[0])) >= cfg.goal_clearance

    n = int(rng.integers(cfg.n_min, cfg.n_max + 1))
    spheres = []
    for _ in range(n):  # each sphere redrawn on its own: the number of spheres stays uniform
        for _ in range(cfg.max_tries):
            sph = one_sphere()
            if valid(sph):
                spheres.append(sph)
                break
        else:
            raise RuntimeError(f"no valid sphere in {cfg.max_tries} draws; loosen the SceneConfig")
    return SceneDraw(np.concatenate([x.centers for x in spheres]), np.concatenate([x.radii for x in spheres]),
                     np.concatenate([x.velocities for x in spheres]), np.concatenate([x.stop_steps for x in spheres]),
                     tuple(x.placements[0] for x in spheres), tuple(x.motions[0] for x in spheres))
