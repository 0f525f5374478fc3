"""Hand models: link geometry, surface samples in link frames, batched forward kinematics.

URDF: yourdfpy parses the model (links, joints, mimic joints, collision/visual geometry); meshes
are loaded here with trimesh so a missing or unreadable file is an error naming it (yourdfpy only
logs and drops it). Kinematics: ``kinematics`` (numpy, float64, batched over frames) on yourdfpy's
joint tree and float64 origins, with mimic joints filled in as ``q = multiplier * q_source + offset``.
MJCF: MuJoCo's own compiled model (the optional ``mujoco`` package, ``pdx[sim]``): exact kinematics
for any joint arrangement, including bodies with several joints (Adroit's forearm); joint equality
constraints (MuJoCo's coupled joints) are filled in like URDF mimic joints.

Frames: link frames as the model defines them; FK gives link poses in the model's root frame,
which is the robot base frame of the episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import yourdfpy

from pipelines.errors import PdxError, input_error
from pipelines.geometry.kinematics import joint_tree, link_poses
from pipelines.parsing import library_output_captured, parse_xml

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


def check_urdf_structure(robot: Any, path: Path) -> None:
    """The elements kinematics needs, each present: every link named; every joint named and typed, with
    ``<parent link=…>`` and ``<child link=…>`` naming links of the file. One line names the element."""
    links = set()
    for link in robot.iter("link"):
        if not link.get("name"):
            raise input_error(path, f"<link> at line {link.sourceline} has no name")
        links.add(link.get("name"))
    if not links:
        raise input_error(path, "URDF has no <link>")
    for joint in robot.iter("joint"):
        label = (
            f"joint '{joint.get('name')}' (line {joint.sourceline})"
            if joint.get("name")
            else f"<joint> at line {joint.sourceline}"
        )
        if not joint.get("name") or not joint.get("type"):
            raise input_error(path, f"{label} needs a name and a type")
        for end in ("parent", "child"):
            el = joint.find(end)
            if el is None or not el.get("link"):
                raise input_error(path, f'{label} lacks <{end} link="…"/>')
            if el.get("link") not in links:
                raise input_error(path, f"{label}: {end} link '{el.get('link')}' is not a link of this file")


class UrdfHand:
    """A URDF hand (or arm + hand): geometry per link and batched FK (``kinematics``)."""

    def __init__(self, path: Path, geometry: str = "collision", package_dirs: dict[str, Path] | None = None) -> None:
        if geometry not in GEOMETRY_KINDS:
            raise PdxError(f"--geometry must be one of {', '.join(GEOMETRY_KINDS)}, got '{geometry}'")
        if not path.is_file():
            raise input_error(path, "no such hand model")
        self.path = path
        check_urdf_structure(parse_xml(path, "robot", "URDF"), path)
        try:
            with library_output_captured():  # yourdfpy and urdf_parser_py print their fallbacks
                urdf = yourdfpy.URDF.load(
                    str(path), load_meshes=False, build_scene_graph=False, build_collision_scene_graph=False
                )
        except Exception as exc:  # yourdfpy/lxml raise many types
            raise input_error(path, f"URDF does not parse ({type(exc).__name__}: {exc})") from None
        self._urdf = urdf
        self.package_dirs = package_dirs or {}
        self.mesh_files: list[Path] = []
        self.link_names = [link.name for link in urdf.robot.links]
        self.meshes = self._link_meshes(geometry)
        self.mimics = {
            j.name: Mimic(j.name, j.mimic.joint, float(j.mimic.multiplier or 1.0), float(j.mimic.offset or 0.0))
            for j in urdf.robot.joints
            if j.mimic
        }
        self.parent = {j.child: j.parent for j in urdf.robot.joints}
        try:
            self._tree = joint_tree(self.link_names, urdf.robot.joints)
        except PdxError as exc:
            raise input_error(path, str(exc)) from None
        self._link_index = {name: i for i, name in enumerate(self._tree.links)}
        self.chain_joints = list(self._tree.joints)
        self.actuated = [j for j in self.chain_joints if j not in self.mimics]

    def _resolve(self, filename: str) -> Path:
        if filename.startswith("package://"):
            package, _, rest = filename[len("package://") :].partition("/")
            if package not in self.package_dirs:
                raise input_error(self.path, f"mesh '{filename}' needs --package-dir {package}=DIR")
            return self.package_dirs[package] / rest
        if filename.startswith("file://"):
            filename = filename[len("file://") :]
        p = Path(filename)
        return p if p.is_absolute() else self.path.parent / p

    def _link_meshes(self, geometry: str) -> dict[str, trimesh.Trimesh]:
        out: dict[str, trimesh.Trimesh] = {}
        for link in self._urdf.robot.links:
            parts = []
            for element in link.collisions if geometry == "collision" else link.visuals:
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
        return _subtree(self.link_names, self.parent, root, self.path)

    def joint_values(self, names: list[str], q: np.ndarray) -> np.ndarray:
        """Chain joint values (T, n_chain) from episode joints ``names`` (T, J); mimics filled in.

        A model joint the episodes lack, or an episode joint the model lacks, is a PdxError listing both."""
        if [j for j in self.actuated if j not in names] or [n for n in names if n not in self.chain_joints]:
            raise _mismatch(self.path, self.actuated, names)
        values = {n: q[:, i] for i, n in enumerate(names)}

        def value(j: str, depth: int = 0) -> np.ndarray:
            if j in values:
                return values[j]
            m = self.mimics[j]
            if depth > len(self.mimics):
                raise input_error(self.path, f"mimic joints form a loop at {j}")
            return m.multiplier * value(m.source, depth + 1) + m.offset

        return np.stack([value(j) for j in self.chain_joints], axis=1)

    def check_joints(self, names: list[str]) -> None:
        """Fail with a PdxError listing both sides unless ``names`` are exactly the actuated joints."""
        self.joint_values(names, np.zeros((1, len(names))))

    def link_poses(self, names: list[str], q: np.ndarray, links: list[str]) -> np.ndarray:
        """Poses (T, L, 4, 4) of ``links`` in the model root (robot base) frame for joint values (T, J)."""
        which = np.array([self._link_index[name] for name in links], np.int64)
        return link_poses(self._tree, self.joint_values(names, q), which)


def _subtree(link_names: list[str], parent: dict[str, str], root: str, path: Path) -> list[str]:
    if root not in link_names:
        raise input_error(path, f"--hand-root: no link '{root}' (links: {', '.join(link_names)})")
    keep = []
    for name in link_names:
        n: str | None = name
        while n is not None and n != root:
            n = parent.get(n)
        if n == root:
            keep.append(name)
    return keep


def _mismatch(path: Path, model: list[str], names: list[str]) -> PdxError:
    missing = [j for j in model if j not in names]
    extra = [n for n in names if n not in model]
    return input_error(
        path,
        f"joint names do not match: model lacks {extra or 'none'}, episodes lack "
        f"{missing or 'none'} (model: {', '.join(model)}; episodes: {', '.join(names)})",
    )


class MjcfHand:
    """An MJCF hand: bodies are the links; kinematics and geometry from MuJoCo's compiled model."""

    def __init__(self, path: Path, geometry: str = "collision") -> None:
        try:
            import mujoco
        except ImportError:
            raise input_error(path, "MJCF hand models need MuJoCo: pip install 'pdx[sim]' (or mujoco)") from None
        if geometry not in GEOMETRY_KINDS:
            raise PdxError(f"--geometry must be one of {', '.join(GEOMETRY_KINDS)}, got '{geometry}'")
        if not path.is_file():
            raise input_error(path, "no such hand model")
        self.path = path
        self._mj = mujoco
        parse_xml(path, "mujoco", "MJCF")
        try:
            with library_output_captured():
                spec = mujoco.MjSpec.from_file(str(path))
                self.model = spec.compile()
        except Exception as exc:  # mujoco raises ValueError with the compiler's message
            raise input_error(path, f"MJCF does not compile ({str(exc).splitlines()[0]})") from None
        m = self.model
        meshdir = path.parent / (spec.meshdir or "")
        self.mesh_files = sorted({meshdir / mesh.file for mesh in spec.meshes if mesh.file})
        name = lambda kind, i: mujoco.mj_id2name(m, kind, i) or f"{kind.name[6:].lower()}{i}"  # noqa: E731
        self.link_names = [name(mujoco.mjtObj.mjOBJ_BODY, b) for b in range(1, m.nbody)]
        self.parent = {
            self.link_names[b - 1]: self.link_names[m.body_parentid[b] - 1]
            for b in range(1, m.nbody)
            if m.body_parentid[b] > 0
        }
        scalar = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
        self._qadr = {
            name(mujoco.mjtObj.mjOBJ_JOINT, j): int(m.jnt_qposadr[j])
            for j in range(m.njnt)
            if int(m.jnt_type[j]) in scalar
        }
        self.coupled: dict[str, tuple[str, np.ndarray]] = {}
        for e in range(m.neq):
            if int(m.eq_type[e]) == int(mujoco.mjtEq.mjEQ_JOINT) and m.eq_obj2id[e] >= 0:
                dep = name(mujoco.mjtObj.mjOBJ_JOINT, m.eq_obj1id[e])
                src = name(mujoco.mjtObj.mjOBJ_JOINT, m.eq_obj2id[e])
                self.coupled[dep] = (src, np.array(m.eq_data[e, :5], dtype=np.float64))
        self.actuated = [j for j in self._qadr if j not in self.coupled]
        self.meshes = self._geoms(geometry)

    def _geoms(self, geometry: str) -> dict[str, trimesh.Trimesh]:
        m = self.model
        parts: dict[str, list[trimesh.Trimesh]] = {}
        for g in range(m.ngeom):
            collides = bool(m.geom_contype[g] or m.geom_conaffinity[g])
            if (geometry == "collision") != collides or m.geom_bodyid[g] == 0:
                continue
            tm = geom_mesh(self._mj, m, g)
            if tm is not None:
                parts.setdefault(self.link_names[m.geom_bodyid[g] - 1], []).append(tm)
        return {k: trimesh.util.concatenate(v) for k, v in parts.items()}

    def subtree(self, root: str) -> list[str]:
        """Links (bodies) at or below ``root``."""
        return _subtree(self.link_names, self.parent, root, self.path)

    def check_joints(self, names: list[str]) -> None:
        if sorted(names) != sorted(self.actuated):
            raise _mismatch(self.path, self.actuated, names)

    def link_poses(self, names: list[str], q: np.ndarray, links: list[str]) -> np.ndarray:
        """Poses (T, L, 4, 4) of bodies ``links`` in the world frame of the model for joint values (T, J)."""
        self.check_joints(names)
        mj, m = self._mj, self.model
        data = mj.MjData(m)
        values = {n: q[:, i] for i, n in enumerate(names)}
        for dep, (src, c) in self.coupled.items():
            x = values[src]
            values[dep] = c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3 + c[4] * x**4
        adr = np.array([self._qadr[j] for j in values])
        Q = np.stack(list(values.values()), axis=1)
        ids = np.array([self.link_names.index(name) + 1 for name in links])
        out = np.zeros((len(q), len(links), 4, 4))
        out[:, :, 3, 3] = 1.0
        for f in range(len(q)):
            data.qpos[adr] = Q[f]
            mj.mj_kinematics(m, data)
            out[f, :, :3, :3] = data.xmat[ids].reshape(-1, 3, 3)
            out[f, :, :3, 3] = data.xpos[ids]
        return out


