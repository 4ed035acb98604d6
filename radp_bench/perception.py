"""Obstacles as a robot sees them: depth cameras in the MuJoCo scene -> segmented, downsampled obstacle points.

:class:`DepthSensor` turns a MuJoCo model's cameras into a point cloud each tick, the pipeline of the paper's robot
experiment (Section IV-C: two RGB-D cameras, the obstacle's points segmented, each point a small sphere):

1. **Depth.** For every pixel of every camera, the distance to the first surface along its ray, by one of two
   backends: ``"raycast"`` (``mujoco.mj_multiRay``, one call per camera, no GL context) or ``"render"``
   (``mujoco.Renderer``'s depth and segmentation images, OpenGL: osmesa on a CPU). Both give the same points
   (pinhole cameras of the model's ``fovy``; ``tests/test_perception.py``); ``benchmarks/perception_cost.py``
   times them. Ray casting can cast coarse blocks first (:class:`DepthConfig`'s ``coarse``).
2. **Segmentation.** Each point carries the id of the geom it hit. In simulation that id stands in for the paper's
   Grounded-SAM masks: this is ground-truth segmentation. Points of the robot's own bodies (the subtree of
   ``robot_root``) are removed, and so are the bodies in ``ignore`` (the table, the floor). With ``keep`` only
   those bodies' points are kept (a prompt naming the obstacle).
3. **Downsampling.** A voxel grid of ``voxel`` metres (one point per occupied cell, the cell's mean), then
   farthest-point sampling to at most ``budget`` points.

The points are in the frame the task's actions live in: MuJoCo's world frame for MetaWorld's Sawyer (its
mocap targets and tcp observation are world coordinates), or the frame of body ``frame`` (e.g. the robot's base).
They feed :class:`radp_guide.RepelPoints` (slot ``obstacle_points``, padded with ``obstacle_valid``). No oracle
centre, radius or velocity is read anywhere in this path: a moving obstacle's velocity is estimated from
successive clouds (:class:`CloudVelocity`: the slope of each segment's centroid over a window).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from radp_guide._checks import check_fields

__all__ = ["DepthConfig", "DepthSensor", "PointCloud", "CloudVelocity", "voxel_downsample", "farthest_points",
           "fixed_size", "padded", "PerceptionConfig", "PerceivedScenes"]


@dataclass(frozen=True)
class DepthConfig:
    """The depth sensor.

    Attributes:
        cameras: names of the model's cameras (the paper uses two).
        width, height: pixels per camera.
        backend: ``"raycast"`` (mj_multiRay) or ``"render"`` (OpenGL depth + segmentation).
        max_range: metres; farther hits (and misses) give no point.
        voxel: metres, the downsampling grid (0: none).
        budget: at most this many points after downsampling (farthest-point sampling).
        robot_root: the body whose subtree is the robot: its points are removed.
        ignore: bodies whose points are removed too (the table, the floor and MetaWorld's low table rim).
        keep: if given, only the points of these bodies and their subtrees are kept (the segmentation prompt).
        frame: ``"world"`` or a body name: the points' frame.
        skip_groups: MuJoCo geom groups (0-5) the rays pass through, as if those geoms were not there (MetaWorld's
            robot meshes and table are group 1: skipping it makes ray casting ~9x faster, at the price of seeing
            obstacles behind the arm that a real camera would not).
        coarse: pixels per block side, ``"raycast"`` only; 1 (default): every pixel's ray is cast. Above 1, the
            image is cut into ``coarse x coarse`` blocks, one ray is cast per block first (its middle pixel), and
            then every other pixel of the blocks whose ray, or a neighbouring block's (8-neighbourhood), hit a
            kept geom (the segmentation's obstacles). Far fewer rays where the obstacles fill a small part of the
            image; the obstacle points are the full image's wherever every obstacle's image covers a block's
            middle pixel (an obstacle narrower than ``coarse`` pixels can be missed: the perceived scene guide's
            validation drops from 94 % to 84 % strict with 2, docs/performance.md). Only :meth:`DepthSensor.read`
            uses it; :meth:`DepthSensor.raw` casts every pixel.
        cull: ``"raycast"`` only: :meth:`DepthSensor.read` casts only the rays that pass within a kept geom's
            bounding sphere (MuJoCo's ``geom_rbound`` about the geom's position now), the test a renderer's
            culling makes. No other ray can hit a kept geom, so the obstacle points are exactly those of every
            pixel cast (``tests/test_perception.py``), and the cost follows how much of the image the obstacles
            fill instead of the image's size. Kept planes and height fields (no bounding sphere) turn it off for
            that read. False: every ray is cast (the cost measured without it, docs/performance.md).
    """

    cameras: tuple[str, ...] = ("corner", "corner2")
    width: int = 64
    height: int = 48
    backend: str = "raycast"
    max_range: float = 2.5
    voxel: float = 0.02
    budget: int = 256
    robot_root: str = "base"
    ignore: tuple[str, ...] = ("tablelink", "world", "RetainingWall")
    keep: tuple[str, ...] | None = None
    frame: str = "world"
    skip_groups: tuple[int, ...] = ()
    coarse: int = 1
    cull: bool = True

    def __post_init__(self) -> None:
        check_fields(self)
        if isinstance(self.coarse, bool) or not isinstance(self.coarse, int) or self.coarse < 1:
            raise ValueError(f"DepthConfig.coarse must be an int >= 1 (pixels per block side; 1: off), got "
                             f"{self.coarse!r}")
        if self.coarse > 1 and self.backend != "raycast":
            raise ValueError(f"DepthConfig.coarse > 1 needs backend='raycast' (a render backend draws every pixel), "
                             f"got backend={self.backend!r}")
        if any(not 0 <= g <= 5 for g in self.skip_groups):
            raise ValueError(f"DepthConfig.skip_groups must be MuJoCo geom groups 0-5, got {self.skip_groups}")
        if not self.cameras:
            raise ValueError("DepthConfig.cameras must name at least one camera of the model")
        if self.width < 2 or self.height < 2:
            raise ValueError(f"DepthConfig.width and height must be >= 2 pixels, got {self.width} x {self.height}")
        if self.backend not in ("raycast", "render"):
            raise ValueError(f"DepthConfig.backend must be 'raycast' or 'render', got {self.backend!r}")
        if not self.max_range > 0 or self.voxel < 0 or self.budget < 1:
            raise ValueError(f"DepthConfig needs max_range > 0 m, voxel >= 0 m and budget >= 1 point; got "
                             f"{self.max_range}, {self.voxel}, {self.budget}")


@dataclass
class PointCloud:
    """points (N, 3) metres in the sensor's frame; geoms (N,) int the geom each point lies on."""

    points: np.ndarray
    geoms: np.ndarray


def voxel_downsample(points: np.ndarray, voxel: float, *extra: np.ndarray) -> tuple[np.ndarray, ...]:
    """One point per occupied voxel (its points' mean) -> (M, 3), and each ``extra`` (N, ...) array's value of
    the cell's first point. ``voxel`` metres; 0 returns the input. Cells come in lexicographic order of their
    (x, y, z) indices (one integer key per cell, so ``np.unique`` runs on a flat array)."""
    if voxel <= 0 or len(points) == 0:
        return (points, *extra)
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(0)
    span = cells.max(0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = len(first)
    sums = np.stack([np.bincount(inverse, weights=points[:, k], minlength=n) for k in range(3)], axis=1)
    counts = np.bincount(inverse, minlength=n)[:, None]
    return (sums / counts, *[e[first] for e in extra])


def farthest_points(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points by farthest-point sampling (deterministic: starts at the point nearest the mean).

    points (N, 3) -> (min(k, N),) int64. One pass over the points per chosen point, on contiguous coordinate
    arrays with preallocated buffers (about 4x faster than on the (N, 3) array)."""
    n = len(points)
    if n <= k:
        return np.arange(n)
    x, y, z = (np.ascontiguousarray(points[:, i], dtype=np.float64) for i in range(3))
    c = points.mean(0)
    i = int(np.argmin((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2))
    chosen = np.empty(k, dtype=np.int64)
    d = np.full(n, np.inf)
    diff, d2 = np.empty(n), np.empty(n)
    for j in range(k):
        chosen[j] = i
        np.subtract(x, x[i], out=diff)
        np.multiply(diff, diff, out=d2)
        for coord in (y, z):
            np.subtract(coord, coord[i], out=diff)
            diff *= diff
            d2 += diff
        np.minimum(d, d2, out=d)
        i = int(d.argmax())
    return chosen


def fixed_size(points: np.ndarray, n: int, empty: np.ndarray | None = None) -> np.ndarray:
    """Exactly ``n`` points: points (N, 3) -> (n, 3), for an observation vector of fixed length.

    More than ``n``: farthest-point sampling. Fewer: the cloud's own points repeated in turn, which leaves a
    max-pooled encoding unchanged (:class:`radp_core.PointCloudEncoder`). None at all: ``n`` copies of ``empty``
    ((3,), metres; default the origin)."""
    if len(points) == 0:
        return np.broadcast_to(np.zeros(3) if empty is None else np.asarray(empty, dtype=np.float64), (n, 3)).copy()
    if len(points) >= n:
        return points[farthest_points(points, n)]
    return points[np.arange(n) % len(points)]


def padded(clouds: list[np.ndarray], size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A batch of clouds (each (N_b, 3)) as (B, P, 3) points and a (B, P) bool mask (P = the largest N_b, or
    ``size``): the ``obstacle_points`` / ``obstacle_valid`` slots of :class:`radp_guide.RepelPoints`."""
    P = max([len(c) for c in clouds] + [1]) if size is None else size
    pts = np.zeros((len(clouds), P, 3))
    valid = np.zeros((len(clouds), P), dtype=bool)
    for b, c in enumerate(clouds):
        n = min(len(c), P)
        pts[b, :n], valid[b, :n] = c[:n], True
    return pts, valid


class CloudVelocity:
    """Velocities of a segmented cloud's points from successive clouds: per segment (the geom the points lie on,
    i.e. one rigid object part), the least-squares slope of its centroid over the last ``window`` clouds, ``dt``
    apart. A segment seen in fewer than 3 of them, or with fewer than ``min_points`` points, is still.

    Why a window: a depth pixel covers centimetres at a metre or two (64 x 48 pixels, 45 degree field of view: about
    3 cm at 2 m), so the visible part of an object, and with it the centroid, jumps by up to a pixel's footprint
    from one cloud to the next, while the object itself moves millimetres per control tick. The slope over a
    window of 0.1-0.2 s averages those jumps out; the estimate then lags a change of velocity by about half the
    window.

    Args:
        dt: seconds between two clouds (the control period); window: clouds in the fit (>= 3); min_points: int.
    """

    def __init__(self, dt: float, window: int = 12, min_points: int = 3):
        if not dt > 0 or not isinstance(window, int) or window < 3 or min_points < 1:
            raise ValueError(f"CloudVelocity needs dt > 0 s, an int window >= 3 clouds and min_points >= 1; got "
                             f"{dt}, {window}, {min_points}")
        self.dt, self.window, self.min_points = dt, window, min_points
        self._tick = 0
        self._history: dict[int, list[tuple[int, np.ndarray]]] = {}

    def reset(self) -> None:
        self._tick = 0
        self._history.clear()

    def __call__(self, cloud: PointCloud) -> np.ndarray:
        """The cloud's point velocities (N, 3) m/s; records the cloud for the next estimates."""
        out = np.zeros_like(cloud.points)
        now = self._tick
        self._tick += 1
        for g in np.unique(cloud.geoms):
            sel = cloud.geoms == g
            if sel.sum() < self.min_points:
                continue
            h = self._history.setdefault(int(g), [])
            h.append((now, cloud.points[sel].mean(0)))
            del h[: max(0, len(h) - self.window)]
            if len(h) >= 3:
                t = np.array([k for k, _ in h], dtype=np.float64) * self.dt
                c = np.stack([v for _, v in h])
                tc = t - t.mean()
                out[sel] = (tc[:, None] * (c - c.mean(0))).sum(0) / (tc**2).sum()
        self._history = {g: h for g, h in self._history.items() if h[-1][0] > now - self.window}
        return out


class DepthSensor:
    """Depth cameras of a MuJoCo scene -> the obstacles' points (module docstring).

    Args:
        model, data: the scene (MuJoCo ``MjModel`` / ``MjData``; read at each :meth:`read`, after a step).
        config: :class:`DepthConfig`.
    """

    def __init__(self, model, data, config: DepthConfig | None = None):
        from radp_bench.envs.mujoco_shapes import _subtree  # lazily: radp_bench.envs builds its tasks from this module

        self.model, self.data, self.config = model, data, config or DepthConfig()
        c = self.config
        self.cams = []
        for name in c.cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"DepthConfig.cameras: the model has no camera {name!r}; it has {names}")
            self.cams.append(cid)

        def body(name: str, what: str) -> int:
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
            if bid < 0:
                raise ValueError(f"DepthConfig.{what}: the model has no body {name!r}")
            return bid

        robot = np.zeros(model.nbody, dtype=bool)
        robot[_subtree(model, body(c.robot_root, "robot_root"))] = True
        drop = robot.copy()
        for name in c.ignore:
            drop[body(name, "ignore")] = True
        keep = np.ones(model.nbody, dtype=bool) if c.keep is None else np.zeros(model.nbody, dtype=bool)
        for name in c.keep or ():  # a body and its subtree (MetaWorld nests some walls' geoms in an unnamed child)
            keep[_subtree(model, body(name, "keep"))] = True
        #: per geom: True if its points are obstacle points
        self.obstacle_geom = keep[model.geom_bodyid] & ~drop[model.geom_bodyid]
        self.robot_geom = robot[model.geom_bodyid]
        self.frame_body = None if c.frame == "world" else body(c.frame, "frame")
        # each pixel's ray in its camera's frame (MuJoCo cameras look along -z, y up)
        W, H = c.width, c.height
        u = (np.arange(W) + 0.5 - W / 2)
        v = (np.arange(H) + 0.5 - H / 2)
        self._rays = {}
        for cid in self.cams:
            f = (H / 2) / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
            uu, vv = np.meshgrid(u, v)  # (H, W): row 0 is the top of the image
            self._rays[cid] = np.stack([uu / f, -vv / f, -np.ones_like(uu)], -1).reshape(-1, 3)
        self._unit = {cid: r / np.linalg.norm(r, axis=1, keepdims=True) for cid, r in self._rays.items()}
        self._blocks = _Blocks(W, H, c.coarse) if c.coarse > 1 else None
        kept = np.nonzero(self.obstacle_geom)[0]
        unbounded = np.isin(model.geom_type[kept], (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD))
        #: the kept geoms whose bounding spheres cull the rays (None: cast every ray)
        self._cull = kept if c.cull and c.backend == "raycast" and not unbounded.any() else None
        self._groups = np.ones(6, dtype=np.uint8)
        self._groups[list(c.skip_groups)] = 0
        self._renderer = None
        self.last_raw = 0  # points hit before segmentation and downsampling (the last read)
        self.last_rays = 0  # rays cast by the last read (every pixel of every camera, or fewer with ``coarse``)

    # ------------------------------------------------------------------ depth per backend
    def _candidates(self, cid: int) -> np.ndarray | None:
        """Camera ``cid``'s pixels (flat indices, ascending) whose rays pass within a kept geom's bounding sphere
        (:class:`DepthConfig`'s ``cull``), or None: every pixel. A ray of unit direction u from the camera meets a
        sphere of centre c (camera frame) and radius r only if u . c >= sqrt(|c|^2 - r^2); a camera inside a
        sphere sees it everywhere."""
        if self._cull is None:
            return None
        rot = self.data.cam_xmat[cid].reshape(3, 3)
        c = (self.data.geom_xpos[self._cull] - self.data.cam_xpos[cid]) @ rot  # (K, 3) centres, camera frame
        r = self.model.geom_rbound[self._cull] * (1 + 1e-6) + 1e-9
        dist2 = (c * c).sum(1)
        near = dist2 - r * r
        if (near <= 0).any():
            return None
        ahead = np.sqrt(dist2) - r <= self.config.max_range
        if not ahead.any():
            return np.zeros(0, dtype=np.int64)
        seen = self._unit[cid] @ c[ahead].T >= np.sqrt(near[ahead])  # (pixels, K)
        return np.nonzero(seen.any(1))[0]

    def _raycast(self, cid: int, cull: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Camera ``cid``'s rays (every one, or with ``cull`` those :meth:`_candidates` leaves) -> their hits:
        world points (N, 3) m and geom ids (N,)."""
        pixels = self._candidates(cid) if cull else None
        pts, geoms = self._raycast_hits(cid, np.arange(len(self._rays[cid])) if pixels is None else pixels)
        ok = geoms >= 0
        self.last_rays += len(geoms)
        return pts[ok], geoms[ok]

    def _render(self, cid: int) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, c.height, c.width)
        r = self._renderer
        option = mujoco.MjvOption()
        option.geomgroup[:] = self._groups
        r.update_scene(self.data, camera=cid, scene_option=option)
        r.enable_depth_rendering()
        depth = r.render().reshape(-1).astype(np.float64)  # metres along the optical axis
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render()  # (H, W, 2): object id, object type
        r.disable_segmentation_rendering()
        obj, kind = seg[..., 0].reshape(-1), seg[..., 1].reshape(-1)
        ok = (kind == int(mujoco.mjtObj.mjOBJ_GEOM)) & (obj >= 0) & (depth > 0)
        rays = self._rays[cid][ok] * depth[ok, None]  # z = -depth: the ray scaled to the hit
        rot = self.data.cam_xmat[cid].reshape(3, 3)
        pts = self.data.cam_xpos[cid] + rays @ rot.T
        in_range = np.linalg.norm(rays, axis=1) <= c.max_range
        return pts[in_range], obj[ok][in_range].astype(np.int32)

    # ------------------------------------------------------------------ the cloud
    def _raycast_coarse(self, cid: int) -> tuple[np.ndarray, np.ndarray]:
        """Camera ``cid``'s hits with ``coarse`` blocks (:class:`DepthConfig`): each block's middle ray, then the
        other rays of the blocks next to a kept hit."""
        b = self._blocks
        cand = self._candidates(cid)
        middles = b.middles if cand is None else b.middles[np.isin(b.middles, cand)]
        pts, geoms = self._raycast_hits(cid, middles)
        hit = np.zeros(b.count, dtype=bool)  # each block's middle ray on a kept geom, in block order
        hit[np.searchsorted(b.middles, middles)] = geoms >= 0
        hit[hit] = self.obstacle_geom[geoms[geoms >= 0]]
        rest = b.rest(hit)
        if cand is not None:
            rest = rest[np.isin(rest, cand)]
        pts2, geoms2 = self._raycast_hits(cid, rest)
        self.last_rays += len(middles) + len(rest)
        pts, geoms = np.concatenate([pts, pts2]), np.concatenate([geoms, geoms2])
        order = np.argsort(np.concatenate([middles, rest]), kind="stable")  # pixel order, as the full image's
        order = order[geoms[order] >= 0]
        return pts[order], geoms[order]

    def _raycast_hits(self, cid: int, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per ray of ``pixels`` (n,): its hit (n, 3) m and geom id (n,), -1 where it hit nothing within range."""
        n = len(pixels)
        out, geom = np.zeros((n, 3)), np.full(n, -1, dtype=np.int32)
        if n == 0:
            return out, geom
        rot = self.data.cam_xmat[cid].reshape(3, 3)
        dirs = self._rays[cid][pixels] @ rot.T
        dist = np.empty(n, dtype=np.float64)
        origin = self.data.cam_xpos[cid].astype(np.float64)
        groups = self._groups if self.config.skip_groups else None
        mujoco.mj_multiRay(self.model, self.data, origin, np.ascontiguousarray(dirs.reshape(-1)), groups, 1, -1, geom,
                           dist, n, self.config.max_range)
        ok = (geom >= 0) & (dist >= 0)
        out[ok] = origin + dirs[ok] * dist[ok, None]
        ok &= np.linalg.norm(out - origin, axis=1) <= self.config.max_range
        geom[~ok] = -1
        return out, geom

    def raw(self) -> PointCloud:
        """Every camera's hits (world frame), before segmentation: points (N, 3), geoms (N,)."""
        self.last_rays = 0
        parts = [self._raycast(cid) if self.config.backend == "raycast" else self._render(cid) for cid in self.cams]
        return PointCloud(np.concatenate([p for p, _ in parts]), np.concatenate([g for _, g in parts]))

    def read(self) -> PointCloud:
        """The obstacles' points now: segmented (robot and ``ignore`` removed), downsampled, in ``frame``."""
        self.last_rays = 0
        if self.config.backend == "render":
            cloud = self.raw()
        else:
            cast = self._raycast_coarse if self._blocks is not None else lambda cid: self._raycast(cid, cull=True)
            parts = [cast(cid) for cid in self.cams]
            cloud = PointCloud(np.concatenate([p for p, _ in parts]), np.concatenate([g for _, g in parts]))
        self.last_raw = len(cloud.points)
        mask = self.obstacle_geom[cloud.geoms]
        pts, geoms = voxel_downsample(cloud.points[mask], self.config.voxel, cloud.geoms[mask])
        idx = farthest_points(pts, self.config.budget)
        pts, geoms = pts[idx], geoms[idx]
        if self.frame_body is not None:
            R = self.data.xmat[self.frame_body].reshape(3, 3)
            pts = (pts - self.data.xpos[self.frame_body]) @ R
        return PointCloud(pts, geoms)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class _Blocks:
    """A (H, W) image's pixels in ``c x c`` blocks: each block's middle pixel and the pixels of chosen blocks."""

    def __init__(self, W: int, H: int, c: int):
        self.shape = (-(-H // c), -(-W // c))  # blocks per column and row (the last ones may be partial)
        self.count = self.shape[0] * self.shape[1]
        rows, cols = np.arange(H) // c, np.arange(W) // c
        self.block_of = (rows[:, None] * self.shape[1] + cols[None, :]).reshape(-1)  # (H * W,) each pixel's block
        mr = np.minimum(np.arange(self.shape[0]) * c + c // 2, H - 1)
        mc = np.minimum(np.arange(self.shape[1]) * c + c // 2, W - 1)
        self.middles = (mr[:, None] * W + mc[None, :]).reshape(-1)  # (count,) flat pixel index, block order
        self._not_middle = np.ones(H * W, dtype=bool)
        self._not_middle[self.middles] = False

    def rest(self, hit: np.ndarray) -> np.ndarray:
        """The flat indices of the pixels (middles excluded) of the blocks ``hit`` (count,) bool or next to one."""
        g = np.pad(hit.reshape(self.shape), 1)
        near = np.zeros(self.shape, dtype=bool)
        for dr in (0, 1, 2):
            for dc in (0, 1, 2):
                near |= g[dr : dr + self.shape[0], dc : dc + self.shape[1]]
        return np.nonzero(near.reshape(-1)[self.block_of] & self._not_middle)[0]


@dataclass(frozen=True)
class PerceptionConfig:
    """A guide's obstacles perceived from depth instead of read from the environment (``GuideSpec.perception``).

    Every tick each environment's cameras give a segmented, downsampled cloud (:class:`DepthSensor`); each point
    becomes a sphere of ``point_radius`` (the paper's model of a segmented obstacle, Section IV-C), moving at the
    velocity :class:`CloudVelocity` estimates for its segment. The guide's terms and its safety filter take these
    spheres; the environment's own obstacles (centres, radii, velocities) are read only by the metrics.

    Attributes:
        depth: the sensor. Its ``keep`` None means the environment's obstacle bodies
            (:class:`~radp_bench.envs.obstacle_bodies.ObstacleBodies`: the segmentation prompt "the obstacles"),
            so other objects of the scene are not avoided.
        point_radius: metres, the sphere around each point (>= half the spacing of the points, so their union
            covers the seen surface; the voxel is the spacing).
        velocity_window: clouds in the velocity fit (>= 3); 0: every point is still.
    """

    depth: DepthConfig = DepthConfig(cameras=("corner", "corner2"), width=64, height=48, voxel=0.02, budget=96,
                                     skip_groups=(1,))
    point_radius: float = 0.02
    velocity_window: int = 12

    def __post_init__(self) -> None:
        check_fields(self)
        if not 0 < self.point_radius <= 0.2:
            raise ValueError(f"PerceptionConfig.point_radius must be in (0, 0.2] metres, got {self.point_radius}")
        if self.velocity_window != 0 and self.velocity_window < 3:
            raise ValueError(f"PerceptionConfig.velocity_window must be 0 (still points) or >= 3 clouds, got "
                             f"{self.velocity_window}")


class PerceivedScenes:
    r"""B environments' obstacles as their depth cameras see them, as :class:`~radp_guide.scene.SphereScene`\ s of
    point spheres (:class:`PerceptionConfig`).

    Args:
        config: :class:`PerceptionConfig`; envs: environments with ``mujoco_env`` (its ``model`` and ``data``), ``dt``
            and, where ``config.depth.keep`` is None, ``obstacle_bodies``.

    Attributes:
        M: spheres per scene at most (the point budget); sensors: the B :class:`DepthSensor`\ s.
    """

    def __init__(self, config: PerceptionConfig, envs):
        from dataclasses import replace

        self.config = config
        self.sensors, self.velocity = [], []
        for i, env in enumerate(envs):
            keep = config.depth.keep
            if keep is None:
                bodies = getattr(env, "obstacle_bodies", None)
                if bodies is None:
                    raise ValueError(f"PerceptionConfig.depth.keep is None (the obstacle bodies) but environment {i} "
                                     f"({type(env).__name__}) has no obstacle_bodies: name the bodies to keep")
                keep = bodies.body_names
            mw = env.mujoco_env
            self.sensors.append(DepthSensor(mw.model, mw.data, replace(config.depth, keep=tuple(keep))))
            self.velocity.append(CloudVelocity(env.dt, config.velocity_window) if config.velocity_window else None)
        self.M = config.depth.budget

    def __call__(self):
        """The B scenes now (one cloud read per environment; the velocity fits take it in)."""
        from radp_guide.scene import SphereScene

        out = []
        for sensor, vel in zip(self.sensors, self.velocity, strict=True):
            cloud = sensor.read()
            v = np.zeros_like(cloud.points) if vel is None else vel(cloud)
            out.append(SphereScene(cloud.points, np.full(len(cloud.points), self.config.point_radius), v))
        return out

    def close(self) -> None:
        for s in self.sensors:
            s.close()
