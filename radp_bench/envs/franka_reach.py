"""A Franka Emika Panda reaching in joint space, with unseen spheres on the arm's path: ``radp/FrankaReach-v0``.

The robot is the Panda of gymnasium-robotics (``kitchen_franka/franka_assets``: its kinematic chain, joint ranges,
position actuators with Franka's gains and torque limits, collision and visual meshes), standing at the world
origin on a floor. Gravity is compensated (``gravcomp`` on every body, as Franka's own controller does); the
simulator computes no contacts (the spheres are virtual and self-collision is not part of the task: the expert's
motions stay clear of it). MuJoCo steps at 2 ms; one control step is :data:`SUBSTEPS` = 10 of them
(:data:`CONTROL_DT` = 20 ms, 50 Hz).

- **Action** (7,): joint position targets in radians for ``robot:panda0_joint1..7``. The command is first limited
  to a change of at most ``FRANKA_VMAX * dt`` per step from the previous command (Franka's published joint
  velocity limits, :data:`FRANKA_VMAX`), then clipped to the joint ranges; the fingers are held closed.
- **Observation** (20,): ``[q (7) rad, command (7) rad, hand (3) m, goal (3) m]``: the measured joint positions,
  the last (limited) command, the end-effector site between the fingertips (``end_effector``), and the goal.
- **Goal**: uniform in the box :data:`GOAL_LOW` .. :data:`GOAL_HIGH` (metres, in front of the robot: 80 cm left
  to right, 40 cm deep, 40 cm high), at least :data:`MIN_GOAL_DISTANCE` from the hand's start, and reachable by
  the expert (its IK converges inside the joint ranges with 0.05 rad to spare, and its joint-space motion keeps
  every link frame 5 cm above the floor); redrawn otherwise. Goals to the left, right, near, far, high or low ask
  for different postures: the base rotates by up to about 1 rad, the elbow opens by up to about 1.5 rad.
- **Start**: the Panda's ready pose :data:`READY` turned about the base by a uniform angle in +-0.7 rad
  (:data:`START_BASE`), the other joints with uniform noise of +-0.05 rad, at rest: many reaches swing the arm
  sideways, sweeping the elbow and forearm through the space between start and goal.
- **Success**: the hand within 5 cm of the goal. Terminated on success (reward 1.0 then, 0.0 before), truncated
  at :data:`MAX_EPISODE_STEPS` (6 s). ``info["limit_violation"]``: a joint outside its range (by more than
  1e-3 rad) at this step.
- **Obstacles**: ``"none"``; ``"static"``, ``"moving"`` and ``"scene"`` draw 1-3 spheres (radius 4-10 cm) per
  episode from :mod:`radp_bench.envs.scenes`, placed on the hand's path or across the elbow, forearm, wrist and
  hand along the expert's obstacle-free motion (:data:`FRANKA_SCENES`): static, moving (crossing, oncoming,
  intruding), or either. A sphere is redrawn when it would touch the arm at the start or at the goal, come near
  the goal, or come near the fixed base; when a goal leaves no valid place for a sphere (a short reach, where the
  arm at the goal covers what it swept), the goal is redrawn (up to 20 times), so obstacle episodes favour longer
  reaches than obstacle-free ones with the same seed.

Seeding: ``reset(seed=s)`` gives the same start, goal and scene for the same ``s`` in any instance;
``reset(seed=s, options={"goal": g})`` puts the goal at ``g`` (metres) instead.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
from dataclasses import replace

import gymnasium as gym
import numpy as np

from radp_bench.envs.mujoco_shapes import BodyShapes, fitted_spheres
from radp_bench.envs.scenes import SceneConfig, SceneDraw, _capsule_distance, sample_scene
from radp_bench.envs.sphere_env import SphereEnv, draw_sphere
from radp_bench.guides import JointSceneGuide
from radp_bench.task import ArmGeometry, Task, register_task
from radp_guide.collision import Clearance

__all__ = ["FrankaReachEnv", "FrankaReachTask", "franka_model", "franka_chain_mjcf", "franka_chain", "joint_ranges",
           "franka_ik", "franka_expert",
           "franka_link_spheres", "fit_servo", "servo_data",
           "FRANKA_SERVO_A", "FRANKA_SERVO_B", "FRANKA_JOINTS", "FRANKA_VMAX", "READY", "CONTROL_DT", "SUBSTEPS",
           "MAX_EPISODE_STEPS", "GOAL_LOW", "GOAL_HIGH", "FRANKA_SCENES", "ARM_FRAMES", "OBSTACLE_KINDS"]

FRANKA_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
#: rad/s, Franka's published joint velocity limits (frankaemika.github.io/docs/control_parameters.html)
FRANKA_VMAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
#: the Panda's ready pose (rad)
READY = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
SUBSTEPS = 10
CONTROL_DT = 0.002 * SUBSTEPS
MAX_EPISODE_STEPS = 300
GOAL_LOW = np.array([0.30, -0.40, 0.20])
GOAL_HIGH = np.array([0.70, 0.40, 0.60])
MIN_GOAL_DISTANCE = 0.25
GOAL_TOLERANCE = 0.05
START_NOISE = 0.05
START_BASE = 0.7
#: the expert's joint speed: this fraction of FRANKA_VMAX, and its approach gain (1/s)
EXPERT_SPEED = 0.3
EXPERT_GAIN = 4.0
#: frames whose consecutive pairs are the arm's capsules (base, upper arm, elbow, forearm, wrist, hand) for scene
#: placement; ``"ee"`` is the end-effector site
ARM_FRAMES = ("panda0_link0", "panda0_link1", "panda0_link3", "panda0_link4", "panda0_link5", "panda0_link7", "ee")
OBSTACLE_KINDS = ("none", "static", "moving", "scene")
_BASE = SceneConfig(n_min=1, n_max=3, radius_range=(0.04, 0.10), placements=("path", "sweep", "sweep"),
                    speed_range=(0.1, 0.4), episode_steps=MAX_EPISODE_STEPS, exact_rest_check=True,
                    sweep_window=(0.25, 0.75), sweep_segments=(2, 4))
#: the obstacle kinds' scene distributions
FRANKA_SCENES = {"static": replace(_BASE, motions=("static",)),
                 "moving": replace(_BASE, motions=("crossing", "oncoming", "intruding")),
                 "scene": _BASE}
_GOAL_SALT, _START_SALT, _SCENE_SALT = 7177, 3301, 104729
_SHADOW_STEPS = 200
_GOAL_ATTEMPTS = 20
#: m: the capsules of the scene sampler's quick checks (the link tubes' radius; a frame-origin polyline runs off the
#: links' axes at the joints, where :meth:`FrankaReachEnv.arm_radii` is wider); the exact checks use the meshes
_PLACEMENT_RADII = (0.06, 0.06, 0.06, 0.06, 0.06, 0.08)
_BASE_CLEARANCE = 0.05  # m: spheres keep this far from the fixed base column (link0 -> link1) at every step

_XML = """<mujoco model="panda">
  <include file="franka_assets/assets.xml"/>
  <include file="franka_assets/actuator.xml"/>
  <worldbody>
    <light pos="0.5 -1 2" dir="-0.3 0.5 -1" diffuse=".8 .8 .8"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba=".35 .4 .45 1" contype="0" conaffinity="0"/>
    <include file="franka_assets/chain.xml"/>
  </worldbody>
