"""The Franka Panda grasping a cube and lifting it to a goal, in joint space: ``radp/FrankaPick-v0``.

The paper's robot experiment (Section IV-C) is a Franka doing grasp-and-lift. This is that task in simulation,
on the Panda of :mod:`radp_bench.envs.franka_reach` (the same chain, position actuators, gravity compensation and
50 Hz control), with its two fingers actuated and a real contact between them and the object:

- **The cube**: a 5 cm box of 50 g on a free joint, resting on the floor (z = 0) at a uniform point of
  :data:`CUBE_LOW` .. :data:`CUBE_HIGH`, its faces aligned with the world axes. The simulator computes contacts
  between the fingers' pads and the cube and between the cube and the floor, and nothing else (the arm's links
  never touch the floor in the expert's motions; obstacle contact is measured exactly, not simulated).
- **Action** (8,): joint position targets (7,) rad for ``robot:panda0_joint1..7``, limited as the reach task
  limits them (Franka's joint velocity limits, then the joint ranges), and a gripper command in [-1, 1]: -1 open
  (each finger's target 4 cm from the centre), +1 closed (0 cm), linear between. Out-of-range gripper commands
  are clipped.
- **Observation** (31,): ``[q (7) rad, command (7) rad, hand (3) m, goal (3) m, cube (3) m, opening (1) m,
  gripper command (1), cube - hand (3) m, goal - cube (3) m]``: the measured joint positions, the last limited
  joint command, the end-effector site between the fingertips, the lift goal, the cube's centre, the distance
  between the fingers (sum of both finger joints, 0 to 8 cm), the last gripper command, and the two differences
  the task turns on (a policy given only the absolute positions approached the cube 4-5 cm off after 2,000
  training steps: docs/notebook.md).
- **Start**: the hand pointing down 25 cm above the table's centre (:func:`down_pose`), turned about the base by a
  uniform angle in +-0.3 rad, the other joints with uniform noise of +-0.05 rad, gripper open, at rest.
- **Goal**: uniform in :data:`GOAL_LOW` .. :data:`GOAL_HIGH` (20-45 cm above the floor), at least
  :data:`MIN_LIFT` from the cube.
- **Success**: the cube's centre within :data:`GOAL_TOLERANCE` of the goal (the goals are 20 cm or more above
  the floor, so only a lifted cube succeeds). Terminated on success (reward 1.0), truncated at
  :data:`MAX_EPISODE_STEPS` (8 s).
- **Expert** (:func:`franka_pick_expert`): a function of the observation alone. It moves in joint space
  towards the top-down IK solution (:func:`franka_ik_down`) of a pre-grasp point 12 cm above the cube, descends to
  the grasp point, closes the gripper there until the fingers stop on the cube, and carries the cube to the goal.

- **Obstacles** (:data:`~radp_bench.envs.pick_obstacles.PICK_KINDS`, the paper's C1-C4 as on MetaWorld's
  grasp-and-lift, drawn by the same :func:`~radp_bench.envs.pick_obstacles.draw_carry_obstacles`): 1-3 MuJoCo
  bodies of mixed shapes (sphere, box, capsule, cylinder; 2.5-4.5 cm) on the expert's own carrying path of the
  episode (its obstacle-free rollout in a shadow copy, 30-70 % of the way from the lift to the goal), static,
  moving across the path, put in the way or taken away mid-episode, or one of those per episode (``"mixed"``).
  Each is drawn at least :data:`GRASP_CLEARANCE` from the hand at the pre-grasp, half-way down and at the grasp
  (the top-down grasp stays feasible), and drawn again where it is not; the goal is at least :data:`GOAL_ASIDE`
  from the cube horizontally (``FrankaPickEnv(grasp_clearance=None)``: the first draw, without either).
  They do not collide physically; contact is MuJoCo's exact distance (``mj_geomDistance``) between every obstacle
  and the cube or the gripper (hand, fingers and pads: ``info["collision"]``, ``info["clearance"]``) or the
  arm's other collision meshes (:meth:`FrankaPickEnv.arm_clearance`). Two depth cameras (:data:`CAMERAS`) see
  them; :data:`FRANKA_PICK_PERCEPTION` is the guide's sensor.

Seeding: ``reset(seed=s)`` gives the same start, cube, goal and obstacles for the same ``s``;
``reset(options={"cube": (x, y), "goal": (3,)})`` places the cube and the goal (metres).
"""