def geom_mesh(mujoco: Any, model: Any, g: int) -> trimesh.Trimesh | None:
    """MuJoCo geom ``g`` as a triangle mesh in its body's frame, metres (None for planes, height fields)."""
    G = mujoco.mjtGeom
    kind, size = int(model.geom_type[g]), model.geom_size[g]
    if kind == int(G.mjGEOM_MESH):
        k = model.geom_dataid[g]
        v = model.mesh_vert[model.mesh_vertadr[k] : model.mesh_vertadr[k] + model.mesh_vertnum[k]]
        f = model.mesh_face[model.mesh_faceadr[k] : model.mesh_faceadr[k] + model.mesh_facenum[k]]
        tm = trimesh.Trimesh(np.asarray(v, np.float64), np.asarray(f, np.int64), process=False)
    elif kind == int(G.mjGEOM_BOX):
        tm = trimesh.creation.box(extents=2 * size)
    elif kind == int(G.mjGEOM_SPHERE):
        tm = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif kind == int(G.mjGEOM_CAPSULE):
        tm = trimesh.creation.capsule(height=2 * size[1], radius=size[0], count=(12, 12))
    elif kind == int(G.mjGEOM_CYLINDER):
        tm = trimesh.creation.cylinder(radius=size[0], height=2 * size[1], sections=24)
    elif kind == int(G.mjGEOM_ELLIPSOID):
        tm = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        tm.apply_scale(size)
    else:
        return None
    T = np.eye(4)
    T[:3, :3] = trimesh.transformations.quaternion_matrix(model.geom_quat[g])[:3, :3]
    T[:3, 3] = model.geom_pos[g]
    tm.apply_transform(T)
    return tm


Hand = UrdfHand | MjcfHand


def load_hand(path: Path, geometry: str = "collision", package_dirs: dict[str, Path] | None = None) -> Hand:
    """Load a hand model by its file type: URDF (``.urdf``) or MJCF (``.xml``, ``.mjcf``)."""
    if path.suffix.lower() == ".urdf":
        return UrdfHand(path, geometry, package_dirs)
    if path.suffix.lower() in (".xml", ".mjcf"):
        return MjcfHand(path, geometry)
    raise input_error(path, f"unknown hand model format '{path.suffix}' (use .urdf, or .xml for MJCF)")
