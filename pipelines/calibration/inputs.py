"""Reading calibration inputs: mesh, depth, mask, intrinsics, RGB. Every problem is a PdxError naming the file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from pipelines.errors import input_error
from pipelines.geometry.camera import Intrinsics
from pipelines.geometry.mesh import Mesh
from pipelines.parsing import library_output_captured, parse_json

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf")
DEPTH_QUANTISATION = ("nearest", "floor")


@dataclass(frozen=True)
class View:
    """One aligned RGB-D view of the object: depth in metres (0 = missing), mask, intrinsics."""

    depth_m: np.ndarray
    mask: np.ndarray
    intrinsics: Intrinsics
    rgb: np.ndarray | None = None
    name: str = "view"


def _require_file(path: Path) -> None:
    if not path.exists():
        raise input_error(path, "no such file")
    if not path.is_file():
        raise input_error(path, "not a file")


def load_mesh(path: Path) -> Mesh:
    """Load OBJ/PLY/STL/GLB/glTF as one triangle mesh; reject empty or degenerate meshes."""
    _require_file(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise input_error(path, f"unsupported mesh format '{path.suffix}' (use {', '.join(MESH_SUFFIXES)})")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise input_error(path, f"cannot read mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise input_error(path, "mesh has no faces")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    if not np.isfinite(vertices).all():
        raise input_error(path, "mesh has non-finite vertex coordinates")
    used = vertices[np.unique(faces)]
    extent = used.max(axis=0) - used.min(axis=0)
    if np.sort(extent)[1] <= 1e-12 * max(1.0, float(np.abs(used).max())):
        raise input_error(path, f"degenerate mesh: extent {extent.tolist()} is zero along two or more axes")
    areas = np.linalg.norm(
        np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1
    )
    if areas.sum() <= 0:
        raise input_error(path, "degenerate mesh: all faces have zero area")
    if np.sort(extent)[0] <= 0:
        raise input_error(path, f"degenerate mesh: flat (extent {extent.tolist()}), a solid is needed")
    return Mesh(vertices=vertices, faces=faces)


def _read_image(path: Path) -> np.ndarray:
    _require_file(path)
    with library_output_captured():  # libpng reports a damaged file on stderr as well
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise input_error(path, "cannot read image (not a PNG/JPEG or damaged)")
    return img


def load_depth(path: Path, depth_scale: float = 0.001, quantisation: str = "nearest") -> np.ndarray:
    """Depth in metres (H, W) float64, 0 where missing.

    A 16-bit PNG holds integer units of ``depth_scale`` metres. ``quantisation`` says how the writer
    turned metres into units: ``nearest`` (rounded, as depth cameras deliver them) or ``floor``
    (truncated, as ``astype(np.uint16)`` does), in which case half a unit is added back to every
    valid pixel to remove the bias. A ``.npy`` file holds metres directly.
    """
    if quantisation not in DEPTH_QUANTISATION:
        raise input_error(path, f"unknown depth quantisation '{quantisation}' (use {', '.join(DEPTH_QUANTISATION)})")
    if depth_scale <= 0 or not np.isfinite(depth_scale):
        raise input_error(path, f"depth scale must be a positive number of metres per unit, got {depth_scale}")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        _require_file(path)
        try:
            raw = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise input_error(path, f"cannot read .npy depth ({exc})") from None
        if raw.ndim != 2 or raw.dtype.kind not in "fiu":
            raise input_error(path, f"depth .npy must be a 2-D numeric array in metres, got {raw.dtype} {raw.shape}")
        depth = raw.astype(np.float64)
        finite = np.isfinite(depth)
        if not finite.any():
            raise input_error(path, "depth has no finite values")
        depth = np.where(finite & (depth > 0), depth, 0.0)
    elif suffix == ".png":
        raw = _read_image(path)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise input_error(path, f"depth PNG must be single-channel 16-bit, got {raw.dtype} with shape {raw.shape}")
        depth = raw.astype(np.float64) * depth_scale
        if quantisation == "floor":
            depth = np.where(raw > 0, depth + 0.5 * depth_scale, 0.0)
    else:
        raise input_error(path, f"unsupported depth format '{path.suffix}' (use a 16-bit .png or a .npy in metres)")
    if not (depth > 0).any():
        raise input_error(path, "depth is zero everywhere (no valid pixels)")
    return depth


def load_mask(path: Path) -> np.ndarray:
    """Binary mask (H, W) bool: a pixel is in the mask when any channel is non-zero."""
    if path.suffix.lower() == ".npy":
        _require_file(path)
        try:
            raw = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise input_error(path, f"cannot read .npy mask ({exc})") from None
    else:
        raw = _read_image(path)
    if raw.ndim == 3:
        raw = raw[..., :3].max(axis=2) if raw.shape[2] >= 3 else raw[..., 0]
    if raw.ndim != 2:
        raise input_error(path, f"mask must be a 2-D image, got shape {raw.shape}")
    mask = raw > 0
    if not mask.any():
        raise input_error(path, "mask is empty (no object pixels)")
    return mask


def load_rgb(path: Path) -> np.ndarray:
    """RGB image (H, W, 3) uint8."""
    raw = _read_image(path)
    if raw.ndim == 2:
        raw = cv2.cvtColor(raw, cv2.COLOR_GRAY2BGR)
    if raw.dtype != np.uint8:
        raw = (raw / max(1, raw.max()) * 255).astype(np.uint8)
    return cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2RGB)


def load_intrinsics(path: Path) -> Intrinsics:
    """Intrinsics JSON: ``fx, fy, cx, cy, width, height``, or ``K`` (3x3) with ``width, height``."""
    _require_file(path)
    data = parse_json(path, "intrinsics JSON")
    if not isinstance(data, dict):
        raise input_error(path, "intrinsics JSON must be an object")
    if "K" in data:
        K = np.asarray(data["K"], dtype=np.float64) if isinstance(data["K"], list) else None
        if K is None or K.shape != (3, 3) or not np.isfinite(K).all():
            raise input_error(path, "'K' must be a 3x3 matrix of numbers")
        if abs(K[0, 1]) > 1e-9 or K[1, 0] or K[2, 0] or K[2, 1] or K[2, 2] != 1:
            raise input_error(path, "'K' must be [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew)")
        data = {**data, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
    if missing:
        raise input_error(path, f"intrinsics lack {', '.join(missing)} (need fx, fy, cx, cy, width, height or K)")
    try:
        fx, fy, cx, cy = (float(data[k]) for k in ("fx", "fy", "cx", "cy"))
        width, height = int(data["width"]), int(data["height"])
    except (TypeError, ValueError):
        raise input_error(path, "intrinsics values must be numbers") from None
    if width != data["width"] or height != data["height"] or width <= 0 or height <= 0:
        raise input_error(path, "width and height must be positive whole numbers of pixels")
    if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
        raise input_error(path, f"focal lengths must be positive, got fx={fx}, fy={fy}")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise input_error(path, f"principal point ({cx}, {cy}) lies outside the {width}x{height} image")
    return Intrinsics(fx, fy, cx, cy, width, height)


def load_view(
    depth_path: Path,
    mask_path: Path,
    intrinsics: Intrinsics,
    intrinsics_path: Path,
    rgb_path: Path | None = None,
    depth_scale: float = 0.001,
    quantisation: str = "nearest",
) -> View:
    """Load one view and check that depth, mask, RGB and intrinsics agree in size."""
    depth = load_depth(depth_path, depth_scale, quantisation)
    mask = load_mask(mask_path)
    if mask.shape != depth.shape:
        raise input_error(
            mask_path,
            f"mask is {mask.shape[1]}x{mask.shape[0]} but depth {depth_path} is {depth.shape[1]}x{depth.shape[0]}",
        )
    if (intrinsics.height, intrinsics.width) != depth.shape:
        raise input_error(
            intrinsics_path,
            f"intrinsics are for {intrinsics.width}x{intrinsics.height} but depth "
            f"{depth_path} is {depth.shape[1]}x{depth.shape[0]}",
        )
    if not (mask & (depth > 0)).any():
        raise input_error(depth_path, f"no valid depth inside the mask {mask_path}")
    rgb = None
    if rgb_path is not None:
        rgb = load_rgb(rgb_path)
        if rgb.shape[:2] != depth.shape:
            raise input_error(
                rgb_path, f"RGB is {rgb.shape[1]}x{rgb.shape[0]} but depth is {depth.shape[1]}x{depth.shape[0]}"
            )
    return View(depth_m=depth, mask=mask, intrinsics=intrinsics, rgb=rgb, name=depth_path.name)