from __future__ import annotations

import contextlib
import functools
import math

import gymnasium as gym
import numpy as np

from radp_bench.envs.franka_reach import (
    CONTROL_DT,
    EXPERT_GAIN,
    EXPERT_SPEED,
    FRANKA_VMAX,
    READY,
    SUBSTEPS,
    FrankaReachEnv,
    _assets_dir,
    _Kinematics,
    _spec,
)
from radp_bench.envs.pick_obstacles import PICK_KINDS, CarriedObstacles, draw_carry_obstacles, grasp_zone
from radp_bench.perception import DepthConfig, PerceptionConfig
from radp_bench.task import Task, register_task
from radp_guide.collision import Clearance

__all__ = ["FrankaPickEnv", "FrankaPickTask", "franka_pick_model", "franka_ik_down", "franka_pick_expert", "down_pose",
           "CUBE_HALF", "CUBE_LOW", "CUBE_HIGH", "GOAL_LOW", "GOAL_HIGH", "GOAL_TOLERANCE", "MAX_EPISODE_STEPS",
           "FINGER_OPEN", "PICK_OBS_PARTS", "CAMERAS", "FRANKA_PICK_PERCEPTION", "SLOTS", "HELD_CUBE"]

CUBE_HALF = 0.025  # m: half the cube's edge
CUBE_MASS = 0.05  # kg
CUBE_LOW = np.array([0.40, -0.20])
CUBE_HIGH = np.array([0.60, 0.20])
GOAL_LOW = np.array([0.35, -0.30, 0.20])
GOAL_HIGH = np.array([0.65, 0.30, 0.45])
MIN_LIFT = 0.20  # m: the goal's least distance from the cube's start
GOAL_TOLERANCE = 0.05
MAX_EPISODE_STEPS = 400
#: m: the least clearance of an obstacle's bounding sphere from the hand and the fingers, with the hand
#: top-down at the pre-grasp, half-way down and at the grasp (:class:`FrankaPickEnv`'s ``grasp_clearance``)
GRASP_CLEARANCE = 0.02
#: m: with ``grasp_clearance``, the goal's least horizontal distance from the cube (a goal straight above the cube
#: puts its whole carrying path, where the obstacles stand, in the hand's descent)
GOAL_ASIDE = 0.15
FINGER_OPEN = 0.04  # m: each finger joint's range is 0 .. 4 cm
START_NOISE = 0.05
START_BASE = 0.3
#: m: the hand's site above the cube's centre when it grasps (the pads reach 4.3 cm below the site)
GRASP_HEIGHT = 0.02
PRE_GRASP = 0.12  # m above the grasp point
#: the observation's parts
PICK_OBS_PARTS = {"q": slice(0, 7), "command": slice(7, 14), "ee": slice(14, 17), "goal": slice(17, 20),
                  "cube": slice(20, 23), "opening": slice(23, 24), "grip": slice(24, 25), "to_cube": slice(25, 28),
                  "to_goal": slice(28, 31)}
#: the hand's top-down orientation (world axes of the end-effector site: x = world y, y = world x, z down)
_R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_CUBE_SALT, _GOAL_SALT, _START_SALT, _OBSTACLE_SALT = 5581, 7177, 3301, 0x9C4
#: obstacle slots per shape kind in the model
SLOTS = 3
#: the depth cameras: name -> (eye, target) in metres (in front of the robot, and to its right)
CAMERAS = {"front": ((1.35, 0.0, 0.65), (0.5, 0.0, 0.2)), "side": ((0.55, -1.0, 0.75), (0.5, 0.0, 0.2))}
#: the guide's depth sensor: both cameras, 96 x 72 rays each, 1.5 cm voxels, at most 64 points, the obstacle bodies
#: only (ground-truth segmentation by geom id), the collision meshes (group 3) see-through (the arm's visual meshes
#: are hit and removed as the robot's)
FRANKA_PICK_PERCEPTION = PerceptionConfig(depth=DepthConfig(cameras=tuple(CAMERAS), width=96, height=72, voxel=0.015,
                                                            budget=64, robot_root="panda0_link0", ignore=("world",),
                                                            skip_groups=(3,)))