</mujoco>"""


def _assets_dir() -> str:
    try:
        import gymnasium_robotics
    except ImportError as e:  # pragma: no cover - a dependency of the project
        raise ImportError("the Franka Panda model comes from gymnasium-robotics: pip install gymnasium-robotics") from e
    return os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets", "kitchen_franka")


def _spec():
    import mujoco

    with contextlib.chdir(_assets_dir()):  # the includes resolve from the assets folder
        return mujoco.MjSpec.from_string(_XML)


def franka_model():
    """A fresh ``mujoco.MjModel`` of the Panda (gravity compensated, contacts off; see the module docstring)."""
    import mujoco

    spec = _spec()
    for b in spec.bodies:
        b.gravcomp = 1.0
    with contextlib.chdir(_assets_dir()):
        m = spec.compile()
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    return m


@functools.lru_cache(maxsize=1)
def franka_chain_mjcf() -> str:
    """The Panda as MJCF text that pytorch-kinematics can parse: the same bodies, joints and frames, every mesh
    geom replaced by a small sphere of the same mass (pytorch-kinematics cannot load the mesh files)."""
    import mujoco

    spec = _spec()
    for g in list(spec.geoms):
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:
            g.type, g.size, g.meshname = mujoco.mjtGeom.mjGEOM_SPHERE, [0.01, 0.0, 0.0], ""
    for mesh in list(spec.meshes):
        mesh.delete()
    spec.compile()
    return spec.to_xml()


@functools.lru_cache(maxsize=4)
def _chain(dtype):
    import pytorch_kinematics as pk

    return pk.build_serial_chain_from_mjcf(franka_chain_mjcf(), "panda0_link7").to(dtype=dtype)


def franka_chain(dtype=None):
    """The Panda as a ``pytorch_kinematics.SerialChain`` (joints ``robot:panda0_joint1..7``, ending at
    ``panda0_link7``; cached per dtype, float32 by default)."""
    import torch

    return _chain(dtype or torch.float32)


def joint_ranges() -> tuple[np.ndarray, np.ndarray]:
    """(low (7,), high (7,)) radians: the Panda's joint ranges in the model."""
    k = _kin()
    return k.low.copy(), k.high.copy()


