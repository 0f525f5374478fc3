"""Hand models: link geometry, surface samples in link frames, batched forward kinematics.

URDF: yourdfpy parses the model (links, joints, mimic joints, collision/visual geometry); meshes
are loaded here with trimesh so a missing or unreadable file is an error naming it (yourdfpy only
logs and drops it). Kinematics: pytorch-kinematics, batched over frames, float64, with mimic
joints filled in as ``q = multiplier * q_source + offset`` (pytorch-kinematics treats them as free
joints). MJCF models are not read yet (docs/dataset.md says why and what is planned).

Frames: link frames as the model defines them; FK gives link poses in the model's root frame,
which is the robot base frame of the episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch
import trimesh
import yourdfpy

from pipelines.errors import PdxError, input_error

GEOMETRY_KINDS = ("collision", "visual")


@dataclass(frozen=True)
class LinkSamples:
    """Surface samples of the hand: points (N, 3) in their link's frame, link index per point."""

    points: np.ndarray
    link: np.ndarray
    link_names: list[str]


def allocate(areas: np.ndarray, n: int) -> np.ndarray:
    """Split ``n`` samples over items in proportion to ``areas`` (largest remainder, deterministic)."""
    share = areas / areas.sum() * n
    counts = np.floor(share).astype(int)
    rest = n - counts.sum()
    order = np.lexsort((np.arange(len(areas)), -(share - counts)))
    counts[order[:rest]] += 1
    return counts


def sample_links(meshes: dict[str, trimesh.Trimesh], link_names: list[str], n: int, seed: int) -> LinkSamples:
    """Area-weighted samples over the whole hand, drawn once per link in the link frame (seeded)."""
    present = [name for name in link_names if name in meshes]
    if not present:
        raise PdxError("hand model: no link has geometry to sample")
    areas = np.array([meshes[name].area for name in present])
    counts = allocate(areas, n)
    pts, idx = [], []
    for k, (name, count) in enumerate(zip(present, counts, strict=True)):
        if count == 0:
            continue
        p, _ = trimesh.sample.sample_surface(meshes[name], int(count), seed=seed + k)
        pts.append(np.asarray(p, np.float64))
        idx.append(np.full(int(count), link_names.index(name), np.int64))
    return LinkSamples(points=np.concatenate(pts), link=np.concatenate(idx), link_names=link_names)


@dataclass(frozen=True)
class Mimic:
    joint: str
    source: str
    multiplier: float
    offset: float