_NEAR = 0.2  # m: mj_geomDistance's search range
_SPAN = (0.3, 0.9)  # of the carrying path: where the obstacles are drawn with the grasp kept clear
_TRIES = 400  # draws of each obstacle's place (most places on the carrying path are in the hand's grasp poses)


def _look_at(eye, target) -> list[float]:
    """A MuJoCo camera's quaternion at ``eye`` looking at ``target`` (m), the world's z up in the image."""
    import mujoco

    z = np.asarray(eye, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)  # the camera's axes as columns; it looks along -z
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    return q.tolist()


@functools.lru_cache(maxsize=1)
def _compiled_pick_model():
    return _build_pick_model()


def franka_pick_model():
    """The Panda of :func:`~radp_bench.envs.franka_reach.franka_model` with its fingers in contact with a free cube
    on a floor, :data:`SLOTS` parked obstacle bodies of each shape kind (no contact) and the two depth cameras of
    :data:`CAMERAS` (a fresh copy of one compiled ``mujoco.MjModel``; see the module docstring)."""
    import copy

    return copy.deepcopy(_compiled_pick_model())


def _build_pick_model():
    import mujoco

    from radp_bench.envs.obstacle_bodies import KINDS, add_slots

    spec = _spec()
    for b in spec.bodies:
        b.gravcomp = 1.0
    for g in spec.geoms:
        if g.name == "floor":
            g.contype, g.conaffinity = 4, 2
        elif not (g.contype == 1 and g.conaffinity == 0):  # the fingers' pads (class panda_finger) keep theirs
            g.contype, g.conaffinity = 0, 0
    cube = spec.worldbody.add_body(name="cube", pos=[0.5, 0.0, CUBE_HALF])
    cube.add_freejoint(name="cube_free")
    cube.add_geom(name="cube", type=mujoco.mjtGeom.mjGEOM_BOX, size=[CUBE_HALF] * 3, mass=CUBE_MASS,
                  rgba=[0.85, 0.25, 0.2, 1.0], contype=2, conaffinity=5, condim=4, friction=[1.0, 0.005, 0.0001])
    for name, (eye, target) in CAMERAS.items():
        spec.worldbody.add_camera(name=name, pos=list(eye), quat=_look_at(eye, target), fovy=60.0)
    add_slots(spec, {k: SLOTS for k in KINDS})
    with contextlib.chdir(_assets_dir()):
        return spec.compile()


class _DownKinematics(_Kinematics):
    """IK of the hand's position and top-down orientation (damped least squares on the site's 6-D Jacobian)."""

    def set(self, q):
        self.d.qpos[:] = self.m.qpos0  # the cube's free joint keeps a unit quaternion
        self.d.qpos[self.qadr] = q
        self.mj.mj_kinematics(self.m, self.d)

    def ik_down(self, goal, q_init, iters: int = 300, damping: float = 0.05) -> tuple[np.ndarray, float]:
        mj = self.mj
        q = np.asarray(q_init, np.float64).copy()
        jp, jr = np.zeros((3, self.m.nv)), np.zeros((3, self.m.nv))
        lo, hi = self.low + 0.05, self.high - 0.05
        quat, rot = np.zeros(4), np.zeros(3)
        for _ in range(iters):
            self.set(q)
            mj.mj_comPos(self.m, self.d)
            ep = goal - self.d.site_xpos[self.site]
            mj.mju_mat2Quat(quat, (_R_DOWN @ self.d.site_xmat[self.site].reshape(3, 3).T).reshape(-1))
            mj.mju_quat2Vel(rot, quat, 1.0)
            if np.linalg.norm(ep) < 1e-4 and np.linalg.norm(rot) < 1e-3:
                break
            mj.mj_jacSite(self.m, self.d, jp, jr, self.site)
            J = np.vstack([jp[:, self.dofs], jr[:, self.dofs]])
            dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), np.concatenate([ep, rot]))
            q = np.clip(q + dq * min(1.0, 0.2 / max(float(np.abs(dq).max()), 1e-12)), lo, hi)
        self.set(q)
        return q, float(np.linalg.norm(goal - self.d.site_xpos[self.site]))


