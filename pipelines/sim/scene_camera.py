"""A simulated depth camera's scene cloud, the observation DP3 is built for (Ze et al. 2024, Sec. 3.1).

Each frame MuJoCo renders the depth image of one of the task's cameras (``SCENE_PX`` square, the camera's
own vertical field of view, one depth sample at each pixel's centre); its pixels are back-projected into the
simulator world (= robot base frame, metres), cropped to the task's workspace box (which leaves the table and
the floor out) and farthest-point sampled to ``points``. A crop with fewer points than that repeats its points
(a max-pooling encoder gives the same feature), and one with none is an error: the camera sees nothing of the
workspace. Everything in view is in the cloud, the arm and hand included: DP3 does not segment the scene.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from pipelines.errors import PdxError
from pipelines.geometry.camera import Intrinsics, backproject
from pipelines.geometry.point_sampling import farthest_point_indices
from pipelines.sim.tasks import TaskSpec, rendering_error

SCENE_PX = 84  # DP3's Adroit depth renders are 84 x 84
SCENE_POINTS = 512  # DP3's cloud size after farthest-point sampling
MUJOCO_TO_OPENCV = np.diag([1.0, -1.0, -1.0])  # a MuJoCo camera looks along -z with y up; OpenCV: +z, y down


@dataclass(frozen=True)
class SceneCameraSetup:
    """Which camera, how it samples, and the workspace box (base frame, metres) kept of what it sees. The camera
    is one of the model's (``camera`` its name), or, with ``position`` and ``look_at`` (base frame, metres), a
    camera placed there for the scene cloud (MuJoCo's free camera: upright, the model's free-camera field of
    view; ``camera`` then names the placement)."""

    camera: str
    workspace_lo: tuple[float, float, float]
    workspace_hi: tuple[float, float, float]
    pixels: int = SCENE_PX
    points: int = SCENE_POINTS
    opaque_sites: tuple[str, ...] = ()  # goal marker sites drawn opaque for the depth render (translucent: unseen)
    opaque_bodies: tuple[str, ...] = ()  # bodies whose translucent geoms are drawn opaque for the depth render
    position: tuple[float, float, float] | None = None  # a placed camera's optical centre
    look_at: tuple[float, float, float] | None = None  # the point on its optical axis it looks at

    def to_json(self) -> dict[str, Any]:
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        return {k: v for k, v in out.items() if v is not None}  # a model camera's setup reads as before placement

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SceneCameraSetup:
        return cls(
            str(data["camera"]),
            tuple(float(x) for x in data["workspace_lo"]),
            tuple(float(x) for x in data["workspace_hi"]),
            int(data["pixels"]),
            int(data["points"]),
            tuple(str(x) for x in data.get("opaque_sites", ())),
            tuple(str(x) for x in data.get("opaque_bodies", ())),
            _point(data.get("position")),
            _point(data.get("look_at")),
        )


def _point(value: Any) -> tuple[float, float, float] | None:
    return None if value is None else (float(value[0]), float(value[1]), float(value[2]))


def scene_setup(spec: TaskSpec) -> SceneCameraSetup:
    """The task's scene camera and workspace box, at DP3's image size and point count. Its goal marker sites
    (Relocate's target: a translucent sphere the depth render would not draw) and the translucent geoms of
    its objects and goal bodies (Pen's pen at alpha 0.6, its target pen at 0.3) are drawn opaque, so the
    cloud shows them as a depth camera sees a solid object and the interaction cloud shows the goal."""
    sites = spec.goals if spec.goal_kind == "site" else ()
    bodies = spec.objects + (spec.goals if spec.goal_kind == "body" else ())
    view = spec.scene_view
    return SceneCameraSetup(
        spec.scene_camera,
        *spec.workspace,
        opaque_sites=sites,
        opaque_bodies=bodies,
        position=view[0] if view else None,
        look_at=view[1] if view else None,
    )


def placement_angles(position: np.ndarray, look_at: np.ndarray) -> tuple[float, float, float]:
    """(azimuth, elevation, distance) of a camera at ``position`` looking at ``look_at`` (base frame, metres):
    degrees of its viewing direction about and above the horizontal, as MuJoCo's free camera takes them; metres."""
    forward = np.asarray(look_at, float) - np.asarray(position, float)
    distance = float(np.linalg.norm(forward))
    forward /= distance
    azimuth = math.degrees(math.atan2(forward[1], forward[0]))
    return azimuth, math.degrees(math.asin(float(np.clip(forward[2], -1.0, 1.0)))), distance


def free_camera_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """The rotation (3, 3), columns the camera's axes in the world, of MuJoCo's free camera at these angles: it
    looks along its -z (the viewing direction), its y is up (the world's vertical tilted with it), x to the right."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    forward = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    up = np.array([-math.sin(e) * math.cos(a), -math.sin(e) * math.sin(a), math.cos(e)])
    return np.stack([np.cross(forward, up), up, -forward], axis=1)


def fovy_intrinsics(fovy_deg: float, pixels: int) -> Intrinsics:
    """Square-pixel pinhole intrinsics of a ``pixels`` x ``pixels`` render with vertical field of view ``fovy_deg``."""
    f = pixels / 2 / math.tan(math.radians(fovy_deg) / 2)
    c = (pixels - 1) / 2
    return Intrinsics(f, f, c, c, pixels, pixels)


def linear_depth(buffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric depth (H, W) of an OpenGL depth buffer (H, W) in [0, 1] with clip planes ``near_m``, ``far_m``."""
    return near_m / (1.0 - buffer.astype(np.float64) * (1.0 - near_m / far_m))


def depth_to_world(
    depth_m: np.ndarray, K: Intrinsics, cam_pos: np.ndarray, cam_rot: np.ndarray, far_m: float
) -> np.ndarray:
    """World points (N, 3) of the pixels of a depth image (H, W) nearer than ``far_m`` (the far plane: no
    surface); ``cam_pos`` (3,) and ``cam_rot`` (3, 3) the MuJoCo camera's pose in the world."""
    cv = backproject(depth_m, depth_m < far_m, K)
    return cv @ (cam_rot @ MUJOCO_TO_OPENCV).T + cam_pos


def crop_and_sample(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, count: int) -> np.ndarray | None:
    """The ``count`` farthest-point samples (count, 3) float32 of the points inside the box [lo, hi], in the
    crop's order; None when no point is inside. The sampling is open3d's (from the crop's first point, as
    :func:`~pipelines.geometry.point_sampling.farthest_point_indices`, in C++: 2-7x as fast on a frame's crop of
    500-2,000 points, where a Python loop over the 512 picks dominates); a crop of at most ``count`` points
    is every point, repeated from the start."""
    inside = points[((points >= lo) & (points <= hi)).all(axis=1)]
    if not len(inside):
        return None
    if len(inside) <= count:
        return inside[farthest_point_indices(inside[None], count)[0]].astype(np.float32)
    import open3d as o3d  # here: the loop's other rows never load it

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(inside))
    return np.asarray(cloud.farthest_point_down_sample(count).points, dtype=np.float32)


class SceneCamera:
    """Renders the scene cloud of one simulator (``model``, ``data``: MuJoCo's) through ``setup``."""

    def __init__(self, model: Any, data: Any, setup: SceneCameraSetup) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco
        from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

        self.setup, self.model, self.data = setup, model, data
        placed = setup.position is not None
        if placed != (setup.look_at is not None):
            raise PdxError(f"scene camera '{setup.camera}': a placed camera needs both a position and a look-at point")
        if placed and np.allclose(setup.position, setup.look_at):
            raise PdxError(f"scene camera '{setup.camera}': its position is its look-at point, it looks nowhere")
        self.camera = -1 if placed else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, setup.camera)
        if self.camera < 0 and not placed:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise PdxError(f"scene camera '{setup.camera}': no such camera (cameras: {', '.join(names) or 'none'})")
        # one depth sample at each pixel's centre, where the back-projection puts it: no multisampling (the
        # model's offsamples, 8 by default, would resolve an off-centre sample, and twice the render time)
        quality = model.vis.quality
        samples, quality.offsamples = int(quality.offsamples), 0
        try:  # gymnasium's off-screen viewer makes its own GL context (MUJOCO_GL, default egl)
            self.viewer = OffScreenViewer(model, data, setup.pixels, setup.pixels)
        except Exception as exc:  # the GL back-ends raise many types
            raise rendering_error(exc) from None
        finally:  # the model's other renderers (RGB frames) keep theirs
            quality.offsamples = samples
        self.sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name) for name in setup.opaque_sites]
        if min(self.sites, default=0) < 0:
            raise PdxError(f"scene camera: no site '{setup.opaque_sites[self.sites.index(-1)]}' to draw opaque")
        bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name) for name in setup.opaque_bodies]
        if min(bodies, default=0) < 0:
            raise PdxError(f"scene camera: no body '{setup.opaque_bodies[bodies.index(-1)]}' to draw opaque")
        alpha = model.geom_rgba[:, 3]  # alpha 0 marks a hidden collision geom: it stays hidden
        self.geoms = np.flatnonzero(np.isin(model.geom_bodyid, bodies) & (alpha > 0) & (alpha < 1))
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self.viewer.scn.flags[flag] = 0  # lighting effects do not change depth; shadows cost 10x the render
        if placed:  # MuJoCo's free camera, set to the placement; its view is read back for the back-projection
            cam = self.viewer.cam
            cam.azimuth, cam.elevation, cam.distance = placement_angles(setup.position, setup.look_at)
            cam.lookat[:] = setup.look_at
            self.pos, self.rot = np.array(setup.position, float), free_camera_rotation(cam.azimuth, cam.elevation)
            fovy = float(model.vis.global_.fovy)
        else:
            fovy = float(model.cam_fovy[self.camera])
        self.K = fovy_intrinsics(fovy, setup.pixels)
        extent = float(model.stat.extent)
        self.near_m, self.far_m = extent * float(model.vis.map.znear), extent * float(model.vis.map.zfar)
        self.lo, self.hi = np.array(setup.workspace_lo), np.array(setup.workspace_hi)

    def depth(self) -> np.ndarray:
        """This frame's depth image (H, W), metres along the optical axis (the far plane where nothing is)."""
        self.viewer.make_context_current()
        m = self.model
        site_alpha, geom_alpha = m.site_rgba[self.sites, 3].copy(), m.geom_rgba[self.geoms, 3].copy()
        m.site_rgba[self.sites, 3] = m.geom_rgba[self.geoms, 3] = 1.0  # this render only: RGB frames stay as they were
        try:
            buffer = self.viewer.render("depth_array", camera_id=self.camera)
        finally:
            m.site_rgba[self.sites, 3], m.geom_rgba[self.geoms, 3] = site_alpha, geom_alpha
        return linear_depth(buffer, self.near_m, self.far_m)

    def cloud(self) -> np.ndarray:
        """This frame's scene cloud (points, 3) float32, base frame, metres; a PdxError when the camera sees
        nothing inside the workspace box."""
        if self.camera < 0:
            pos, rot = self.pos, self.rot
        else:
            pos, rot = self.data.cam_xpos[self.camera], self.data.cam_xmat[self.camera].reshape(3, 3)
        world = depth_to_world(self.depth(), self.K, pos, rot, 0.99 * self.far_m)
        out = crop_and_sample(world, self.lo, self.hi, self.setup.points)
        if out is None:
            s = self.setup
            raise PdxError(
                f"scene camera '{s.camera}' sees no point inside the workspace box {list(s.workspace_lo)} .. "
                f"{list(s.workspace_hi)} m"
            )
        return out

    def close(self) -> None:
        self.viewer.free()
