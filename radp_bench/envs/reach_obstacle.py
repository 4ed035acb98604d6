"""MetaWorld ``reach-v3`` with an unseen spherical obstacle, as a gymnasium environment.

- **Action** (3,): the absolute target position of the end-effector (MetaWorld's ``tcp_center``) in metres, in
  the world frame. It is converted exactly to MetaWorld's delta action: the mocap target moves by
  ``clip((target + offset - mocap) / action_scale, -1, 1) * action_scale`` per step, where ``offset`` is the
  current mocap-to-tcp offset (the hand's orientation is fixed), so the end-effector moves at most
  ``action_scale / dt = 0.8`` m/s along each axis (:attr:`ReachObstacleEnv.max_speed`).
- **Observation** (6,): ``[tcp xyz, goal xyz]`` in metres. The obstacle is NOT observed; guides read it from
  :meth:`ReachObstacleEnv.scene` (the task interface's typed scene), ``info["obstacle"]`` or
  :meth:`ReachObstacleEnv.obstacle_state`.
- **Obstacle** ``"none" | "static" | "dynamic"``: a sphere (default radius 0.05 m) centred on the scripted
  expert's nominal path from the start to the goal (at 35-65 % of its arc length, up to 2 cm lateral jitter),
  so the demonstrated motion runs straight into it. A dynamic obstacle moves at ``obstacle_speed`` m/s on a
  straight line perpendicular to the path, timed to pass through the crossing point exactly when the
  expert's end-effector would: it intercepts an arm that ignores it. An ``"oncoming"`` obstacle moves head-on
  along the path, against the arm's direction of motion (a hand reaching into the workspace towards the
  robot), timed the same way: waiting does not help, the arm has to get out of its way. It does not collide
  physically; it is drawn in renders. These three are the single-sphere presets the first results were measured
  on. ``"scene"`` draws 1-4 spheres per episode from the scene distribution of :mod:`radp_bench.envs.scenes`
  (on the path, near the goal, across the arm's links; static, crossing, oncoming or intruding).
- **Second versions** (``"static-v2"``, ``"dynamic-v2"``, ``"oncoming-v2"``, ``"scene-v2"``, ``"moving-v2"``):
  the same draws without those that no motion of the tcp can make strictly successful (zero collision steps of
  the whole arm). A preset's sphere is redrawn from the same stream until it is :data:`PRESET_START_CLEARANCE`
  clear of the arm and the tcp at the reset (a clear first draw is kept, so most seeds are unchanged); a scene's
  sphere is redrawn when it comes within :data:`SHOULDER_CLEARANCE` of the shoulder column
  (:data:`SHOULDER_BODIES`, as it stands at the reset) at any step of the episode, as the Franka's scenes keep
  clear of its fixed base. The first versions stay, so every earlier table can be rerun.
- **Episode**: terminated on success (tcp within 0.05 m of the goal, MetaWorld's criterion; reward 1.0 on that
  step, 0.0 before), truncated at ``max_episode_steps`` (:data:`MAX_EPISODE_STEPS` = 500, MetaWorld's
  ``max_path_length``). ``step()`` before the first ``reset()`` or after the episode ended raises gymnasium's
  ``ResetNeeded`` (never a transition of a stale or unplaced scene, never a second reward). With
  ``terminate_on_success=False`` (the demonstrations: the expert reaches, then holds) success does not end the
  episode and the reward is 1.0 on every step the tcp is within the goal tolerance.

Seeding: ``reset(seed=s)`` gives the same goal and obstacle for the same ``s`` in any instance (MetaWorld's
own ``reset(seed=...)`` ignores the seed; we seed its goal sampler with ``env.seed(s)``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from radp_bench.envs.mujoco_shapes import BodyShapes, enclosing_spheres, fitted_spheres
from radp_bench.envs.obstacle_bodies import ObstacleBodies, with_obstacle_slots
from radp_bench.envs.scenes import SceneConfig, SceneDraw, sample_scene
from radp_bench.envs.sphere_env import SphereEnv
from radp_bench.task import ArmGeometry, ArmLinearization, SphereScene, Task, register_task
from radp_guide.arm import motion_dof_gains
from radp_guide.collision import Clearance
from radp_guide.kinematics import SAWYER_FRAMES, SAWYER_SEGMENTS

__all__ = ["ReachObstacleEnv", "ReachTask", "ObstacleState", "OBSTACLE_KINDS", "MAX_EPISODE_STEPS", "expert_path",
           "expert_target"]

#: the single-sphere presets (as first measured: their sphere may touch the arm at the reset)
PRESET_KINDS = ("static", "dynamic", "oncoming")
#: the suffix of the second version of a preset or scene kind: the same draw, with the draws no motion of the tcp
#: can make strictly successful removed (see the module docstring)
V2 = "-v2"
OBSTACLE_KINDS = ("none", *PRESET_KINDS, "scene", "moving", *(k + V2 for k in (*PRESET_KINDS, "scene", "moving")))
_MOVING = SceneConfig(motions=("crossing", "oncoming", "intruding"))
#: the scene kinds and their distributions: ``"moving"`` is ``"scene"`` with moving spheres only (the real-time
#: experiments: crossing, oncoming and intruding spheres); the ``-v2`` kinds draw the same and also keep every
#: sphere :data:`SHOULDER_CLEARANCE` from the shoulder column at every step
SCENE_KINDS = {"scene": SceneConfig(), "moving": _MOVING, "scene" + V2: SceneConfig(), "moving" + V2: _MOVING}
#: the shoulder column: the Sawyer's bodies above the upper arm, which the tcp moves at most ~0.5x its own motion
#: (the largest singular value of d point / d tcp over the starts: right_l0 0.18, head 0.14, screen 0.13,
#: right_l1_2 0.23, right_l1 0.54; the upper arm right_l2 and below 0.9-1.1)
SHOULDER_BODIES = ("right_l0", "head", "screen", "right_l1", "right_l1_2")
#: m: a ``-v2`` scene's spheres keep this far from the shoulder column (its fitted spheres at the start pose) at
#: every step of the episode (the Franka's scenes keep 5 cm from its fixed base the same way)
SHOULDER_CLEARANCE = 0.05
#: m: a ``-v2`` preset's sphere is redrawn until it is this far from the whole arm and the tcp at the reset: one
#: step of the tcp's top speed (0.01 m per step along an axis), so the first command alone cannot close the gap
PRESET_START_CLEARANCE = 0.01
#: redraws of a ``-v2`` preset's sphere before giving up (``RuntimeError``)
_PRESET_TRIES = 200
#: MetaWorld's ``max_path_length``: the longest episode (control steps)
MAX_EPISODE_STEPS = 500
#: the scripted expert's proportional gain (metaworld.policies.SawyerReachV3Policy)
_EXPERT_GAIN = 5.0
#: obstacle placement draws from ``default_rng([episode seed, _OBSTACLE_SALT])``: a stream apart from MetaWorld's
_OBSTACLE_SALT = 7919
#: scenes (``obstacle="scene"``) draw from ``default_rng([episode seed, _SCENE_SALT])``
_SCENE_SALT = 104729
#: steps of the shadow expert rollout that a scene is placed on (the expert reaches in 40-80 steps, then holds)
_SHADOW_STEPS = 120
_ARM_RADII = tuple(s[2] for s in SAWYER_SEGMENTS)
#: the root body of the arm whose geoms the strict collision check covers (the whole subtree: links to fingers)
ARM_ROOT = "right_l0"
#: the arm's spheres in their geoms' frames, per kind and model (the fit is deterministic and the same for every
#: instance: fitting them, ~1 s, once per process instead of once per environment)
_LOCAL_ARM_SPHERES: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
_ARM_SHAPES: dict[tuple, BodyShapes] = {}  # the arm's fcl shapes per model (posed from each env's data per query)
_SHADOW: list = []  # the process's shadow env for expert rollouts (reset to a seed at every use)


def _arm_shapes(model) -> BodyShapes:
    """The arm's :class:`BodyShapes` of a Sawyer model, built once per process (queries pass each env's data)."""
    key = (model.ngeom, model.nmeshvert, model.nbody)
    if key not in _ARM_SHAPES:
        _ARM_SHAPES[key] = BodyShapes(model, ARM_ROOT)
    return _ARM_SHAPES[key]


@dataclass
class ObstacleState:
    """center (3,) metres, radius metres, velocity (3,) m/s, at the current step."""

    center: np.ndarray
    radius: float
    velocity: np.ndarray


def expert_path(start: np.ndarray, goal: np.ndarray, n_steps: int = 300, tol: float = 1e-3) -> np.ndarray:
    """The scripted reach expert's nominal (kinematic) path (T, 3): ``p += 0.01 * clip(5 (goal - p), -1, 1)``."""
    pts = [np.asarray(start, dtype=np.float64)]
    for _ in range(n_steps):
        p = pts[-1]
        if np.linalg.norm(goal - p) < tol:
            break
        pts.append(p + 0.01 * np.clip(_EXPERT_GAIN * (goal - p), -1.0, 1.0))
    return np.stack(pts)


