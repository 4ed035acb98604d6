"""What the task environments share: unseen spheres that move (and stop), the episode's step rules, and drawing.

:class:`SphereEnv` is a ``gymnasium.Env`` base holding M spheres (centres, radii, velocities, the step after which
an intruding sphere stops) and the episode state. A subclass sets ``dt`` and ``max_episode_steps``, calls
:meth:`_set_spheres` when it places a scene, :meth:`_begin_episode` at the end of ``reset``, and in ``step``
calls :meth:`_check_step` first and :meth:`_finish_step` last (it moves the spheres, counts the step, applies
the success/termination rules and returns gymnasium's 5-tuple).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from radp_bench.task import SphereScene

__all__ = ["SphereEnv", "draw_sphere"]


def draw_sphere(scene, center, radius: float, rgba) -> None:
    """Add a sphere (metres) of colour ``rgba`` to a ``mujoco.MjvScene`` if it has room."""
    import mujoco

    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0, 0]),
                        np.asarray(center, np.float64), np.eye(3).ravel(), np.asarray(rgba, dtype=np.float32))
    scene.ngeom += 1


class SphereEnv(gym.Env):
    """Spheres and episode bookkeeping (see the module docstring). ``step()`` before ``reset()`` or after the
    episode ended raises gymnasium's ``ResetNeeded``; with ``terminate_on_success=False`` success does not end
    the episode.

    Your own obstacles: ``reset(options={"scene": SphereScene(...)})`` or :meth:`set_scene` at any time.
    ``info`` has ``"arm_clearance"`` (metres from the whole arm to the nearest sphere surface; inf without spheres)
    and ``"arm_collision"`` where the env has an exact arm check and :attr:`arm_info` is on (the default);
    :attr:`last_arm_clearance` keeps that check's full result (which part, which pair)."""

    dt: float
    max_episode_steps: int
    terminate_on_success: bool = True
    arm_info: bool = True  #: compute the whole-arm clearance for every ``info`` (off: one fcl query less per step)
    last_arm_clearance = None  #: the :class:`~radp_guide.collision.Clearance` behind the latest ``info``
    _renderer = None
    _OPTIONS: tuple[str, ...] = ("scene",)  #: the ``reset(options=)`` keys this env takes

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _init_spheres(self) -> None:
        self._done, self._started = True, False  # no episode until reset()
        self._steps = 0
        self._set_spheres(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)))

    def scene(self) -> SphereScene:
        """The obstacles now, typed (M may be 0)."""
        return SphereScene(self._centers.copy(), self._radii.copy(), self._velocities())

    def _velocities(self) -> np.ndarray:
        """(M, 3) m/s now (a stopped intruding sphere has velocity 0)."""
        return np.where((self._steps < self._stops)[:, None], self._vels, 0.0)

    def set_scene(self, scene: SphereScene) -> None:
        """Replace the spheres by ``scene`` (a :class:`~radp_guide.scene.SphereScene`: centres (M, 3) m, radii (M,)
        m, velocities (M, 3) m/s; M may be 0), from now on; they move at their velocities and never stop."""
        if not isinstance(scene, SphereScene):
            raise ValueError(f"scene must be a SphereScene (centers (M, 3) m, radii (M,) m, velocities (M, 3) m/s), "
                             f"got {type(scene).__name__}")
        self._set_spheres(scene.centers.copy(), scene.radii.copy(), scene.velocities.copy())

    def _check_options(self, options: dict | None) -> dict:
        """``options`` as a dict, ``ValueError`` naming any key this env does not take."""
        options = {} if options is None else options
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict (keys {list(self._OPTIONS)}), got {type(options).__name__}")
        unknown = sorted(set(options) - set(self._OPTIONS))
        if unknown:
            raise ValueError(f"reset(options=) takes the keys {list(self._OPTIONS)}, got {unknown}")
        return options

    def _arm_info(self) -> dict:
        """``arm_clearance`` (m) and ``arm_collision`` of the whole arm now (the env's ``arm_clearance()``)."""
        self.last_arm_clearance = None
        check = getattr(self, "arm_clearance", None)
        if not (self.arm_info and check is not None and self._has_obstacles()):
            return {"arm_clearance": float("inf"), "arm_collision": False}
        c = self.last_arm_clearance = check()
        return {"arm_clearance": float("nan") if c.error else float(c.distance), "arm_collision": bool(c.collision)}

    def _has_obstacles(self) -> bool:
        """Whether there is anything for the arm check to meet (the spheres; an env with obstacles of its own, such
        as a wall, says so here)."""
        return bool(len(self._radii))

    def _set_spheres(self, centers, radii, velocities, stops=None) -> None:
        self._centers = np.asarray(centers, np.float64).reshape(-1, 3)
        self._radii = np.asarray(radii, np.float64).reshape(-1)
        self._vels = np.asarray(velocities, np.float64).reshape(-1, 3)
        self._stops = np.full(len(self._radii), np.inf) if stops is None else np.asarray(stops, np.float64)
        self._sync_bodies()

    def _sync_bodies(self) -> None:
        """Put the spheres' MuJoCo bodies (``self._bodies``, an :class:`~radp_bench.envs.obstacle_bodies.
        ObstacleBodies`, where the env has them) where the spheres are now."""
        bodies = getattr(self, "_bodies", None)
        if bodies is not None:
            bodies.place("sphere", self._centers, self._radii[:, None])

    def _sphere_info(self, point: np.ndarray) -> dict:
        """``clearance`` (m from ``point`` to the nearest sphere surface; inf without spheres) and ``collision``."""
        if not len(self._radii):
            return {"clearance": float("inf"), "collision": False}
        gaps = np.linalg.norm(self._centers - point, axis=1) - self._radii
        return {"clearance": float(gaps.min()), "collision": bool((gaps < 0).any())}

    def _begin_episode(self) -> None:
        self._steps = 0
        self._done, self._started = False, True

    def _check_step(self) -> None:
        if self._done:
            raise gym.error.ResetNeeded("the episode is over (terminated or truncated); call reset()" if self._started
                                        else "call reset() before the first step()")

    def _finish_step(self, obs_fn, info_fn):
        """Move the spheres by one step (an intruding sphere only up to its stop), count the step, and return
        ``(obs, reward, terminated, truncated, info)`` with ``info = info_fn()`` (its ``"success"`` decides)."""
        frac = np.clip(self._stops - self._steps, 0.0, 1.0)[:, None]
        self._centers = self._centers + self._vels * (self.dt if np.all(frac == 1.0) else frac * self.dt)
        self._sync_bodies()
        self._steps += 1
        info = info_fn()
        success = bool(info["success"])
        terminated = success and self.terminate_on_success
        truncated = self._steps >= self.max_episode_steps and not terminated
        self._done = terminated or truncated
        return obs_fn(), float(success), terminated, truncated, info
