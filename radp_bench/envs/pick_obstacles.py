"""The paper's grasp-and-lift among unseen obstacles (Section IV-C, issue #30), on MetaWorld's ``pick-place-v3``.

The robot grasps the puck and carries it to the goal in the air, as MetaWorld's pick-place task (and its
scripted expert) does; a policy is trained on obstacle-free demonstrations (``--task mw-pick-place-v3``, the same
observation and action). Here 1-3 obstacles of mixed shapes (sphere, box, capsule, cylinder) stand between the
lifted puck and the goal, as MuJoCo bodies (:mod:`radp_bench.envs.obstacle_bodies`: cameras see them; they do not
collide physically, and every contact is counted exactly):

- **observation** (39,) and **action** (4,): MetaWorld's, unchanged (the obstacles are not observed);
- **obstacle kinds**, the paper's C1-C4: ``"static"``; ``"moving"`` (each crosses the carrying path at 0.1-0.25
  m/s, timed to pass the crossing point when the expert's puck would); ``"appear"`` (static, put in the way at a
  step drawn between a third of the way and 5 steps before the expert's puck would get there); ``"vanish"``
  (static, there from the start and taken away in the same window: the direct way opens again); ``"mixed"`` (one
  of the four per episode); ``"none"``;
- **placement**: on the expert's own carrying path (its obstacle-free rollout of the seed, from the lift to the
  goal, at 30-70 % of its length), up to 2 cm off it, at least 6 cm (surface) from the goal and from the puck's
  start, above the table; sizes 2.5-4.5 cm (sphere radius, box half-size, capsule and cylinder radius with a
  3-6 cm half-length);
- **contact** (``info["collision"]``): MuJoCo's exact distance (``mj_geomDistance``) between every obstacle and
  the puck or the gripper (hand, fingers, pads); the rest of the arm through :meth:`arm_clearance` (the rollout's
  whole-arm check). ``info["clearance"]``: metres from the puck and the gripper to the nearest obstacle;
- **success**: MetaWorld's (the puck within 7 cm of the goal); strict success adds no contact at all.

Seeding: the scene of a seed is the same in every instance (the obstacles from their own stream, ``[seed, salt]``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import gymnasium as gym
import mujoco
import numpy as np

from radp_bench.envs.metaworld_tasks import MAX_EPISODE_STEPS, MetaWorldTask, seeded_metaworld, seeded_reset
from radp_bench.envs.mujoco_shapes import _subtree, in_contact
from radp_bench.envs.obstacle_bodies import KINDS, ObstacleBodies, with_obstacle_slots
from radp_bench.perception import DepthConfig, PerceptionConfig
from radp_bench.task import SphereScene, register_task
from radp_guide.collision import Clearance

__all__ = ["PickObstacleEnv", "CarriedObstacles", "draw_carry_obstacles", "grasp_zone", "DeltaGuidedTask",
           "PickObstaclesTask", "MetaWorldWallEnv", "PickPlaceWallEnv", "PickPlaceWallTask", "ButtonPressWallEnv",
           "ButtonPressWallTask", "PICK_KINDS", "PICK_PERCEPTION", "SLOTS"]

#: obstacle kinds (the paper's C1-C4, and one of them per episode)
PICK_KINDS = ("none", "static", "moving", "appear", "vanish", "mixed")
#: slots per shape kind in the model
SLOTS = 3
_SALT = 0x9C4  # the obstacles' random stream
_GRIPPER = "hand"  # the gripper: this body's subtree (hand, claws, pads), counted with the puck
_NEAR = 0.2  # m: mj_geomDistance's search range (a clearance beyond it reads as this)
_PUCK_REST_Z = 0.02  # m: the puck's centre resting on the table
_LIFTED = 0.01  # m above its resting height: the puck counts as lifted
_GRASP_TCP = np.array([0.0, 0.0, 0.035])  # m: the tcp from the centre of a grasped puck (measured on the model)
_CLOSED = 0.6  # the gripper's opening (obs[3]: 1 open, 0.44-0.45 closed on the puck) below which it counts as closed
_AT_GRASP = 0.02  # m: the tcp within this of its grasp of the puck holds it (with the gripper closed)
#: the guide's cameras: MetaWorld's close corner4 view and the corner view, 96 x 72 rays each, robot and table
#: see-through, 1.5 cm voxels, at most 64 points (the obstacles are 2.5-4.5 cm: 10-40 points each tick)
PICK_PERCEPTION = PerceptionConfig(depth=DepthConfig(cameras=("corner4", "corner"), width=96, height=72,
                                                     voxel=0.015, budget=64, skip_groups=(1,)))


_CLASSES: dict[str, type] = {}  # MetaWorld name -> its goal-observable class with the obstacle slots


def _slotted_class(name: str) -> type:
    if name not in _CLASSES:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        _CLASSES[name] = with_obstacle_slots(ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{name}-goal-observable"],
                                             {k: SLOTS for k in KINDS})
    return _CLASSES[name]


class CarriedObstacles:
    """What the grasp-and-lift environments share about their obstacles (:func:`draw_carry_obstacles`' dicts in
    ``self._obstacles``, the episode's step ``self._steps``, the model's ``self.obstacle_bodies``)."""

    def _present(self) -> list[dict]:
        """The obstacles there at this step (an appearing one from its start, a vanishing one until its stop)."""
        return [o for o in self._obstacles if o["start"] <= self._steps < o["stop"]]

    def _place(self) -> None:
        """Put the obstacle bodies where the obstacles present are (the rest of the slots parked)."""
        by_kind = {k: [] for k in KINDS}
        for o in self._present():
            by_kind[o["shape"]].append(o)
        for k, obs in by_kind.items():
            self.obstacle_bodies.place(k, [o["center"] for o in obs], [o["size"] for o in obs],
                                       [o["quat"] for o in obs] if obs else None)

    def _present_geoms(self) -> list[int]:
        """The geom ids of the obstacles present, in :meth:`_place`'s slot order."""
        slots, out = dict.fromkeys(KINDS, 0), []
        for o in self._present():
            out.append(self.obstacle_bodies.geom(o["shape"], slots[o["shape"]]))
            slots[o["shape"]] += 1
        return out

    def scene(self) -> SphereScene:
        """The obstacles present now as their bounding spheres (for the rollout's bookkeeping; contact is exact)."""
        obs = self._present()
        if not obs:
            return SphereScene.empty()
        r = [_bounding_radius(o["shape"], o["size"]) for o in obs]
        return SphereScene(np.array([o["center"] for o in obs]), np.array(r), np.array([o["velocity"] for o in obs]))