class _Kinematics:
    """IK and frame positions on a private MjData (no physics)."""

    def __init__(self, model):
        import mujoco

        self.mj, self.m, self.d = mujoco, model, mujoco.MjData(model)
        self.site = model.site("end_effector").id
        self.dofs = np.array([model.jnt_dofadr[model.joint(j).id] for j in FRANKA_JOINTS])
        self.qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in FRANKA_JOINTS])
        self.low = model.jnt_range[[model.joint(j).id for j in FRANKA_JOINTS], 0].copy()
        self.high = model.jnt_range[[model.joint(j).id for j in FRANKA_JOINTS], 1].copy()
        self.frame_ids = [model.body(f).id for f in ARM_FRAMES[:-1]]

    def set(self, q):
        self.d.qpos[:] = 0.0
        self.d.qpos[self.qadr] = q
        self.mj.mj_kinematics(self.m, self.d)

    def frames(self, q) -> np.ndarray:
        """(F, 3) metres: the origins of :data:`ARM_FRAMES` at ``q`` (the last: the end-effector site)."""
        self.set(q)
        return self.frames_of(self.d)

    def frames_of(self, data) -> np.ndarray:
        """(F, 3) metres: the origins of :data:`ARM_FRAMES` in ``data``'s current pose."""
        return np.concatenate([data.xpos[self.frame_ids], data.site_xpos[self.site][None]])

    def ik(self, goal, q_init=READY, iters: int = 300, damping: float = 0.05, posture: float = 0.2):
        """Damped least squares on the site's positional Jacobian with a pull towards ``q_init`` in the null
        space; joints kept 0.05 rad inside their ranges. Returns (q (7,), position error in metres)."""
        q = np.asarray(q_init, np.float64).copy()
        jp = np.zeros((3, self.m.nv))
        lo, hi = self.low + 0.05, self.high - 0.05
        for _ in range(iters):
            self.set(q)
            self.mj.mj_comPos(self.m, self.d)
            err = goal - self.d.site_xpos[self.site]
            if np.linalg.norm(err) < 1e-4:
                break
            self.mj.mj_jacSite(self.m, self.d, jp, None, self.site)
            J = jp[:, self.dofs]
            JJt = J @ J.T + damping**2 * np.eye(3)
            pinv = J.T @ np.linalg.inv(JJt)
            dq = pinv @ err + (np.eye(7) - pinv @ J) @ (posture * (q_init - q))
            step = np.abs(dq).max()
            q = np.clip(q + dq * min(1.0, 0.2 / max(step, 1e-12)), lo, hi)
        self.set(q)
        return q, float(np.linalg.norm(goal - self.d.site_xpos[self.site]))