#: sphere bodies in the model (radp_bench.envs.obstacle_bodies): a scene's spheres, visible to cameras
SPHERE_SLOTS = 16
_MW_CLASSES: dict[str, type] = {}  # MetaWorld name -> its class with the obstacle slots


def _make_metaworld(seed: int, name: str = "reach-v3"):
    """MetaWorld's goal-observable ``name`` with the obstacle slots, its goal sampler seeded per reset."""
    if name not in _MW_CLASSES:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        _MW_CLASSES[name] = with_obstacle_slots(ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{name}-goal-observable"],
                                                {"sphere": SPHERE_SLOTS})
    env = _MW_CLASSES[name](seed=seed)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


class ReachObstacleEnv(SphereEnv):
    """Reach with an unseen obstacle. See the module docstring for spaces, obstacle and episode rules.

    Args:
        obstacle: ``"none"``, the single-sphere presets ``"static"``, ``"dynamic"`` (crossing) and ``"oncoming"``
            (head-on), or ``"scene"``: 1-4 spheres drawn from ``scene`` (:mod:`radp_bench.envs.scenes`), or
            ``"moving"``: the same with crossing, oncoming and intruding spheres only (:data:`SCENE_KINDS`); each
            of these with the suffix ``"-v2"`` (e.g. ``"scene-v2"``): the same draw without the infeasible draws
            (a preset's sphere touching the arm at the reset; a scene's sphere reaching the shoulder column).
        obstacle_speed: m/s of a dynamic obstacle (>= 0); also see :attr:`normalized_speed`.
        obstacle_radius: sphere radius in metres (0 < r <= 0.2).
        seed: seed of the first ``reset`` when it is called without one.
        max_episode_steps: truncation limit (<= :data:`MAX_EPISODE_STEPS`).
        render_mode: ``None`` or ``"rgb_array"`` (MuJoCo offscreen; set ``MUJOCO_GL=osmesa`` on a CPU).
        render_size: (height, width) of rendered frames.
        terminate_on_success: end the episode when the goal is reached (see the module docstring).
        scene: the :class:`~radp_bench.envs.scenes.SceneConfig` of ``obstacle="scene"`` (default: the documented
            distribution); ``obstacle_speed`` and ``obstacle_radius`` are the presets' and do not apply to it.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}
    metaworld_name = "reach-v3"  #: the MetaWorld environment underneath
    obstacle_kinds = OBSTACLE_KINDS  #: what ``obstacle=`` accepts
    fixed_obstacles: tuple[str, ...] = ()  #: the MetaWorld model's own obstacle bodies (cameras see them)

    def __init__(
        self,
        obstacle: str = "none",
        obstacle_speed: float = 0.3,
        obstacle_radius: float = 0.05,
        seed: int | None = None,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (480, 480),
        terminate_on_success: bool = True,
        scene: SceneConfig | None = None,
    ):
        if obstacle not in self.obstacle_kinds:
            raise ValueError(f"obstacle must be one of {self.obstacle_kinds}, got {obstacle!r}")
        if not (math.isfinite(obstacle_speed) and obstacle_speed >= 0):
            raise ValueError(f"obstacle_speed must be a finite speed >= 0 in m/s, got {obstacle_speed}")
        if not (0 < obstacle_radius <= 0.2):
            raise ValueError(f"obstacle_radius must be in (0, 0.2] metres, got {obstacle_radius}")
        if not 1 <= max_episode_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"max_episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {max_episode_steps}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.kind = obstacle
        self._base_kind, self._v2 = obstacle.removesuffix(V2), obstacle.endswith(V2)
        self.terminate_on_success = bool(terminate_on_success)
        self.obstacle_speed = float(obstacle_speed)
        self.obstacle_radius = float(obstacle_radius)
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.render_size = render_size
        self._mw = _make_metaworld(0 if seed is None else seed, self.metaworld_name)
        # the spheres as (non-colliding) MuJoCo bodies, and the model's own obstacles
        self._bodies = ObstacleBodies(self._mw.model, self._mw.data, self.fixed_obstacles)
        self._mw.max_path_length = MAX_EPISODE_STEPS
        self.dt = float(self._mw.dt)
        self.action_scale = float(self._mw.action_scale)
        self._next_seed = 0 if seed is None else int(seed)
        low = np.asarray(self._mw.mocap_low, dtype=np.float64)
        high = np.asarray(self._mw.mocap_high, dtype=np.float64)
        # tcp targets: the mocap box shifted by the (fixed-orientation) hand-to-tcp offset (~4.5 cm in z)
        self._offset_nominal = np.array([0.0, 0.0, 0.045])
        self.action_space = gym.spaces.Box((low - self._offset_nominal).astype(np.float32),
                                           (high - self._offset_nominal).astype(np.float32), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), dtype=np.float64)
        self._renderer = None
        self.scene_config = scene or SCENE_KINDS.get(obstacle, SCENE_KINDS["scene"])
        self._shadow: ReachObstacleEnv | None = None
        self._arm_shapes: BodyShapes | None = None
        self._arm_spheres: dict = {}  # per kind of arm spheres: local centres, radii, geom ids
        self._arm_jacobians: dict = {}  # per kind: the arm dofs, each sphere's dof chain and root body
        self._init_spheres()
        self.scene_draw: SceneDraw | None = None
        self.episode_seed: int | None = None

    # ------------------------------------------------------------------ properties
    @property
    def max_speed(self) -> float:
        """The end-effector's maximum speed along one axis, m/s: ``action_scale / dt`` (0.01 m per 0.0125 s)."""
        return self.action_scale / self.dt

    @property
    def normalized_speed(self) -> float:
        """obstacle_speed as a fraction of the end-effector's maximum per-axis speed (0.8 m/s)."""
        return self.obstacle_speed / self.max_speed

    @property
    def tcp(self) -> np.ndarray:
        return np.asarray(self._mw.tcp_center, dtype=np.float64).copy()

    @property
    def goal(self) -> np.ndarray:
        return np.asarray(self._mw._target_pos, dtype=np.float64).copy()

    @property
    def obstacle_bodies(self) -> ObstacleBodies:
        """The spheres' MuJoCo bodies (what cameras see; :mod:`radp_bench.envs.obstacle_bodies`)."""
        return self._bodies

    @property
    def mujoco_env(self):
        """The wrapped MetaWorld environment (model, data, ...)."""
        return self._mw

    def obstacle_state(self) -> ObstacleState | None:
        """The obstacle now (None when ``obstacle="none"``)."""
        if not len(self._radii):
            return None
        return ObstacleState(self._centers[0].copy(), float(self._radii[0]), self._velocities()[0].copy())

    def scene(self) -> SphereScene:
        """The obstacles now, typed: M = 0 (``"none"``), 1 (the single-sphere presets) or 1-4 (``"scene"``,
        ``"moving"``)."""
        return super().scene()

    def arm(self) -> ArmGeometry:
        """The Sawyer arm now: frame origins ``right_l0 .. right_hand`` (8, 3) m and the 7 capsule radii."""
        data = self._mw.data
        return ArmGeometry(np.stack([data.body(n).xpos for n in SAWYER_FRAMES]), _ARM_RADII)

    def arm_clearance(self, cutoff: float = 0.1) -> Clearance:
        """Exact clearance between the whole robot arm (every geom from ``right_l0`` down: links, wrist, hand,
        claws and pads, with MuJoCo's own meshes and primitives) and the spheres now (python-fcl; distance exact
        below ``cutoff`` metres, a lower bound above). The strict-success metric counts its collisions."""
        if self._arm_shapes is None:
            self._arm_shapes = _arm_shapes(self._mw.model)
        return self._arm_shapes.clearance(self._mw.data, self._centers, self._radii, cutoff)

    def arm_linearization(self, damping: float = 0.01, spheres: str = "enclosing") -> ArmLinearization:
        """The arm as spheres, linearised about the current joint configuration (for :class:`~radp_guide.arm.
        LinearizedArm`): sphere centres now (K, 3) m covering every arm geom, their radii (K,) m, the tcp now (3,)
        m, and gains (K, 3, 3) = the spheres' Jacobians times a damped least-squares inverse of the tcp's Jacobian
        with the hand's orientation held (MuJoCo ``mj_jac``).

        ``spheres``: ``"enclosing"`` (default; 48 spheres through the corners of slabs of each geom's bounding box,
        :func:`enclosing_spheres`) or ``"fitted"`` (84 spheres fitted to each mesh's convex hull and to each
        cylinder slab by slab, :func:`fitted_spheres`, up to 6 per geom). Fitted, each link's largest sphere is up
        to half as large (the head 18.3 -> 8.9 cm, ``right_l3`` 12.0 -> 7.2 cm; boxes unchanged), so the guide and
        the safety filter see fewer contacts that are not there.
        """
        import mujoco

        if spheres not in ("enclosing", "fitted"):
            raise ValueError(f"spheres must be 'enclosing' or 'fitted', got {spheres!r}")
        m, d = self._mw.model, self._mw.data
        centres, radii, geoms = self._arm_sphere_model(spheres)
        dofs, chain, roots = self._arm_jacobian_model(spheres, geoms)
        # every sphere's point Jacobian, MuJoCo's mj_jac term by term (for each dof of the sphere's body chain,
        # cdof_lin + cdof_ang x (point - subtree_com of the root body)), times the tcp's damped pseudo-inverse: one
        # compiled loop (radp_guide.arm.motion_dof_gains; equal to dls_gains of per-sphere mj_jac, to rounding)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        tcp = self.tcp
        mujoco.mj_jac(m, d, jp, jr, tcp, m.body("hand").id)
        tcp_jac = np.concatenate([jp[:, dofs], jr[:, dofs]])  # (6, 7)
        gains = motion_dof_gains(centres - d.subtree_com[roots], d.cdof[dofs], chain, tcp_jac, damping)
        return ArmLinearization(centres, radii.copy(), gains, tcp)

    def _arm_jacobian_model(self, spheres: str, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The 7 arm dofs, which of them move each sphere (K, 7) bool (its body's dof chain, as ``mj_jac`` walks
        it) and each sphere's root body (K,) (for ``subtree_com``); once per kind."""
        if spheres not in self._arm_jacobians:
            m = self._mw.model
            dofs = np.array([m.jnt_dofadr[m.joint(f"right_j{i}").id] for i in range(7)])

            def dof_chain(b: int) -> set[int]:
                while b and not m.body_dofnum[b]:
                    b = int(m.body_parentid[b])
                out, i = set(), (int(m.body_dofadr[b] + m.body_dofnum[b]) - 1 if b else -1)
                while i >= 0:
                    out.add(i)
                    i = int(m.dof_parentid[i])
                return out

            bodies = m.geom_bodyid[geoms]
            chain = np.array([[j in dof_chain(int(b)) for j in dofs] for b in bodies])
            self._arm_jacobians[spheres] = (dofs, chain.astype(np.float64), m.body_rootid[bodies])
        return self._arm_jacobians[spheres]

    def _arm_sphere_model(self, spheres: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The arm's spheres of kind ``spheres`` now: centres (K, 3) m, radii (K,) m and MuJoCo geom ids (K,)
        (the local fit is computed once per kind)."""
        m, d = self._mw.model, self._mw.data
        if spheres not in self._arm_spheres:
            if self._arm_shapes is None:
                self._arm_shapes = _arm_shapes(m)
            key = (spheres, m.ngeom, m.nmeshvert, tuple(self._arm_shapes.geom_ids.tolist()))
            if key not in _LOCAL_ARM_SPHERES:
                local, radii, geoms = [], [], []
                fit = enclosing_spheres if spheres == "enclosing" else (lambda shape: fitted_spheres(shape, 6))
                for g, shape in zip(self._arm_shapes.geom_ids, self._arm_shapes.shapes.shapes, strict=True):
                    c, r = fit(shape)
                    local.append(c)
                    radii.append(r)
                    geoms += [int(g)] * len(r)
                _LOCAL_ARM_SPHERES[key] = (np.concatenate(local), np.concatenate(radii), np.array(geoms))
            self._arm_spheres[spheres] = tuple(a.copy() for a in _LOCAL_ARM_SPHERES[key])
        local, radii, geoms = self._arm_spheres[spheres]
        centres = np.einsum("kij,kj->ki", d.geom_xmat[geoms].reshape(-1, 3, 3), local) + d.geom_xpos[geoms]
        return centres, radii, geoms

    def shoulder_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        """The shoulder column now (:data:`SHOULDER_BODIES`) as the fitted spheres of its geoms: centres (K, 3) m
        and radii (K,) m (they cover each geom's surface; see :func:`fitted_spheres`)."""
        centres, radii, geoms = self._arm_sphere_model("fitted")
        m = self._mw.model
        keep = np.array([m.body(int(m.geom_bodyid[g])).name in SHOULDER_BODIES for g in geoms])
        return centres[keep], radii[keep]

    # ------------------------------------------------------------------ gym API
    def _obs(self) -> np.ndarray:
        return np.concatenate([self.tcp, self.goal])

    def _info(self) -> dict:
        tcp = self.tcp
        d_goal = float(np.linalg.norm(tcp - self.goal))
        info = {"success": d_goal <= 0.05, "goal_distance": d_goal, "steps": self._steps,
                "episode_seed": self.episode_seed}
        ob = self.obstacle_state()
        info["obstacle"] = None if ob is None else {"center": ob.center, "radius": ob.radius, "velocity": ob.velocity}
        info.update(self._sphere_info(tcp))
        info.update(self._arm_info())
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: the seed's start, goal and obstacles (``obstacle`` kind); ``options={"scene":
        SphereScene(...)}`` replaces the obstacles by your own (the seed still sets start and goal)."""
        options = self._check_options(options)
        super().reset(seed=seed)
        s = self._next_seed if seed is None else int(seed)
        self._next_seed = s + 1
        self.episode_seed = s
        self._mw.seed(s)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._mw.reset()
        self._begin_episode()
        if self.kind in SCENE_KINDS:
            self._place_scene(s)
        else:
            self._place_preset(np.random.default_rng([s, _OBSTACLE_SALT]))
        if "scene" in options:
            self.set_scene(options["scene"])
        return self._obs(), self._info()

    def expert_rollout(self, seed: int, steps: int = _SHADOW_STEPS) -> tuple[np.ndarray, np.ndarray]:
        """The scripted expert's obstacle-free motion for ``seed`` in a shadow copy of this env: tcp positions
        (T, 3) m and arm frame origins (T, F, 3) m, step 0 first (this env's state is not touched)."""
        if self._shadow is None:  # one per process: every use starts with a reset to the seed
            if not _SHADOW:
                _SHADOW.append(ReachObstacleEnv("none", terminate_on_success=False))
            self._shadow = _SHADOW[0]
        sh = self._shadow
        o, _ = sh.reset(seed=seed)
        tcp, frames = [sh.tcp], [sh.arm().points]
        for _ in range(steps):
            o, *_ = sh.step(expert_target(o))
            tcp.append(sh.tcp)
            frames.append(sh.arm().points)
        return np.stack(tcp), np.stack(frames)

    def goal_pose_clearance(self) -> float:
        """Metres between the whole arm holding at this episode's goal (the expert's obstacle-free pose, in the
        shadow env) and the spheres where they are now; -1.0 when they intersect. Not a feasibility verdict:
        success needs the tcp within 5 cm of the goal, and a pose short of the goal may be clear."""
        self.expert_rollout(self.episode_seed)
        sh = self._shadow
        sh._set_spheres(self._centers.copy(), self._radii.copy(), np.zeros_like(self._centers))
        c = sh.arm_clearance(cutoff=1.0)
        return -1.0 if c.collision or c.error else float(c.distance)

    def _place_scene(self, seed: int) -> None:
        tcp, frames = self.expert_rollout(seed)
        if self._arm_shapes is None:
            self._arm_shapes = _arm_shapes(self._mw.model)
        data = self._mw.data

        def start_gap(center, radius):  # the real geometry at the start pose (this env was just reset)
            c = self._arm_shapes.clearance(data, center[None], [radius], cutoff=1.0)
            return -1.0 if c.collision or c.error else c.distance

        shadow = self._shadow  # holding at the goal after the expert's rollout

        def goal_gap(center, radius):
            shadow._set_spheres(center[None], [radius], np.zeros((1, 3)))
            c = shadow.arm_clearance(cutoff=1.0)
            return -1.0 if c.collision or c.error else c.distance

        keep_out = None
        if self._v2:  # no sphere may reach the shoulder column, which moving the tcp cannot take out of its way
            sc, sr = self.shoulder_spheres()

            def keep_out(positions, radius):
                gap = np.linalg.norm(positions[:, None] - sc[None], axis=-1) - sr[None] - radius  # (S, K)
                return bool((gap < SHOULDER_CLEARANCE).any())

        draw = sample_scene(np.random.default_rng([seed, _SCENE_SALT]), tcp, frames, _ARM_RADII, self.goal, self.dt,
                            self.scene_config, start_gap, goal_gap, keep_out=keep_out)
        self.scene_draw = draw
        self._set_spheres(draw.centers, draw.radii, draw.velocities, draw.stop_steps)

    def _place_preset(self, rng: np.random.Generator) -> None:
        """The single-sphere presets (``static``, ``dynamic``, ``oncoming``; none for ``"none"``). A ``-v2``
        preset redraws (from the same stream) until its sphere is :data:`PRESET_START_CLEARANCE` clear of the
        whole arm and the tcp at the reset; its first draw is the preset's."""
        self.scene_draw = None
        if self._base_kind == "none":
            self._set_spheres(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))
            return
        for _ in range(_PRESET_TRIES):
            center, vel = self._draw_preset(rng)
            self._set_spheres(center, [self.obstacle_radius], vel)
            if not self._v2 or self._clear_at_reset(center):
                return
        raise RuntimeError(f"no {self.kind!r} sphere clear of the arm at the reset in {_PRESET_TRIES} draws")

    def _clear_at_reset(self, center: np.ndarray) -> bool:
        """Whether the preset's sphere, just placed at ``center`` (3,) m, is :data:`PRESET_START_CLEARANCE` clear of
        the whole arm and of the tcp."""
        c = self.arm_clearance(cutoff=1.0)
        tcp_gap = float(np.linalg.norm(center - self.tcp)) - self.obstacle_radius
        return not (c.collision or c.error) and min(c.distance, tcp_gap) >= PRESET_START_CLEARANCE

    def _draw_preset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One draw of a preset's sphere: centre (3,) m at the reset and velocity (3,) m/s."""
        vel = np.zeros(3)
        start, goal = self.tcp, self.goal
        path = expert_path(start, goal)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        frac = rng.uniform(0.35, 0.65)
        i = int(np.searchsorted(arc, frac * arc[-1]))
        i = min(max(i, 1), len(path) - 1)
        point = path[i]
        tangent = path[i] - path[i - 1]
        tangent /= max(np.linalg.norm(tangent), 1e-9)
        perp = _random_perpendicular(tangent, rng)
        center = point + perp * rng.uniform(0.0, 0.02)
        if self._base_kind in ("dynamic", "oncoming") and self.obstacle_speed > 0:
            direction = _random_perpendicular(tangent, rng) if self._base_kind == "dynamic" else -tangent
            t_cross = i * self.dt  # the expert reaches the crossing point after i steps
            vel = direction * self.obstacle_speed
            center = center - vel * t_cross
        return center, vel

    def step(self, action):
        self._check_step()
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,):
            raise ValueError(f"action must be a (3,) end-effector target in metres, got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or inf: {a}")
        a = np.clip(a, self.action_space.low, self.action_space.high)
        mw = self._mw
        offset = np.asarray(mw.data.mocap_pos[0]) - self.tcp  # current mocap-to-tcp offset
        delta = np.clip((a + offset - mw.data.mocap_pos[0]) / self.action_scale, -1.0, 1.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            mw.step(np.concatenate([delta, [0.0]]).astype(np.float32))
        return self._finish_step(self._obs, self._info)

    # ------------------------------------------------------------------ rendering
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        mw = self._mw
        if self._renderer is None:
            self._renderer = mujoco.Renderer(mw.model, *self.render_size)
        r = self._renderer
        r.update_scene(mw.data, camera="corner")  # the spheres are bodies of the model: rendered with it
        return np.flipud(r.render()).copy()  # the corner camera renders upside down


def _random_perpendicular(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    v -= v.dot(t) * t
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])


from metaworld.policies import SawyerReachV3Policy  # noqa: E402 - after the env: heavy, and only the expert needs it

_EXPERT = SawyerReachV3Policy()


def expert_target(obs: np.ndarray, action_scale: float = 0.01) -> np.ndarray:
    """obs (6,) [tcp, goal] -> (3,) absolute tcp target from MetaWorld's scripted reach policy."""
    mw_obs = np.zeros(39)
    mw_obs[:3], mw_obs[-3:] = obs[:3], obs[3:6]
    with warnings.catch_warnings():  # the policy warns that its gain saturates; the env clips, as intended
        warnings.simplefilter("ignore")
        delta = _EXPERT.get_action(mw_obs)[:3]
    return obs[:3] + np.clip(delta, -1, 1) * action_scale


@register_task
class ReachTask(Task):
    """MetaWorld reach-v3 with unseen spheres: :class:`ReachObstacleEnv` and MetaWorld's scripted expert."""

    name = "reach-v3"
    obstacle_kinds = OBSTACLE_KINDS
    obs_parts = {"ee": slice(0, 3), "goal": slice(3, 6)}

    demo_env_kwargs = {"terminate_on_success": False}  # the expert's demonstrations include holding at the goal

    def predict_obs(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The tcp reaches its target within a tick (1.6 mm on average): ``[action, goal]``."""
        obs = np.asarray(obs, dtype=np.float64)
        return np.concatenate([np.asarray(action, dtype=np.float64), obs[..., 3:6]], axis=-1)

    def reference_kind(self, obstacle: str) -> str:
        """``"none"``: the start and goal of a seed do not depend on its obstacles, which MuJoCo never sees."""
        return "none"

    def make_env(self, obstacle: str = "none", obstacle_speed: float = 0.3, **kwargs) -> ReachObstacleEnv:
        return ReachObstacleEnv(self.check_obstacle(obstacle), obstacle_speed=obstacle_speed, **kwargs)

    def expert(self, obs: np.ndarray) -> np.ndarray:
        return np.stack([expert_target(o) for o in np.asarray(obs)])