class PickObstacleEnv(CarriedObstacles, gym.Env):
    """MetaWorld pick-place with unseen obstacles (module docstring).

    Args:
        obstacle: one of :data:`PICK_KINDS`; terminate_on_success: end at the first success step;
        max_episode_steps: truncation (<= 500).
    """

    metadata = {"render_modes": []}
    arm_info = True
    metaworld_name = "pick-place-v3"  #: the MetaWorld task it runs
    obstacle_kinds = PICK_KINDS
    fixed_obstacles: tuple[str, ...] = ()  #: the MetaWorld model's own obstacle bodies (cameras see them)

    def __init__(self, obstacle: str = "static", terminate_on_success: bool = True,
                 max_episode_steps: int = MAX_EPISODE_STEPS):
        if obstacle not in self.obstacle_kinds:
            raise ValueError(f"obstacle must be one of {self.obstacle_kinds}, got {obstacle!r}")
        if not (isinstance(max_episode_steps, int) and 1 <= max_episode_steps <= MAX_EPISODE_STEPS):
            raise ValueError(f"max_episode_steps must be an int in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps!r}")
        cls = _slotted_class(self.metaworld_name)
        self._mw = seeded_metaworld(cls)
        self._shadow = None  # built at the first placement: the expert's obstacle-free rollout of each seed
        self.kind, self.terminate_on_success, self.max_episode_steps = obstacle, bool(terminate_on_success), \
            max_episode_steps
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.dt = float(self._mw.dt)
        self.obstacle_bodies = ObstacleBodies(self._mw.model, self._mw.data, self.fixed_obstacles)
        m = self._mw.model
        fixed = np.zeros(m.nbody, dtype=bool)
        for name in self.fixed_obstacles:
            fixed[_subtree(m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))] = True
        #: the fixed obstacles' collision geoms (contype or conaffinity set: MetaWorld's wall_col, not its picture)
        self._fixed_geoms = [g for g in range(m.ngeom) if fixed[m.geom_bodyid[g]]
                             and (m.geom_contype[g] or m.geom_conaffinity[g])]
        self._fixed_mask = np.zeros(m.ngeom, dtype=bool)
        self._fixed_mask[self._fixed_geoms] = True
        gripper = np.zeros(m.nbody, dtype=bool)
        gripper[_subtree(m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, _GRIPPER))] = True
        robot = np.zeros(m.nbody, dtype=bool)
        robot[_subtree(m, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "right_l0"))] = True
        puck = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "objGeom")
        body = m.geom_bodyid
        self._near_geoms = np.array([g for g in range(m.ngeom) if gripper[body[g]] or g == puck])
        self._arm_geoms = np.array([g for g in range(m.ngeom) if robot[body[g]] and not gripper[body[g]]])
        self._obstacles: list[dict] = []
        self._steps, self._done, self._next_seed = 0, True, 0
        self._fromto = np.zeros(6)
        from metaworld.policies import SawyerPickPlaceV3Policy

        self._expert = SawyerPickPlaceV3Policy()

    @property
    def mujoco_env(self):
        """The wrapped MetaWorld environment (its ``model`` and ``data``)."""
        return self._mw

    @property
    def max_speed(self) -> float:
        return float(self._mw.action_scale) / self.dt

    # ------------------------------------------------------------------ the scene
    def _expert_path(self, seed: int) -> np.ndarray:
        """The expert's obstacle-free puck positions (T, 3) m for ``seed`` (the shadow environment)."""
        if self._shadow is None:
            self._shadow = seeded_metaworld(_slotted_class(self.metaworld_name))
        sh = self._shadow
        obs = seeded_reset(sh, seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            path = []
            for _ in range(MAX_EPISODE_STEPS):
                a = np.clip(self._expert.get_action(obs), -1.0, 1.0)
                obs, _, _, _, info = sh.step(a.astype(np.float32))
                path.append(obs[4:7].copy())
                if info["success"]:
                    break
        return np.array(path)

    def _draw(self, seed: int) -> list[dict]:
        return draw_carry_obstacles(np.random.default_rng([seed, _SALT]), self.kind, lambda: self._expert_path(seed),
                                    self._mw.obj_init_pos.copy(), self._mw._target_pos.copy(), self.dt)

    def arm(self):
        return None

    # ------------------------------------------------------------------ contact
    def _distance(self, geoms: np.ndarray) -> float:
        """Metres between ``geoms`` and the obstacles present (negative: penetration; _NEAR when farther)."""
        m, d = self._mw.model, self._mw.data
        best = _NEAR
        present = self._present()
        if not present and not self._fixed_geoms:
            return math.inf
        obstacle_geoms = list(self._fixed_geoms) + self._present_geoms()
        for g in geoms:
            for og in obstacle_geoms:
                best = min(best, mujoco.mj_geomDistance(m, d, int(g), og, _NEAR, self._fromto))
        if self._fixed_geoms and best >= 0.0:  # a wall collides: MuJoCo's solver holds a pressed geom at ~0 depth
            ours = np.zeros(m.ngeom, dtype=bool)
            ours[geoms] = True
            if in_contact(d, self._fixed_mask, ours):
                best = -1e-9  # counted as a contact
        return float(best)

    def arm_clearance(self) -> Clearance:
        """Exact clearance of the arm's other links (not the gripper, counted in ``info``) from the obstacles."""
        dist = self._distance(self._arm_geoms)
        return Clearance(max(dist, 0.0), dist < 0.0)

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        s = self._next_seed if seed is None else int(seed)
        self._next_seed = s + 1
        obs = seeded_reset(self._mw, s)
        self._steps, self._done = 0, False
        self._obstacles = self._draw(s)  # from the shadow environment's rollout: this one is untouched
        self._place()
        return np.asarray(obs, dtype=np.float64), {"success": False, **self._contact()}

    def _contact(self) -> dict:
        dist = self._distance(self._near_geoms)
        return {"collision": bool(dist < 0.0), "clearance": float(dist)}

    def step(self, action):
        if self._done:
            raise gym.error.ResetNeeded("call reset() before step() (and after an episode ends)")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.isfinite(a).all():
            raise ValueError(f"action must be MetaWorld's finite (4,) [hand xyz delta, gripper] in [-1, 1], got "
                             f"{np.asarray(action).tolist()}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, reward, _, _, info = self._mw.step(np.clip(a, -1.0, 1.0).astype(np.float32))
        self._steps += 1
        for o in self._obstacles:
            o["center"] = o["center"] + o["velocity"] * self.dt
        self._place()
        out = {"success": bool(info.get("success", 0.0) > 0), **self._contact(), "mw_reward": float(reward)}
        if self.arm_info:
            c = self.arm_clearance()
            out.update(arm_clearance=c.distance, arm_collision=c.collision)
            self.last_arm_clearance = c
        terminated = out["success"] and self.terminate_on_success
        truncated = self._steps >= self.max_episode_steps and not terminated
        self._done = terminated or truncated
        return np.asarray(obs, dtype=np.float64), float(reward), terminated, truncated, out


def draw_carry_obstacles(rng: np.random.Generator, kind: str, expert_path, start: np.ndarray, goal: np.ndarray,
                         dt: float, clear: Callable[[np.ndarray, float], bool] | None = None,
                         tries: int = 50, span: tuple[float, float] = (0.3, 0.7)) -> list[dict]:
    """1-3 obstacles of mixed shapes on an expert's carrying path, for the obstacle ``kind`` (:data:`PICK_KINDS`;
    ``"mixed"`` draws one of the four from ``rng`` first). ``expert_path()``: the carried object's obstacle-free
    positions (T, 3) m (called unless ``kind`` is ``"none"``); start, goal: (3,) m, the object's start and goal;
    dt: seconds per step; clear: None, or ``clear(center (3,) m, bounding radius m) -> bool``, one more test a
    drawn place must pass (e.g. the robot's grasp stays feasible:
    :class:`~radp_bench.envs.franka_pick.FrankaPickEnv`); a place it refuses is drawn again, like one too near the
    start or the goal; tries: draws of each obstacle's place before it is left out (MetaWorld's: 50); span: the
    fractions of the carrying path's length between which a place is drawn (MetaWorld's: 30-70 %). Each obstacle:
    ``{"shape", "center" (3,) m, "size" (k,) m, "quat" (4,), "velocity" (3,) m/s, "start", "stop" (steps)}`` (the
    module docstring's placement and timing)."""
    if kind == "none":
        return []
    if kind == "mixed":
        kind = ("static", "moving", "appear", "vanish")[int(rng.integers(4))]
    path = expert_path()
    lifted = np.flatnonzero(path[:, 2] > start[2] + 0.05)
    carry = path[lifted[0]:] if len(lifted) else path
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(carry, axis=0), axis=1))])
    out = []
    for _ in range(int(rng.integers(1, 4))):
        for _try in range(tries):
            shape = list(KINDS)[int(rng.integers(4))]
            s = rng.uniform(0.025, 0.045)
            size = {"sphere": [s], "box": rng.uniform(0.025, 0.045, 3), "capsule": [s, rng.uniform(0.03, 0.06)],
                    "cylinder": [s, rng.uniform(0.03, 0.06)]}[shape]
            reach = _bounding_radius(shape, np.asarray(size, float))
            i = int(np.searchsorted(arc, rng.uniform(*span) * arc[-1]))
            i = min(i, len(carry) - 1)
            center = carry[i] + rng.uniform(-0.02, 0.02, 3)
            ok = (np.linalg.norm(center - goal) - reach > 0.06 and np.linalg.norm(center - start) - reach > 0.06
                  and center[2] - reach > 0.0 and all(np.linalg.norm(center - o["center"]) > 0.08 for o in out)
                  and (clear is None or bool(clear(center, reach))))
            if ok:
                break
        else:
            continue
        angle = rng.uniform(0, np.pi)
        quat = np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])  # about z
        ob = {"shape": shape, "center": center, "size": np.asarray(size, float), "quat": quat,
              "velocity": np.zeros(3), "start": 0, "stop": math.inf}
        t_cross = (lifted[0] if len(lifted) else 0) + i  # steps until the expert's object passes there
        if kind == "moving":
            direction = carry[min(i + 1, len(carry) - 1)] - carry[max(i - 1, 0)]
            side = np.cross(direction, [0.0, 0.0, 1.0])
            side /= max(np.linalg.norm(side), 1e-9)
            speed = rng.uniform(0.1, 0.25)
            ob["velocity"] = side * speed * rng.choice([-1.0, 1.0])
            ob["center"] = center - ob["velocity"] * t_cross * dt
        elif kind == "appear":  # put in the way while the object is on its way there
            ob["start"] = int(rng.integers(max(1, t_cross // 3), max(2, t_cross - 5)))
        elif kind == "vanish":  # taken away before the object gets there: the direct way opens again
            ob["stop"] = int(rng.integers(max(1, t_cross // 3), max(2, t_cross - 5)))
        out.append(ob)
    return out


def grasp_zone(hand: np.ndarray, obj: np.ndarray, zone: float, height: float | None = None) -> np.ndarray:
    """(B,) bool: ``hand`` (B, 3) m within ``zone`` metres of ``obj`` (B, 3) m horizontally and, with ``height``,
    less than ``height`` metres above it (the tasks' ``in_grasp_zone``, :class:`~radp_bench.guides.GraspConfig`)."""
    inside = np.linalg.norm(hand[:, :2] - obj[:, :2], axis=1) < zone
    return inside if height is None else inside & (hand[:, 2] - obj[:, 2] < height)


def _bounding_radius(shape: str, size: np.ndarray) -> float:
    if shape == "sphere":
        return float(size[0])
    if shape == "box":
        return float(np.linalg.norm(size[:3]))
    return float(size[0] + size[1]) if shape == "capsule" else float(np.hypot(size[0], size[1]))


class DeltaGuidedTask(MetaWorldTask):
    """A MetaWorld task guided from depth at the Sawyer gripper's body points along the positions its planned deltas
    reach (:class:`~radp_bench.guides.DeltaPointGuide`): the grasp-and-lift's guide, shared by MetaWorld's wall
    tasks."""

    #: metres from the tcp (``obs[0:3]``, between the finger pads) to the points the guide and its safety filter keep
    #: clear (MetaWorld keeps the hand's orientation fixed): the tcp, the held puck (2-6 cm below it), each finger
    #: (4.5 cm to either side, 4.5 cm up and down), the hand above the fingers (its rail 5.5 cm to either side) and
    #: the wrist. Every surface of the fingers, the pads, the rail and a held puck lies within 3.7 cm of one of
    #: them, the hand's body within 5.5 cm (``tests/test_pick_obstacles.py``, on the model); the wrist's link
    #: above is covered only along its middle
    GUIDED_OFFSETS = ((0.0, 0.0, 0.0), (0.0, 0.0, -0.04),
                      (0.0, 0.045, -0.025), (0.0, -0.045, -0.025), (0.0, 0.045, 0.025), (0.0, -0.045, 0.025),
                      (0.0, 0.035, 0.065), (0.0, -0.035, 0.065), (0.0, 0.0, 0.105), (-0.015, 0.0, 0.15))

    #: metres the hand's mocap moves per unit action per tick (MetaWorld's ``SawyerXYZEnv.action_scale``)
    ACTION_SCALE = 0.01

    def carries(self, obs: np.ndarray) -> np.ndarray:
        """(B,) bool: the object (``obs[4:7]``) moves with the hand. Nothing is carried here; a grasp task
        (:class:`PickObstaclesTask`) says when. obs (B, 39)."""
        return np.zeros(len(obs), dtype=bool)

    def predict_obs(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The observation one tick after ``action`` (B, 4) from ``obs`` (B, 39), for a delayed policy that plans
        for the state its first action executes in (``RealtimeConfig(predict_state=True)``): the hand moves by
        :attr:`ACTION_SCALE` times the clipped delta (metres), a carried object (:meth:`carries`) with it, the
        gripper opening and everything else stay, and the previous frame (``obs[18:36]``) becomes the current one's
        copy. A model, not the simulator: the measured hand lags its mocap by about a tick."""
        obs = np.asarray(obs, dtype=np.float64)
        a = np.asarray(action, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != 39 or a.shape != (len(obs), 4):
            raise ValueError(f"predict_obs: obs must be (B, 39) and action (B, 4) MetaWorld units, got "
                             f"{obs.shape} and {a.shape}")
        out = obs.copy()
        out[:, 18:36] = obs[:, 0:18]
        delta = self.ACTION_SCALE * np.clip(a[:, :3], -1.0, 1.0)
        out[:, 0:3] += delta
        out[:, 4:7] += np.where(self.carries(obs)[:, None], delta, 0.0)
        return out

    def guide(self, spec, envs, level_weight):
        """The obstacles from depth (``spec.perception``; :data:`PICK_PERCEPTION` when None: these tasks have no
        oracle guide), charged at :attr:`GUIDED_OFFSETS` (the hand, the fingers, a held puck) along the positions
        the planned deltas reach (:class:`~radp_bench.guides.DeltaPointGuide`)."""
        from dataclasses import replace

        from radp_bench.guides import DeltaPointGuide

        if spec.perception is None:
            spec = replace(spec, perception=PICK_PERCEPTION)
        return DeltaPointGuide(spec, self, envs, float(envs[0].mujoco_env.action_scale), self.GUIDED_OFFSETS,
                               level_weight)


@register_task
class PickObstaclesTask(DeltaGuidedTask):
    """Grasp-and-lift among unseen obstacles: :class:`PickObstacleEnv` and MetaWorld's pick-place expert (which does
    not see them). Train on ``mw-pick-place-v3``'s demonstrations (the same observation and action)."""

    name = "mw-pick-place-obstacles"
    mw_name = "pick-place-v3"
    obstacle_kinds = PICK_KINDS

    def carries(self, obs: np.ndarray) -> np.ndarray:
        """(B,) bool: the puck is being carried. Either it is lifted (1 cm above its rest), or the closed gripper
        holds it: the opening is below 0.6, and the tcp is within 2 cm of its grasp of the puck. The second case
        covers a puck still on the table: for a goal low behind a wall, the policy slides the puck along the table
        towards the goal. obs (B, 39)."""
        obs = np.asarray(obs, dtype=np.float64)
        puck = obs[:, 4:7]
        lifted = puck[:, 2] > _PUCK_REST_Z + _LIFTED
        gripped = (obs[:, 3] < _CLOSED) & (np.linalg.norm(obs[:, 0:3] - (puck + _GRASP_TCP), axis=1) < _AT_GRASP)
        return lifted | gripped

    def guide_anchor(self, obs: np.ndarray) -> np.ndarray:
        """Where the guide's repulsion is free (``RepelPoints``' ``obstacle_anchor``): the tcp at its grasp of the
        puck until the puck is carried (:meth:`carries`), then at the goal with the puck held. obs (B, 39) -> (B, 3)
        metres."""
        obs = np.asarray(obs, dtype=np.float64)
        puck, goal = obs[:, 4:7], obs[:, -3:]
        return np.where(self.carries(obs)[:, None], goal, puck) + _GRASP_TCP

    def in_grasp_zone(self, obs: np.ndarray, zone: float, height: float | None = None) -> np.ndarray:
        """(B,) bool: the tcp within ``zone`` metres (horizontally) of the puck, and less than ``height`` metres
        above it (None: at any height), the puck not carried yet (:meth:`carries`; the guide leaves the grasp to
        the policy there, :class:`~radp_bench.guides.GraspConfig`). obs (B, 39)."""
        obs = np.asarray(obs, dtype=np.float64)
        return grasp_zone(obs[:, 0:3], obs[:, 4:7], zone, height) & ~self.carries(obs)

    def make_env(self, obstacle: str = "static", obstacle_speed: float = 0.0, **kwargs) -> PickObstacleEnv:
        return PickObstacleEnv(self.check_obstacle(obstacle), **kwargs)


class MetaWorldWallEnv(PickObstacleEnv):
    """A MetaWorld task with its own brick wall (``metaworld_name``, set by each subclass), with
    :class:`PickObstacleEnv`'s observation (39,), action (4,), contact and camera interface: a test task nobody here
    designed (issue #30, item 4), for policies trained on the wall-free task. The wall is not observed (the
    observation is MetaWorld's, unchanged).

    - **The wall collides**, as MetaWorld built it (a real wall does); cameras see it (:attr:`obstacle_bodies`
      names it, so a perceived guide is prompted to its points by geom id).
    - **Contact is counted exactly**: ``info["collision"]`` when the object or the gripper (hand, fingers, pads) is
      within the wall (``mj_geomDistance`` < 0) or MuJoCo reports a contact with it; the rest of the arm through
      :meth:`arm_clearance`. Strict success is MetaWorld's success with no contact step.
    - ``obstacle`` is ``"wall"`` (the only kind: MetaWorld's wall, nothing added).
    """

    obstacle_kinds = ("wall",)
    fixed_obstacles = ("wall",)

    def _draw(self, seed: int) -> list[dict]:
        return []  # MetaWorld's wall only

    def set_wall_collides(self, collides: bool) -> None:
        """Let the wall stop the robot (MetaWorld's model, the default) or let it pass through (for analyses of
        which poses would touch it, e.g. ``benchmarks/press_feasibility.py``). Contact is still counted either way:
        ``info["clearance"]`` and ``info["collision"]`` read MuJoCo's exact distance. Reset keeps the setting."""
        m = self._mw.model
        if not hasattr(self, "_wall_collision"):
            self._wall_collision = {g: (int(m.geom_contype[g]), int(m.geom_conaffinity[g])) for g in self._fixed_geoms}
        for g, (ct, ca) in self._wall_collision.items():
            m.geom_contype[g], m.geom_conaffinity[g] = (ct, ca) if collides else (0, 0)


class PickPlaceWallEnv(MetaWorldWallEnv):
    """MetaWorld's ``pick-place-wall-v3``: a wall (a box 24 x 2 x 12 cm centred at (0.10, 0.75, 0.06) m, the top at
    z = 0.12 m) between the puck (x in [-0.05, 0.05], y in [0.60, 0.65] m) and the goal (x in [-0.05, 0.05], y in
    [0.85, 0.90], z in [0.05, 0.30] m). Both ranges lie inside ``pick-place-v3``'s (puck y in [0.6, 0.7], goal y in
    [0.8, 0.9]), so its policies see observations from their training range; only the wall is new. Carrying the
    puck straight to a goal below about 0.2 m runs the puck or the fingers into it."""

    metaworld_name = "pick-place-wall-v3"


class ButtonPressWallEnv(MetaWorldWallEnv):
    """MetaWorld's ``button-press-wall-v3``: a wall (a box 20 x 2 x 15 cm centred at (0.10, 0.60, 0.075) m, the top
    at z = 0.15 m) between the hand's start (0, 0.4, 0.2) and the button (x in [-0.05, 0.05], y in [0.85, 0.90],
    z 0.115 m), pressed along +y. The button's range lies inside ``button-press-v3``'s (x in [-0.1, 0.1], the same
    y and z) and the hand starts where it does there; only the wall is new. ``button-press-v3``'s expert lowers the
    hand to the button's height before it moves forward, into the wall."""

    metaworld_name = "button-press-wall-v3"


class _WallTask:
    """A MetaWorld wall task's environment (``env_cls``, a :class:`MetaWorldWallEnv`) and its one kind."""

    env_cls: type
    obstacle_kinds = MetaWorldWallEnv.obstacle_kinds

    def make_env(self, obstacle: str = "wall", obstacle_speed: float = 0.0, **kwargs) -> MetaWorldWallEnv:
        return self.env_cls(self.check_obstacle(obstacle), **kwargs)


@register_task
class PickPlaceWallTask(_WallTask, PickObstaclesTask):
    """MetaWorld's pick-place-wall-v3 (:class:`PickPlaceWallEnv`), evaluated with the grasp-and-lift's policies
    (``mw-pick-place-obstacles``' checkpoints, trained on obstacle-free ``pick-place-v3`` demonstrations) and
    guided from depth as that task is. The expert is MetaWorld's scripted pick-place-wall policy, which knows the
    wall (it lifts the puck over it): the reference."""

    name = mw_name = "pick-place-wall-v3"
    env_cls = PickPlaceWallEnv
    checkpoint_task = "mw-pick-place-obstacles"


@register_task
class ButtonPressWallTask(_WallTask, DeltaGuidedTask):
    """MetaWorld's button-press-wall-v3 (:class:`ButtonPressWallEnv`), evaluated with ``mw-button-press-v3``'s
    shipped policies (trained on its obstacle-free demonstrations) and guided from depth as the grasp-and-lift is
    (:class:`DeltaGuidedTask`: the same gripper points). Nothing is grasped (``GuideSpec.grasp`` must be None). The
    expert is MetaWorld's scripted button-press-wall policy, which knows the wall (it goes over it at 0.3 m)."""

    name = mw_name = "button-press-wall-v3"
    env_cls = ButtonPressWallEnv
    checkpoint_task = "mw-button-press-v3"