@functools.lru_cache(maxsize=1)
def _kin() -> _Kinematics:
    return _Kinematics(franka_model())


@functools.lru_cache(maxsize=65536)
def _ik_cached(goal_key: bytes) -> tuple[np.ndarray, float]:
    q, err = _kin().ik(np.frombuffer(goal_key, dtype=np.float64))
    q.setflags(write=False)
    return q, err


def franka_ik(goal) -> tuple[np.ndarray, float]:
    """The expert's IK: joint positions (7,) rad putting the hand at ``goal`` (3,) m, from :data:`READY`, and the
    remaining position error (m). Deterministic and cached per goal."""
    g = np.ascontiguousarray(np.asarray(goal, dtype=np.float64).reshape(3))
    return _ik_cached(g.tobytes())


def franka_expert(obs: np.ndarray) -> np.ndarray:
    """obs (20,) -> the expert's joint command (7,) rad: from the last command straight towards the goal's IK
    solution in joint space, all joints in step, at most ``EXPERT_SPEED * FRANKA_VMAX`` and with an
    exponential approach (gain :data:`EXPERT_GAIN` per second) at the end."""
    o = np.asarray(obs, np.float64)
    cmd, goal = o[7:14], o[17:20]
    q_goal, _ = franka_ik(goal)
    delta = q_goal - cmd
    cap = EXPERT_SPEED * FRANKA_VMAX * CONTROL_DT / np.maximum(np.abs(delta), 1e-12)
    return cmd + delta * min(EXPERT_GAIN * CONTROL_DT, float(cap.min()), 1.0)


@functools.lru_cache(maxsize=1)
def franka_link_spheres() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Spheres enclosing the Panda's collision geoms, per chain frame: ``{frame: (centres (n, 3) m in the frame's
    coordinates, radii (n,) m)}`` for ``panda0_link1 .. panda0_link7`` (the hand and the closed fingers ride on
    link7). From :func:`~radp_bench.envs.mujoco_shapes.fitted_spheres` of each collision mesh's convex hull and
    the fingers' primitives (every surface point lies inside some sphere; ``tests/test_franka.py`` checks it)."""
    m = franka_model()
    kin = _Kinematics(m)
    kin.set(READY)
    d = kin.d
    shapes = BodyShapes(m, "panda0_link1", collision_only=True)
    chain_frames = [f"panda0_link{i}" for i in range(1, 8)]
    frame_of = {}
    for b in range(m.nbody):
        p = b
        while m.body(p).name not in chain_frames and p != 0:
            p = int(m.body_parentid[p])
        frame_of[b] = m.body(p).name
    out: dict[str, list] = {f: [[], []] for f in chain_frames}
    for g, shape in zip(shapes.geom_ids, shapes.shapes.shapes, strict=True):
        c, r = fitted_spheres(shape)
        world = c @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        f = frame_of[int(m.geom_bodyid[g])]
        fid = m.body(f).id
        local = (world - d.xpos[fid]) @ d.xmat[fid].reshape(3, 3)
        out[f][0].append(local)
        out[f][1].append(r)
    return {f: (np.concatenate(v[0]), np.concatenate(v[1])) for f, v in out.items() if v[0]}