@functools.lru_cache(maxsize=1)
def _kin() -> _DownKinematics:
    return _DownKinematics(franka_pick_model())


@functools.lru_cache(maxsize=1)
def down_pose() -> np.ndarray:
    """(7,) rad: the top-down pose the episodes start from, the hand 25 cm above the table's centre (0.5, 0) m
    pointing down (computed once by :func:`franka_ik_down`'s IK from the Panda's ready pose; read-only)."""
    q, err = _kin().ik_down(np.array([0.5, 0.0, 0.25]), READY)
    assert err < 1e-3, err
    q.setflags(write=False)
    return q


@functools.lru_cache(maxsize=65536)
def _ik_cached(key: bytes) -> tuple[np.ndarray, float]:
    q, err = _kin().ik_down(np.frombuffer(key, dtype=np.float64), down_pose())
    q.setflags(write=False)
    return q, err


def franka_ik_down(point) -> tuple[np.ndarray, float]:
    """Joint positions (7,) rad putting the hand's site at ``point`` (3,) m pointing straight down, fingers along
    the world's y axis, from the top-down pose :func:`down_pose`; and the remaining position error (m). Deterministic
    and cached per point (rounded to 0.1 mm)."""
    p = np.round(np.asarray(point, dtype=np.float64).reshape(3), 4)
    return _ik_cached(np.ascontiguousarray(p).tobytes())