class UrdfHand:
    """A URDF hand (or arm + hand): geometry per link and batched FK (pytorch-kinematics)."""

    def __init__(self, path: Path, geometry: str = "collision", package_dirs: dict[str, Path] | None = None) -> None:
        if geometry not in GEOMETRY_KINDS:
            raise PdxError(f"--geometry must be one of {', '.join(GEOMETRY_KINDS)}, got '{geometry}'")
        if not path.is_file():
            raise input_error(path, "no such hand model")
        self.path = path
        text = path.read_bytes()
        try:
            urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False,
                                      build_collision_scene_graph=False)
        except Exception as exc:  # yourdfpy/lxml raise many types
            raise input_error(path, f"URDF does not parse ({type(exc).__name__}: {exc})") from None
        self._urdf = urdf
        self.package_dirs = package_dirs or {}
        self.mesh_files: list[Path] = []
        self.link_names = [link.name for link in urdf.robot.links]
        self.meshes = self._link_meshes(geometry)
        self.mimics = {j.name: Mimic(j.name, j.mimic.joint, float(j.mimic.multiplier or 1.0),
                                     float(j.mimic.offset or 0.0)) for j in urdf.robot.joints if j.mimic}
        self.parent = {j.child: j.parent for j in urdf.robot.joints}
        try:
            chain = pk.build_chain_from_urdf(text)
        except Exception as exc:
            raise input_error(path, f"URDF does not parse for kinematics ({type(exc).__name__}: {exc})") from None
        chain = chain.to(dtype=torch.float64)
        self._restore_float64(chain)
        self._chain = chain
        self.chain_joints = list(self._chain.get_joint_parameter_names())
        self.actuated = [j for j in self.chain_joints if j not in self.mimics]

    def _restore_float64(self, chain) -> None:
        """pytorch-kinematics parses joint origins and axes in float32 (errors of ~1e-7 per joint); put the
        float64 values from yourdfpy back into its precomputed offsets and axes."""
        by_child = {j.child: j for j in self._urdf.robot.joints}
        offsets = []
        for i in range(len(chain.idx_to_frame)):
            joint = by_child.get(chain.idx_to_frame[i])
            origin = joint.origin if joint is not None and joint.origin is not None else np.eye(4)
            link = chain.link_offsets[i]
            offsets.append((link[0].numpy() if link is not None else np.eye(4)) @ origin)
        chain._static_offsets = torch.as_tensor(np.stack(offsets), dtype=torch.float64)
        names = chain.get_joint_parameter_names()
        joints = {j.name: j for j in self._urdf.robot.joints}
        for k, name in enumerate(names):
            axis = np.asarray(joints[name].axis if joints[name].axis is not None else (1.0, 0.0, 0.0), float)
            chain.axes[k] = torch.as_tensor(axis / np.linalg.norm(axis), dtype=torch.float64)

    def _resolve(self, filename: str) -> Path:
        if filename.startswith("package://"):
            package, _, rest = filename[len("package://"):].partition("/")
            if package not in self.package_dirs:
                raise input_error(self.path, f"mesh '{filename}' needs --package-dir {package}=DIR")
            return self.package_dirs[package] / rest
        if filename.startswith("file://"):
            filename = filename[len("file://"):]
        p = Path(filename)
        return p if p.is_absolute() else self.path.parent / p

    def _link_meshes(self, geometry: str) -> dict[str, trimesh.Trimesh]:
        out: dict[str, trimesh.Trimesh] = {}
        for link in self._urdf.robot.links:
            parts = []
            for element in (link.collisions if geometry == "collision" else link.visuals):
                g = element.geometry
                if g.mesh is not None:
                    file = self._resolve(g.mesh.filename)
                    if not file.is_file():
                        raise input_error(self.path, f"link {link.name}: mesh file {file} is missing")
                    self.mesh_files.append(file)
                    try:
                        m = trimesh.load(str(file), force="mesh", process=False)
                    except Exception as exc:
                        raise input_error(file, f"cannot read mesh ({type(exc).__name__}: {exc})") from None
                    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
                        raise input_error(file, "mesh has no faces")
                    scale = g.mesh.scale
                    if scale is not None:
                        m.apply_scale(np.broadcast_to(np.asarray(scale, float), 3))
                elif g.box is not None:
                    m = trimesh.creation.box(extents=g.box.size)
                elif g.cylinder is not None:
                    m = trimesh.creation.cylinder(radius=g.cylinder.radius, height=g.cylinder.length, sections=24)
                elif g.sphere is not None:
                    m = trimesh.creation.icosphere(subdivisions=2, radius=g.sphere.radius)
                else:
                    continue
                if element.origin is not None:
                    m.apply_transform(element.origin)
                parts.append(m)
            if parts:
                out[link.name] = trimesh.util.concatenate(parts)
        return out

    def subtree(self, root: str) -> list[str]:
        """Links at or below ``root``."""
        if root not in self.link_names:
            raise input_error(self.path, f"--hand-root: no link '{root}' (links: {', '.join(self.link_names)})")
        keep = []
        for name in self.link_names:
            n = name
            while n is not None and n != root:
                n = self.parent.get(n)
            if n == root:
                keep.append(name)
        return keep

    def joint_values(self, names: list[str], q: np.ndarray) -> np.ndarray:
        """Chain joint values (T, n_chain) from episode joints ``names`` (T, J); mimics filled in.

        A model joint the episodes lack, or an episode joint the model lacks, is a PdxError listing both."""
        missing = [j for j in self.actuated if j not in names]
        extra = [n for n in names if n not in self.chain_joints]
        if missing or extra:
            raise input_error(self.path, f"joint names do not match: model lacks {extra or 'none'}, episodes lack "
                                         f"{missing or 'none'} (model: {', '.join(self.actuated)}; episodes: "
                                         f"{', '.join(names)})")
        values = {n: q[:, i] for i, n in enumerate(names)}

        def value(j: str, depth: int = 0) -> np.ndarray:
            if j in values:
                return values[j]
            m = self.mimics[j]
            if depth > len(self.mimics):
                raise input_error(self.path, f"mimic joints form a loop at {j}")
            return m.multiplier * value(m.source, depth + 1) + m.offset

        return np.stack([value(j) for j in self.chain_joints], axis=1)

    def link_poses(self, names: list[str], q: np.ndarray, links: list[str]) -> np.ndarray:
        """Poses (T, L, 4, 4) of ``links`` in the model root (robot base) frame for joint values (T, J)."""
        th = torch.as_tensor(self.joint_values(names, q), dtype=torch.float64)
        fk = self._chain.forward_kinematics(th)
        return np.stack([fk[name].get_matrix().numpy().reshape(len(q), 4, 4) for name in links], axis=1)


def load_hand(path: Path, geometry: str = "collision", package_dirs: dict[str, Path] | None = None) -> UrdfHand:
    """Load a hand model by its file type (URDF)."""
    if path.suffix.lower() == ".urdf":
        return UrdfHand(path, geometry, package_dirs)
    if path.suffix.lower() in (".xml", ".mjcf"):
        raise input_error(path, "MJCF hand models are not supported yet; convert the hand to URDF")
    raise input_error(path, f"unknown hand model format '{path.suffix}' (use .urdf)")