def servo_data(seeds=range(8), steps: int = 150, noise: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Joint trajectories of the Panda following commands: the expert's motion from obstacle-free resets, on odd
    seeds with Gaussian noise of ``noise`` rad per joint added to every command (swerves the expert never makes).

    Returns:
        q (T, 7) measured joint positions and c (T, 7) the commands applied at each step (after the env's
        velocity and range limits), NaN rows separating episodes: ``q[t + 1]`` is where command ``c[t]`` took the
        arm from ``q[t]``."""
    env = FrankaReachEnv("none")
    Q, C = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        rng = np.random.default_rng(int(seed))
        for _ in range(steps):
            a = franka_expert(obs) + (rng.normal(0.0, noise, 7) if int(seed) % 2 else 0.0)
            Q.append(obs[:7].copy())
            obs, _, term, trunc, _ = env.step(a)
            C.append(obs[7:14].copy())
            if term or trunc:
                break
        Q.append(obs[:7].copy())
        C.append(np.full(7, np.nan))
        Q.append(np.full(7, np.nan))
        C.append(np.full(7, np.nan))
    return np.array(Q), np.array(C)


#: the Panda's position servo per joint as :class:`~radp_guide.motion.ServoModel` coefficients (a, b), from
#: ``python -c "from radp_bench.envs.franka_reach import fit_servo; print(fit_servo())"`` (the fit is rerun and
#: compared in ``tests/test_franka.py``); the arm trails a steady command by (1 - b) / a = 4.6-6.8 steps
FRANKA_SERVO_A = np.array([0.116, 0.053, 0.105, 0.110, 0.187, 0.180, 0.214])
FRANKA_SERVO_B = np.array([0.261, 0.640, 0.322, 0.308, 0.127, 0.177, 0.011])


def fit_servo(seeds=range(8)) -> tuple[np.ndarray, np.ndarray]:
    """Least squares of ``q_{t+1} - q_t = a (c_t - q_t) + b (q_t - q_{t-1})`` per joint on :func:`servo_data`:
    returns ``(a (7,), b (7,))``, dimensionless."""
    q, c = servo_data(seeds)
    prev, now, nxt = q[:-2], q[1:-1], q[2:]
    ok = np.isfinite(prev).all(1) & np.isfinite(now).all(1) & np.isfinite(nxt).all(1) & np.isfinite(c[1:-1]).all(1)
    a, b = np.zeros(7), np.zeros(7)
    for j in range(7):
        X = np.stack([c[1:-1][ok, j] - now[ok, j], now[ok, j] - prev[ok, j]], axis=1)
        a[j], b[j] = np.linalg.lstsq(X, nxt[ok, j] - now[ok, j], rcond=None)[0]
    return a, b


def _goal_option(goal) -> np.ndarray:
    g = np.asarray(goal, dtype=np.float64)
    if g.shape != (3,) or not np.isfinite(g).all():
        raise ValueError(f"options['goal'] must be a finite (3,) position in metres, got shape {g.shape}: {g}")
    if np.linalg.norm(g[:2]) > 0.9 or not 0.0 < g[2] < 1.2:
        raise ValueError(f"options['goal'] = {g.tolist()} m is outside the Panda's reach (within 0.9 m of the base "
                         "axis, 0 < z < 1.2 m; millimetres?)")
    return g.copy()


class FrankaReachEnv(SphereEnv):
    """The joint-space reach task of the module docstring.

    Args:
        obstacle: one of :data:`OBSTACLE_KINDS`; obstacle_speed: unused (the scene distributions set speeds;
            kept for the task interface); seed: the first ``reset``'s seed when called without one;
        max_episode_steps: <= :data:`MAX_EPISODE_STEPS`; render_mode: None or ``"rgb_array"``;
        render_size: (height, width); terminate_on_success: end the episode at the goal (demonstrations: False,
        the expert reaches and holds); scene: override the obstacle kind's :class:`SceneConfig`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}
    _OPTIONS = ("goal", "scene")
    _CAMERA = ((0.35, 0.0, 0.4), 1.9, 135.0, -20.0)  # render's look-at point (m), distance (m), azimuth, elevation

    def __init__(self, obstacle: str = "none", obstacle_speed: float = 0.3, seed: int | None = None,
                 max_episode_steps: int = MAX_EPISODE_STEPS, render_mode: str | None = None,
                 render_size: tuple[int, int] = (480, 480), terminate_on_success: bool = True,
                 scene: SceneConfig | None = None):
        import mujoco

        if obstacle not in OBSTACLE_KINDS:
            raise ValueError(f"obstacle must be one of {OBSTACLE_KINDS}, got {obstacle!r}")
        if scene is not None and not isinstance(scene, SceneConfig):
            raise ValueError(f"scene must be a SceneConfig, got {type(scene).__name__}")
        if not (math.isfinite(obstacle_speed) and obstacle_speed >= 0):
            raise ValueError(f"obstacle_speed must be a finite speed >= 0 in m/s, got {obstacle_speed}")
        if not 1 <= max_episode_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"max_episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self._mj = mujoco
        self.kind, self.max_episode_steps = obstacle, max_episode_steps
        self.obstacle_speed = float(obstacle_speed)
        self.render_mode, self.render_size = render_mode, render_size
        self.terminate_on_success = bool(terminate_on_success)
        self.scene_config = scene or FRANKA_SCENES.get(obstacle)
        self.model = self._make_model()
        self.data = mujoco.MjData(self.model)
        self.kin = _Kinematics(self.model)
        self.low, self.high = self.kin.low, self.kin.high
        self.dt = CONTROL_DT
        self.action_space = gym.spaces.Box(self.low.astype(np.float32), self.high.astype(np.float32),
                                           dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (20,), dtype=np.float64)
        self._site = self.model.site("end_effector").id
        self._arm_shapes: BodyShapes | None = None
        self._shadow: FrankaReachEnv | None = None
        self._renderer = None
        self._next_seed = 0 if seed is None else int(seed)
        self.cmd = READY.copy()
        self.goal = np.zeros(3)
        self.episode_seed: int | None = None
        self.scene_draw: SceneDraw | None = None
        self._init_spheres()
        self._arm_radii = None

    def _make_model(self):
        """The MuJoCo model this environment simulates (:func:`franka_model`; a subclass adds its objects)."""
        return franka_model()

    # ------------------------------------------------------------------ state
    @property
    def max_speed(self) -> float:
        """The hand's speed scale for guides (m/s): Franka's Cartesian translation limit, 1.7 m/s."""
        return 1.7

    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.kin.qadr].copy()

    @property
    def hand(self) -> np.ndarray:
        return self.data.site_xpos[self._site].copy()

    def frames(self) -> np.ndarray:
        """(F, 3) m: the origins of :data:`ARM_FRAMES` now."""
        return self.kin.frames_of(self.data)

    @property
    def arm_shapes(self) -> BodyShapes:
        """Every collision geom of the Panda (base to fingers), for exact clearance checks (built once)."""
        if self._arm_shapes is None:
            self._arm_shapes = BodyShapes(self.model, "panda0_link0", collision_only=True)
        return self._arm_shapes

    def arm_radii(self) -> tuple[float, ...]:
        """Capsule radii (F-1,) m between consecutive :data:`ARM_FRAMES`, fitted to the collision meshes at the ready
        pose: each hull vertex is assigned to its nearest capsule axis, and each radius reaches its farthest vertex
        (coarse: the scene sampler's quick checks use them; exact checks use the meshes)."""
        if self._arm_radii is None:
            kin = self.kin
            pts = kin.frames(READY)
            radii = np.full(len(pts) - 1, 0.02)
            for g, shape in zip(self.arm_shapes.geom_ids, self.arm_shapes.shapes.shapes, strict=True):
                if shape.kind != "convex":
                    continue  # the fingers' small primitives lie inside the hand's capsule radius
                v = np.asarray(shape.params[0]) @ kin.d.geom_xmat[g].reshape(3, 3).T + kin.d.geom_xpos[g]
                dist = _capsule_distance(v, pts[:-1], pts[1:])  # (V, S)
                near = np.argmin(dist, axis=1)
                for k in np.unique(near):
                    radii[k] = max(radii[k], float(dist[near == k, k].max()))
            self._arm_radii = tuple(float(r) for r in radii)
        return self._arm_radii

    def arm(self) -> ArmGeometry:
        return ArmGeometry(self.frames(), self.arm_radii())

    def arm_clearance(self, cutoff: float = 0.1) -> Clearance:
        """Exact clearance between every collision mesh of the Panda (base, links, hand, fingers) and the spheres
        now (python-fcl on the meshes' convex hulls)."""
        return self.arm_shapes.clearance(self.data, self._centers, self._radii, cutoff)

    # ------------------------------------------------------------------ gym API
    def _obs(self) -> np.ndarray:
        return np.concatenate([self.q, self.cmd, self.hand, self.goal])

    def _info(self) -> dict:
        hand = self.hand
        d_goal = float(np.linalg.norm(hand - self.goal))
        q = self.q
        info = {"success": d_goal <= GOAL_TOLERANCE, "goal_distance": d_goal, "steps": self._steps,
                "episode_seed": self.episode_seed,
                "limit_violation": bool(((q < self.low - 1e-3) | (q > self.high + 1e-3)).any())}
        info.update(self._sphere_info(hand))
        info.update(self._arm_info())
        return info

    def _draw_goal(self, seed: int, start: np.ndarray, attempt: int = 0) -> np.ndarray:
        rng = np.random.default_rng([seed, _GOAL_SALT] if attempt == 0 else [seed, _GOAL_SALT, attempt])
        hand0 = self.kin.frames(start)[-1]
        for _ in range(1000):
            goal = rng.uniform(GOAL_LOW, GOAL_HIGH)
            if np.linalg.norm(goal - hand0) < MIN_GOAL_DISTANCE:
                continue
            q_goal, err = franka_ik(goal)
            if err > 2e-3:
                continue
            if all((self.kin.frames(start + (q_goal - start) * t)[1:, 2] > 0.05).all()
                   for t in np.linspace(0, 1, 9)):
                return goal
        raise RuntimeError(f"no reachable goal for seed {seed} in 1000 draws")  # pragma: no cover

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``options``: ``{"goal": (3,) m}`` puts the goal there, ``{"scene": SphereScene(...)}``
        replaces the obstacles by your own."""
        options = self._check_options(options)
        super().reset(seed=seed)
        s = self._next_seed if seed is None else int(seed)
        self._next_seed = s + 1
        self.episode_seed = s
        rng = np.random.default_rng([s, _START_SALT])
        start = READY + rng.uniform(-START_NOISE, START_NOISE, 7)
        start[0] = rng.uniform(-START_BASE, START_BASE)
        self._mj.mj_resetData(self.model, self.data)
        self.data.qpos[self.kin.qadr] = start
        self.cmd = start.copy()
        self.data.ctrl[:] = 0.0
        self.data.ctrl[:7] = start
        self._mj.mj_forward(self.model, self.data)
        self._begin_episode()
        self.scene_draw = None
        self._set_spheres(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
        for attempt in range(_GOAL_ATTEMPTS):
            self.goal_draws = attempt + 1  # goals drawn for this episode (> 1: redrawn for the scene)
            if options and "goal" in options:
                self.goal = _goal_option(options["goal"])
            else:
                self.goal = self._draw_goal(s, start, attempt)
            if self.kind == "none":
                break
            try:  # a goal whose motion leaves no valid place for a sphere (a short reach) is redrawn
                self._place_scene(s)
                break
            except RuntimeError:
                continue
        else:  # pragma: no cover - not reached for seeds 0 .. 20,000
            raise RuntimeError(f"seed {s}: no goal with a valid scene in {_GOAL_ATTEMPTS} draws")
        if "scene" in options:
            self.set_scene(options["scene"])
        return self._obs(), self._info()

    def expert_rollout(self, seed: int, steps: int = _SHADOW_STEPS) -> tuple[np.ndarray, np.ndarray]:
        """The expert's obstacle-free motion for ``seed`` and this env's goal in a shadow copy: hand positions
        (T, 3) m and :data:`ARM_FRAMES` origins (T, F, 3) m, step 0 first (this env is not touched)."""
        if self._shadow is None:
            self._shadow = FrankaReachEnv("none", terminate_on_success=False)
        sh = self._shadow
        o, _ = sh.reset(seed=seed, options={"goal": self.goal})
        frames = [sh.frames()]
        for _ in range(steps):
            o, *_ = sh.step(franka_expert(o))
            frames.append(sh.frames())
        frames = np.stack(frames)
        return frames[:, -1].copy(), frames

    def _place_scene(self, seed: int) -> None:
        hand, frames = self.expert_rollout(seed)
        data, shadow = self.data, self._shadow

        def start_gap(center, radius):
            c = self.arm_shapes.clearance(data, center[None], [radius], cutoff=1.0)
            return -1.0 if c.collision or c.error else c.distance

        def goal_gap(center, radius):  # the shadow holds at the goal after the expert's rollout
            shadow._set_spheres(center[None], [radius], np.zeros((1, 3)))
            c = shadow.arm_clearance(cutoff=1.0)
            return -1.0 if c.collision or c.error else c.distance

        base = frames[0, :2]  # the fixed base column, link0 -> link1
        base_r = self.arm_radii()[0]

        def keep_out(positions, radius):
            return bool((_capsule_distance(positions, base[:1], base[1:]) - base_r - radius < _BASE_CLEARANCE).any())

        draw = sample_scene(np.random.default_rng([seed, _SCENE_SALT]), hand, frames, _PLACEMENT_RADII, self.goal,
                            self.dt, self.scene_config, start_gap, goal_gap, keep_out=keep_out)
        self.scene_draw = draw
        self._set_spheres(draw.centers, draw.radii, draw.velocities, draw.stop_steps)

    def step(self, action):
        self._check_step()
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,):
            raise ValueError(f"action must be (7,) joint position targets in radians, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        self._command_arm(a)
        self._mj.mj_step(self.model, self.data, nstep=SUBSTEPS)
        return self._finish_step(self._obs, self._info)

    def _command_arm(self, targets: np.ndarray) -> None:
        """The joint targets (7,) rad, limited to Franka's joint speeds from the last command, then to the ranges."""
        step = FRANKA_VMAX * self.dt
        self.cmd = np.clip(np.clip(targets, self.cmd - step, self.cmd + step), self.low, self.high)
        self.data.ctrl[:7] = self.cmd

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        mj = self._mj
        if self._renderer is None:
            self._renderer = mj.Renderer(self.model, *self.render_size)
            self._camera = mj.MjvCamera()
            self._camera.lookat[:], (d, az, el) = self._CAMERA[0], self._CAMERA[1:]
            self._camera.distance, self._camera.azimuth, self._camera.elevation = d, az, el
        r = self._renderer
        r.update_scene(self.data, camera=self._camera)
        for c, rad in zip(self._centers, self._radii, strict=True):
            draw_sphere(r.scene, c, rad, (0.9, 0.3, 0.2, 0.7))
        draw_sphere(r.scene, self.goal, 0.02, (0.1, 0.8, 0.2, 0.8))  # the goal
        return r.render().copy()