def _toward(cmd: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The reach expert's joint motion: from ``cmd`` towards ``target``, all joints in step, speed-capped."""
    delta = target - cmd
    cap = EXPERT_SPEED * FRANKA_VMAX * CONTROL_DT / np.maximum(np.abs(delta), 1e-12)
    return cmd + delta * min(EXPERT_GAIN * CONTROL_DT, float(cap.min()), 1.0)


def _holds(obs: np.ndarray) -> np.ndarray:
    """obs (..., 31) -> (...) bool: the gripper closed, the hand within 3 cm of its grasp point on the cube, and
    the fingers stopped on the cube (open less than its width + 6 mm)."""
    o = np.asarray(obs, np.float64)
    hand, cube = o[..., 14:17], o[..., 20:23]
    near = np.linalg.norm(hand - cube - np.array([0.0, 0.0, GRASP_HEIGHT]), axis=-1) < 0.03
    return (o[..., 24] > 0.0) & near & (o[..., 23] < 2 * CUBE_HALF + 0.006)


def franka_pick_expert(obs: np.ndarray) -> np.ndarray:
    """obs (31,) -> the expert's action (8,): joint targets (7,) rad and the gripper command (-1 open, +1 closed).

    Phases, read from the observation alone: carry (the gripper closed on a cube between the fingers) -> the goal;
    close (the hand at the grasp point) -> hold there and close; descend (the hand within 1.5 cm of the cube's
    vertical above it) -> 3 cm down that vertical, open; else -> the pre-grasp point 12 cm above it, open."""
    o = np.asarray(obs, np.float64)
    cmd, hand, goal, cube = o[7:14], o[14:17], o[17:20], o[20:23]
    grip = float(o[24])
    grasp = cube + np.array([0.0, 0.0, GRASP_HEIGHT])
    held = grip > 0.0 and np.linalg.norm(hand - grasp) < 0.03
    if _holds(o):  # the fingers have stopped on the cube: carry it
        return np.append(_toward(cmd, franka_ik_down(goal + [0.0, 0.0, GRASP_HEIGHT])[0]), 1.0)
    if held or np.linalg.norm(hand - grasp) < 0.008:  # at the grasp point: close there
        return np.append(_toward(cmd, franka_ik_down(grasp)[0]), 1.0)
    if np.linalg.norm((hand - grasp)[:2]) < 0.015 and hand[2] > grasp[2]:  # down the vertical, 3 cm at a time
        return np.append(_toward(cmd, franka_ik_down(grasp + [0.0, 0.0, max(0.0, hand[2] - grasp[2] - 0.03)])[0]),
                         -1.0)
    return np.append(_toward(cmd, franka_ik_down(grasp + [0.0, 0.0, PRE_GRASP])[0]), -1.0)


def _point_option(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != shape or not np.isfinite(v).all():
        raise ValueError(f"options[{name!r}] must be a finite {shape} position in metres, got shape {v.shape}: {v}")
    if np.abs(v).max() > 1.2:
        raise ValueError(f"options[{name!r}] = {v.tolist()} m is beyond the Panda's reach (|x|, |y|, z <= 1.2 m; "
                         "millimetres?)")
    return v.copy()


class FrankaPickEnv(CarriedObstacles, FrankaReachEnv):
    """The grasp-and-lift of the module docstring.

    Args:
        obstacle: one of :data:`~radp_bench.envs.pick_obstacles.PICK_KINDS` (the module docstring's obstacles);
        obstacle_speed: unused (the kinds set their speeds; kept for the task interface);
        seed: the first ``reset``'s seed when called without one; max_episode_steps: <= :data:`MAX_EPISODE_STEPS`;
        render_mode: None or ``"rgb_array"``; render_size: (height, width); terminate_on_success: end the episode
        on success (demonstrations: False, the expert holds the cube at the goal);
        grasp_clearance: metres, or None: every obstacle's bounding sphere is drawn at least this far from the
        hand and the fingers with the hand top-down at the pre-grasp, half-way down and at the grasp
        (:data:`GRASP_CLEARANCE`; on 30-90 % of the carrying path, 400 draws), and the goal at least
        :data:`GOAL_ASIDE` from the cube horizontally, so that the top-down grasp stays feasible whatever the
        obstacles do. None: the draw before this test (the first two test runs of docs/results.md, where 25 of
        the 50 ``mixed`` validation episodes put an obstacle within 1 cm of the hand in one of those poses).
    """

    _OPTIONS = ("goal", "cube")
    _CAMERA = ((0.45, 0.0, 0.2), 1.6, 135.0, -25.0)

    def __init__(self, obstacle: str = "none", obstacle_speed: float = 0.3, seed: int | None = None,
                 max_episode_steps: int = MAX_EPISODE_STEPS, render_mode: str | None = None,
                 render_size: tuple[int, int] = (480, 480), terminate_on_success: bool = True,
                 grasp_clearance: float | None = GRASP_CLEARANCE):
        if obstacle not in PICK_KINDS:
            raise ValueError(f"obstacle must be one of {PICK_KINDS}, got {obstacle!r}")
        if grasp_clearance is not None and not 0.0 < grasp_clearance <= 0.2:
            raise ValueError(f"grasp_clearance must be None or in (0, 0.2] metres, got {grasp_clearance}")
        self.grasp_clearance = grasp_clearance
        if not 1 <= max_episode_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"max_episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps}")
        super().__init__("none", obstacle_speed, seed, min(max_episode_steps, 300), render_mode, render_size,
                         terminate_on_success)
        self.max_episode_steps = max_episode_steps
        m = self.model
        self.kin = _DownKinematics(m)
        self._fingers = np.array([m.jnt_qposadr[m.joint(f"robot:panda0_finger_joint{i}").id] for i in (1, 2)])
        self._cube_q = int(m.jnt_qposadr[m.joint("cube_free").id])
        self._cube_body = m.body("cube").id
        low = np.append(self.low, -1.0).astype(np.float32)
        high = np.append(self.high, 1.0).astype(np.float32)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (31,), dtype=np.float64)
        self.kind = obstacle
        self.grip = -1.0
        self.cube_start = np.zeros(3)
        from radp_bench.envs.obstacle_bodies import ObstacleBodies

        self.obstacle_bodies = ObstacleBodies(m, self.data)
        self._obstacles: list[dict] = []
        self._pick_shadow: FrankaPickEnv | None = None
        # exact contact: the cube and the gripper (hand, fingers and pads) counted as the carried part; the rest of
        # the arm's collision geoms (group 3) as the arm
        gripper = {m.body(b).id for b in ("panda0_link7", "panda0_leftfinger", "panda0_rightfinger")}
        robot = set(range(m.body("panda0_link0").id, m.body("panda0_rightfinger").id + 1))
        col = [g for g in range(m.ngeom) if m.geom_group[g] == 3 and int(m.geom_bodyid[g]) in robot]
        self._near_geoms = np.array([m.geom("cube").id] + [g for g in col if int(m.geom_bodyid[g]) in gripper])
        self._arm_geoms = np.array([g for g in col if int(m.geom_bodyid[g]) not in gripper])
        self._gripper_geoms = self._near_geoms[1:]
        self._fromto = np.zeros(6)

    def _make_model(self):
        return franka_pick_model()

    @property
    def mujoco_env(self):
        """This environment (its ``model`` and ``data``), for the depth sensor."""
        return self

    # ------------------------------------------------------------------ obstacles
    def _expert_path(self, seed: int) -> np.ndarray:
        """The expert's obstacle-free cube positions (T, 3) m for this episode's cube and goal (a shadow copy)."""
        sh = self._shadow_env()
        obs, _ = sh.reset(seed=seed, options={"cube": self.cube_start[:2], "goal": self.goal})
        path = []
        for _ in range(MAX_EPISODE_STEPS):
            obs, _, term, trunc, _ = sh.step(franka_pick_expert(obs))
            path.append(obs[20:23].copy())
            if term or trunc:
                break
        return np.array(path)

    def _keeps_the_grasp_clear(self, center: np.ndarray, reach: float) -> bool:
        """Whether a sphere of radius ``reach`` at ``center`` (m) stays :attr:`grasp_clearance` from the hand and the
        fingers (open) with the hand top-down at the pre-grasp, half-way down and at the grasp (the shadow copy's
        model; the cube's own clearance is the draw's 6 cm)."""
        sh = self._shadow_env()
        grasp = self.cube_start + [0.0, 0.0, GRASP_HEIGHT]
        poses = [grasp + [0.0, 0.0, PRE_GRASP], grasp + [0.0, 0.0, PRE_GRASP / 2], grasp]
        sh._obstacles = [{"shape": "sphere", "center": np.asarray(center, float), "size": np.array([reach]),
                          "quat": np.array([1.0, 0.0, 0.0, 0.0]), "velocity": np.zeros(3), "start": 0,
                          "stop": math.inf}]
        saved = sh._steps
        sh._steps = 0
        try:
            sh._place()
            for p in poses:
                sh.data.qpos[sh.kin.qadr] = franka_ik_down(p)[0]
                sh.data.qpos[sh._fingers] = FINGER_OPEN
                self._mj.mj_kinematics(sh.model, sh.data)
                if sh._distance(sh._gripper_geoms) < self.grasp_clearance:
                    return False
            return True
        finally:
            sh._obstacles, sh._steps = [], saved
            sh._place()

    def _shadow_env(self) -> FrankaPickEnv:
        if self._pick_shadow is None:
            self._pick_shadow = FrankaPickEnv("none")
        return self._pick_shadow

    def _has_obstacles(self) -> bool:
        return bool(self._present())

    def _distance(self, geoms: np.ndarray) -> float:
        """Metres between ``geoms`` and the obstacles present (negative: penetration; 0.2 when farther; inf: none)."""
        present = self._present()
        if not present:
            return math.inf
        mj, best = self._mj, _NEAR
        for og in self._present_geoms():
            for g in geoms:
                best = min(best, mj.mj_geomDistance(self.model, self.data, int(g), og, _NEAR, self._fromto))
        return float(best)

    def arm_clearance(self, cutoff: float = 0.1) -> Clearance:
        """Exact clearance (MuJoCo's ``mj_geomDistance`` on the collision meshes) of the arm's links other than the
        gripper (which ``info["collision"]`` counts with the cube) from the obstacles present."""
        dist = self._distance(self._arm_geoms)
        return Clearance(max(dist, 0.0), dist < 0.0)

    # ------------------------------------------------------------------ state
    @property
    def cube(self) -> np.ndarray:
        """(3,) m: the cube's centre now."""
        return self.data.xpos[self._cube_body].copy()

    @property
    def opening(self) -> float:
        """m: the distance between the fingers (0 closed, 0.08 open)."""
        return float(self.data.qpos[self._fingers].sum())

    def _obs(self) -> np.ndarray:
        hand, cube = self.hand, self.cube
        return np.concatenate([self.q, self.cmd, hand, self.goal, cube, [self.opening, self.grip], cube - hand,
                               self.goal - cube])

    def _info(self) -> dict:
        cube = self.cube
        d_goal = float(np.linalg.norm(cube - self.goal))
        q = self.q
        info = {"success": d_goal <= GOAL_TOLERANCE, "goal_distance": d_goal, "steps": self._steps,
                "episode_seed": self.episode_seed, "lifted": bool(cube[2] > CUBE_HALF + 0.02),
                "limit_violation": bool(((q < self.low - 1e-3) | (q > self.high + 1e-3)).any())}
        dist = self._distance(self._near_geoms)
        info.update(collision=bool(dist < 0.0), clearance=float(dist))
        info.update(self._arm_info())
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options``: ``{"cube": (x, y) m, "goal": (3,) m}`` place them (each optional)."""
        options = self._check_options(options)
        gym.Env.reset(self, seed=seed)
        s = self._next_seed if seed is None else int(seed)
        self._next_seed = s + 1
        self.episode_seed = s
        rng = np.random.default_rng([s, _START_SALT])
        start = down_pose() + rng.uniform(-START_NOISE, START_NOISE, 7)
        start[0] = down_pose()[0] + rng.uniform(-START_BASE, START_BASE)
        start = np.clip(start, self.low + 0.01, self.high - 0.01)
        cube = (_point_option(options["cube"], "cube", (2,)) if "cube" in options
                else np.random.default_rng([s, _CUBE_SALT]).uniform(CUBE_LOW, CUBE_HIGH))
        self.cube_start = np.array([cube[0], cube[1], CUBE_HALF])
        if "goal" in options:
            self.goal = _point_option(options["goal"], "goal", (3,))
        else:
            grng = np.random.default_rng([s, _GOAL_SALT])
            for _ in range(1000):
                goal = grng.uniform(GOAL_LOW, GOAL_HIGH)
                aside = self.grasp_clearance is None or np.linalg.norm(goal[:2] - cube[:2]) >= GOAL_ASIDE
                if np.linalg.norm(goal - self.cube_start) >= MIN_LIFT and aside:
                    break
            self.goal = goal
        mj = self._mj
        mj.mj_resetData(self.model, self.data)
        self.data.qpos[self.kin.qadr] = start
        self.data.qpos[self._fingers] = FINGER_OPEN
        self.data.qpos[self._cube_q:self._cube_q + 7] = [*self.cube_start, 1.0, 0.0, 0.0, 0.0]
        self.cmd, self.grip = start.copy(), -1.0
        self.data.ctrl[:7] = start
        self.data.ctrl[7:9] = FINGER_OPEN
        mj.mj_forward(self.model, self.data)
        self._begin_episode()
        self.scene_draw = None
        self._set_spheres(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
        feasible = ({"clear": self._keeps_the_grasp_clear, "tries": _TRIES, "span": _SPAN}
                    if self.grasp_clearance is not None else {})  # None: the first draw, MetaWorld's defaults
        self._obstacles = draw_carry_obstacles(np.random.default_rng([s, _OBSTACLE_SALT]), self.kind,
                                               lambda: self._expert_path(s), self.cube_start, self.goal, self.dt,
                                               **feasible)
        self._place()
        mj.mj_forward(self.model, self.data)
        return self._obs(), self._info()

    def step(self, action):
        self._check_step()
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (8,):
            raise ValueError(f"action must be (8,): joint position targets (7,) in radians and a gripper command "
                             f"in [-1, 1], got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        self._command_arm(a[:7])
        self.grip = float(np.clip(a[7], -1.0, 1.0))
        self.data.ctrl[7:9] = FINGER_OPEN * (1.0 - self.grip) / 2.0
        self._mj.mj_step(self.model, self.data, nstep=SUBSTEPS)
        for o in self._obstacles:
            o["center"] = o["center"] + o["velocity"] * self.dt
        return self._finish_step(self._obs, self._placed_info)

    def _placed_info(self) -> dict:
        """``info`` after placing the obstacles present at the step just counted (appearing or vanishing)."""
        self._place()
        return self._info()

    def expert_rollout(self, seed: int, steps: int = 200):  # pragma: no cover - the base class's scene placement
        raise NotImplementedError("FrankaPick draws its obstacles on the expert's carrying path (_expert_path)")


#: m: the held cube in the hand's frame (``panda0_link7``; measured with the expert's grasp: 0.239-0.240 along its
#: axis) and the radius of the sphere that bounds it, guided as one more link sphere of the hand
HELD_CUBE = (np.array([0.0, 0.0, 0.24]), float(np.sqrt(3.0) * CUBE_HALF))


@register_task
class FrankaPickTask(Task):
    """The Panda's grasp-and-lift in joint space (:class:`FrankaPickEnv`) with its scripted expert
    (:func:`franka_pick_expert`) and the joint-space guide of :class:`~radp_bench.guides.JointSceneGuide`."""

    name = "franka-pick"
    obstacle_kinds = PICK_KINDS
    obs_parts = PICK_OBS_PARTS
    demo_env_kwargs = {"terminate_on_success": False}

    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.3, **kwargs) -> FrankaPickEnv:
        return FrankaPickEnv(self.check_obstacle(obstacle), obstacle_speed=obstacle_speed, **kwargs)

    def expert(self, obs: np.ndarray) -> np.ndarray:
        return np.stack([franka_pick_expert(o) for o in np.asarray(obs)])

    def carries(self, obs: np.ndarray) -> np.ndarray:
        """(B,) bool: the cube is carried: held in the closed gripper (the expert's test) or lifted off the floor
        (more than 1 cm). obs (B, 31)."""
        obs = np.asarray(obs, dtype=np.float64)
        return _holds(obs) | (obs[:, 22] > CUBE_HALF + 0.01)

    def joint_anchor(self, obs: np.ndarray) -> np.ndarray:
        """(B, 7) rad: the configuration whose collision cost the guide leaves free
        (:class:`~radp_bench.guides.GraspConfig`'s ``anchor``): the top-down grasp of the cube until it is carried
        (:meth:`carries`), then the hand holding it at the goal (:func:`franka_ik_down`, cached per point). obs
        (B, 31)."""
        obs = np.asarray(obs, dtype=np.float64)
        target = np.where(self.carries(obs)[:, None], obs[:, 17:20], obs[:, 20:23]) + [0.0, 0.0, GRASP_HEIGHT]
        return np.stack([franka_ik_down(np.round(t, 3))[0] for t in target])

    def in_grasp_zone(self, obs: np.ndarray, zone: float, height: float | None = None) -> np.ndarray:
        """(B,) bool: the hand (the end-effector site) within ``zone`` metres of the cube horizontally, and less than
        ``height`` metres above its centre (None: at any height), the cube not carried yet (:meth:`carries`; the
        guide leaves the grasp to the policy there, :class:`~radp_bench.guides.GraspConfig`). obs (B, 31)."""
        obs = np.asarray(obs, dtype=np.float64)
        return grasp_zone(obs[:, 14:17], obs[:, 20:23], zone, height) & ~self.carries(obs)

    def guide(self, spec, envs, level_weight):
        """The joint-space guide of ``spec.joint`` on the first 7 action values (the joint targets; the gripper
        command is left to the policy): the Panda's link spheres, plus :data:`HELD_CUBE` on the hand while the cube
        is carried (:meth:`carries`), kept clear of the obstacles: their points as the depth cameras see them with
        ``spec.perception`` (:data:`FRANKA_PICK_PERCEPTION`), else the environments' bounding spheres (an oracle)."""
        from radp_bench.envs.franka_reach import (
            FRANKA_SERVO_A,
            FRANKA_SERVO_B,
            franka_chain,
            franka_link_spheres,
            joint_ranges,
        )
        from radp_bench.guides import JointSceneGuide
        from radp_guide import ForwardKinematics

        perceive = None
        if spec.perception is not None:
            from radp_bench.perception import PerceivedScenes

            perceive = PerceivedScenes(spec.perception, envs)
        low, high = joint_ranges()
        return JointSceneGuide(spec, self, [env.scene() for env in envs],
                               ForwardKinematics(franka_chain(), link="panda0_link7"), franka_link_spheres(),
                               FRANKA_VMAX, CONTROL_DT, low, high, level_weight, servo=(FRANKA_SERVO_A, FRANKA_SERVO_B),
                               perceive=perceive, action_dim=8,
                               held={"panda0_link7": (HELD_CUBE[0][None], np.array([HELD_CUBE[1]]))})
