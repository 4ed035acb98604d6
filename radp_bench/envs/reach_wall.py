"""MetaWorld's ``reach-wall-v3`` in the spaces of ``reach-v3``: a test task nobody here designed (issue #30, item 4).

MetaWorld's own scene: a brick wall (a box 24 x 2 x 12 cm, centred at (0.10, 0.75, 0.06) m; the top at z = 0.12 m)
between the hand's start (tcp at about (0, 0.6, 0.155) m) and a goal drawn behind it (x in [-0.05, 0.05], y in
[0.85, 0.90], z in [0.05, 0.30] m). The goals lie inside ``reach-v3``'s goal box, so a policy trained on the
wall-free reach (``checkpoints/reach-v3-*``) sees observations from its own training range; only the wall is new.
A straight reach to a low goal runs into it.

- **Spaces** are :class:`~radp_bench.envs.reach_obstacle.ReachObstacleEnv`'s: action (3,) the absolute tcp target
  in metres, observation (6,) ``[tcp, goal]``. The wall is not observed. Cameras see it:
  :attr:`~ReachWallEnv.obstacle_bodies` names it, so a perceived guide (``GuideSpec.perception``) is prompted to
  its points, segmented by geom id (ground truth), and nothing else of it is given.
- **The wall collides**, as MetaWorld built it (a real wall does): the arm is stopped by it, not passed through.
- **Contact is counted exactly**: ``info["collision"]`` when the tcp is inside the wall's box (its signed
  distance), ``info["arm_collision"]`` when any geom of the whole arm (links, hand, claws, pads) touches it
  (python-fcl on MuJoCo's own shapes, :meth:`ReachWallEnv.arm_clearance`), so strict success is MetaWorld's
  success (tcp within 5 cm of the goal) with zero contact steps with the wall.
- **The expert** is MetaWorld's scripted reach-wall policy (``SawyerReachWallV3Policy``: while the hand is in front
  of the wall and below 0.25 m it aims 1 m above the goal, so it rises over the wall; then at the goal), acting on
  the tcp as ``reach-v3``'s expert does: the reference for path lengths, which knows the wall.
"""

from __future__ import annotations

import warnings

import numpy as np

from radp_bench.envs.mujoco_shapes import BodyShapes, in_contact
from radp_bench.envs.reach_obstacle import ReachObstacleEnv, ReachTask, _arm_shapes
from radp_bench.task import register_task
from radp_guide.collision import Clearance

__all__ = ["ReachWallEnv", "ReachWallTask", "WALL_BODY", "wall_expert_target"]

#: the wall's body in MetaWorld's model
WALL_BODY = "wall"
#: m: the hand (MetaWorld's ``obs[:3]``, which its expert's rule reads) above the tcp, with the fixed orientation
_HAND_ABOVE_TCP = np.array([0.0, 0.0, 0.045])
_GAIN = 5.0  # metaworld.policies.SawyerReachWallV3Policy's proportional gain


def wall_expert_target(obs: np.ndarray, action_scale: float = 0.01) -> np.ndarray:
    """obs (6,) ``[tcp, goal]`` m -> (3,) absolute tcp target m: MetaWorld's scripted reach-wall rule (aim 1 m above
    the goal while the hand is in the box x in [-0.1, 0.3], y in [0.6, 0.8], z < 0.25 m in front of the wall; else
    at the goal), with the gain and per-step clip of its policy."""
    tcp, goal = np.asarray(obs[:3], np.float64), np.asarray(obs[3:6], np.float64)
    hand = tcp + _HAND_ABOVE_TCP
    in_front = -0.1 <= hand[0] <= 0.3 and 0.6 <= hand[1] <= 0.8 and hand[2] < 0.25
    desired = goal + np.array([0.0, 0.0, 1.0]) if in_front else goal
    return tcp + np.clip(_GAIN * (desired - tcp), -1.0, 1.0) * action_scale


def _box_signed_distance(point: np.ndarray, center: np.ndarray, rot: np.ndarray, half: np.ndarray) -> float:
    q = np.abs(rot.T @ (point - center)) - half
    return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))