@register_task
class FrankaReachTask(Task):
    """The Panda reaching in joint space (:class:`FrankaReachEnv`) with the joint-space expert
    (:func:`franka_expert`)."""

    name = "franka-reach"
    obstacle_kinds = OBSTACLE_KINDS
    obs_parts = {"q": slice(0, 7), "command": slice(7, 14), "ee": slice(14, 17), "goal": slice(17, 20)}
    demo_env_kwargs = {"terminate_on_success": False}

    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.3, **kwargs) -> FrankaReachEnv:
        return FrankaReachEnv(self.check_obstacle(obstacle), obstacle_speed=obstacle_speed, **kwargs)

    def expert(self, obs: np.ndarray) -> np.ndarray:
        return np.stack([franka_expert(o) for o in np.asarray(obs)])

    def guide(self, spec, envs, level_weight):
        """The joint-space guide of ``spec.joint`` on ``envs`` (:meth:`joint_guide` of their scenes)."""
        if spec.perception is not None:
            raise ValueError("GuideSpec.perception: franka-reach's spheres are not in its MuJoCo model and it has "
                             "no cameras; its guide reads the scene (perception=None). franka-pick perceives its "
                             "obstacles")
        return self.joint_guide(spec, [env.scene() for env in envs], level_weight)

    def joint_guide(self, spec, scenes, level_weight=None) -> JointSceneGuide:
        """The :class:`~radp_bench.guides.JointSceneGuide` of ``spec.joint`` for B scenes: the Panda's
        pytorch-kinematics chain, the spheres fitted to its collision meshes, its speed limits, joint ranges and
        servo model."""
        from radp_guide import ForwardKinematics

        low, high = joint_ranges()
        return JointSceneGuide(spec, self, scenes, ForwardKinematics(franka_chain(), link="panda0_link7"),
                               franka_link_spheres(), FRANKA_VMAX, CONTROL_DT, low, high, level_weight,
                               servo=(FRANKA_SERVO_A, FRANKA_SERVO_B))