class ReachWallEnv(ReachObstacleEnv):
    """``reach-wall-v3`` (see the module docstring). Args are :class:`ReachObstacleEnv`'s; ``obstacle`` is
    ``"wall"`` (the only kind: MetaWorld's wall and no spheres; ``reset(options={"scene": ...})`` can still add
    spheres)."""

    metaworld_name = "reach-wall-v3"
    obstacle_kinds = ("wall",)
    fixed_obstacles = (WALL_BODY,)

    def __init__(self, obstacle: str = "wall", **kwargs):
        super().__init__(obstacle, **kwargs)
        m = self._mw.model
        self._wall = BodyShapes(m, WALL_BODY, collision_only=True)
        g = self._wall.geom_ids
        d = self._mw.data
        self._wall_boxes = (d.geom_xpos[g].copy(), d.geom_xmat[g].reshape(-1, 3, 3).copy(), m.geom_size[g].copy())

    def wall_boxes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The wall's collision boxes: centres (W, 3) m, rotations (W, 3, 3), half sizes (W, 3) m (it never
        moves). Metrics read these; a perceived guide never does."""
        return tuple(a.copy() for a in self._wall_boxes)

    def _place_preset(self, rng: np.random.Generator) -> None:
        self.scene_draw = None
        self._set_spheres(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))

    def _sphere_info(self, point: np.ndarray) -> dict:
        """The spheres' ``clearance`` and ``collision`` of the tcp (none unless set), and the wall's: the tcp's
        signed distance to its boxes (m; < 0 inside)."""
        info = super()._sphere_info(point)
        wall = min(_box_signed_distance(point, c, r, h) for c, r, h in zip(*self._wall_boxes, strict=True))
        return {"clearance": min(info["clearance"], wall), "collision": bool(info["collision"] or wall < 0.0)}

    def _has_obstacles(self) -> bool:
        return True  # the wall: the arm check runs every step, with or without spheres

    def arm_clearance(self, cutoff: float = 0.1) -> Clearance:
        """Exact clearance between the whole arm and the wall (and any spheres set), python-fcl on MuJoCo's own
        shapes: the closest (or the first colliding) of the two checks; distance exact below ``cutoff`` m."""
        if self._arm_shapes is None:
            self._arm_shapes = _arm_shapes(self._mw.model)
        wall = self._arm_shapes.clearance_to(self._mw.data, self._wall, cutoff)
        if not len(self._radii):
            return wall
        spheres = super().arm_clearance(cutoff)
        if wall.error or spheres.error:
            return wall if wall.error else spheres
        if wall.collision != spheres.collision:
            return wall if wall.collision else spheres
        return wall if wall.distance <= spheres.distance else spheres

    def wall_contact(self) -> bool:
        """Whether MuJoCo reports a contact between any robot geom and the wall now (the physical touch)."""
        m = self._mw.model
        if self._arm_shapes is None:
            self._arm_shapes = _arm_shapes(m)
        wall, arm = np.zeros(m.ngeom, dtype=bool), np.zeros(m.ngeom, dtype=bool)
        wall[self._wall.geom_ids], arm[self._arm_shapes.geom_ids] = True, True
        return in_contact(self._mw.data, wall, arm)


@register_task
class ReachWallTask(ReachTask):
    """MetaWorld's reach-wall-v3 in reach-v3's spaces, evaluated with reach-v3's policies (trained without a wall):
    :class:`ReachWallEnv` and MetaWorld's scripted reach-wall expert."""

    name = "reach-wall-v3"
    obstacle_kinds = ReachWallEnv.obstacle_kinds
    checkpoint_task = "reach-v3"

    def reference_kind(self, obstacle: str) -> str:
        """``"wall"``: the seed's goal is reach-wall's, and the reference expert goes over the wall."""
        return "wall"

    def make_env(self, obstacle: str = "wall", obstacle_speed: float = 0.3, **kwargs) -> ReachWallEnv:
        return ReachWallEnv(self.check_obstacle(obstacle), obstacle_speed=obstacle_speed, **kwargs)

    def expert(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.stack([wall_expert_target(o) for o in np.asarray(obs)])
