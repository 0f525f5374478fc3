"""A generated dexterous robot and its demonstrations, for benchmarks and tests on a hand that is not the sample's.

The robot: a 6-joint gantry (base x, y, z in metres; yaw about z, pitch about y, roll about x in radians)
carrying a five-finger hand of 16 joints (four fingers with MCP, PIP and DIP flexion, the DIP mimicking the
PIP at 0.8; a thumb with rotation, MCP, PIP and a mimicking DIP) on 22 links with geometry (a box palm,
cylinder phalanges, sphere fingertips on fixed joints). Hand frame as the sample hand's: palm centred at
the origin, palm normal +y, fingers along +z, spread along x, flexion towards +y.

The demonstrations: top-down grasps of a sphere (radius ``SPHERE_RADIUS_M``) standing on a table (z = 0):
approach from above, close, lift and carry it, set it down, open and retreat, at 30 Hz with short tracking
gaps (invalid poses), each episode with its own place, yaw and timing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from pipelines.artifacts import CALIBRATED_OBJECT, EPISODES, ArtifactWriter, plan_output
from pipelines.calibration.calibrated_object import write_known_geometry
from pipelines.ingest.step import Episode, generated_episode, split_flags, write_episodes
from pipelines.synthetic.hands import urdf_joint, urdf_link

SPHERE_RADIUS_M = 0.04
RATE_HZ = 30.0
_FINGERS = (("index", 0.032, 0.050), ("middle", 0.011, 0.052), ("ring", -0.011, 0.050), ("little", -0.032, 0.046))
_PHALANGES = ((0.045, 0.009), (0.028, 0.008), (0.022, 0.0075))  # length, radius (m): proximal, middle, distal
_THUMB = ((0.04, 0.010), (0.032, 0.009), (0.026, 0.008))
_GANTRY_AXES = ("1 0 0", "0 1 0", "0 0 1", "0 0 1", "0 1 0", "1 0 0")
GANTRY_JOINTS = [f"arm_{a}" for a in ("x", "y", "z", "yaw", "pitch", "roll")]
HAND_JOINTS = [f"{f}_{j}" for f, _, _ in _FINGERS for j in ("mcp", "pip")] + ["thumb_rot", "thumb_mcp", "thumb_pip"]
JOINT_NAMES = GANTRY_JOINTS + HAND_JOINTS  # the actuated joints, in episodes' order (the DIPs mimic)
_OPEN = np.array([0.1, 0.1] * 4 + [0.2, 0.1, 0.1])
_CLOSED = np.array([0.95, 1.05] * 4 + [1.0, 0.7, 0.6])


def _finger(parts: list[str], name: str, parent: str, xyz: str, rpy: str, segments, first: str) -> None:
    """A finger: revolute segments along +z flexing towards +y (the last mimicking the middle one at 0.8,
    as tendon-coupled hands do), then a fixed sphere tip."""
    for k, (length, radius) in enumerate(segments):
        link = f"{name}_{('proximal', 'middle', 'distal')[k]}"
        parts.append(urdf_link(link, f'<cylinder radius="{radius}" length="{length}"/>', f"0 0 {length / 2}"))
        joint = first if k == 0 else f"{name}_{('mcp', 'pip', 'dip')[k]}"
        origin, turn = (xyz, rpy) if k == 0 else (f"0 0 {segments[k - 1][0]}", "0 0 0")
        mimic = f"{name}_pip" if k == 2 else None
        parts.append(urdf_joint(joint, "revolute", parent, link, origin, turn, "-1 0 0", (0.0, 1.6), mimic, 0.8))
        parent = link
    tip = f"{name}_tip"
    parts.append(urdf_link(tip, f'<sphere radius="{segments[-1][1]}"/>'))
    parts.append(urdf_joint(f"{tip}_joint", "fixed", parent, tip, f"0 0 {segments[-1][0]}"))


def dexterous_hand_urdf() -> str:
    """URDF text of the generated gantry + 16-joint hand (no mesh files: primitives only)."""
    parts = ['<?xml version="1.0"?>\n<robot name="pdx_dexterous_hand">\n', urdf_link("base_link")]
    parent = "base_link"
    for i, (name, axis) in enumerate(zip(GANTRY_JOINTS, _GANTRY_AXES, strict=True)):
        child = f"gantry_{i + 1}" if i < 5 else "palm"
        parts.append(urdf_link(child, '<box size="0.09 0.025 0.1"/>' if child == "palm" else ""))
        kind = "prismatic" if i < 3 else "revolute"
        parts.append(urdf_joint(name, kind, parent, child, axis=axis, limits=(-3.2, 3.2)))
        parent = child
    for finger, x, z in _FINGERS:
        _finger(parts, finger, "palm", f"{x} 0 {z}", "0 0 0", _PHALANGES, f"{finger}_mcp")
    parts.append(urdf_link("thumb_base", '<sphere radius="0.012"/>'))
    parts.append(urdf_joint("thumb_rot", "revolute", "palm", "thumb_base", "0.035 0.012 -0.025", limits=(0.0, 1.6)))
    _finger(parts, "thumb", "thumb_base", "0.01 0 0", "0 0.7 0", _THUMB, "thumb_mcp")
    parts.append("</robot>\n")
    return "".join(parts)


def sphere_mesh() -> trimesh.Trimesh:
    """The grasped sphere in metres, centred on its origin (watertight)."""
    return trimesh.creation.icosphere(subdivisions=3, radius=SPHERE_RADIUS_M)


def _min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def _segments(t: np.ndarray, times: list[float], values: list[np.ndarray]) -> np.ndarray:
    """Min-jerk moves between ``values[k]`` and ``values[k + 1]`` over [times[k], times[k + 1]], held outside."""
    out = np.repeat(np.asarray(values[0], float)[None], len(t), axis=0)
    for k in range(len(times) - 1):
        s = _min_jerk((t - times[k]) / (times[k + 1] - times[k]))[:, None]
        active = (t >= times[k])[:, None]
        out = np.where(active, values[k] + s * (values[k + 1] - values[k]), out)
    return out


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grasp_episode(index: int, rng: np.random.Generator) -> Episode:
    """One top-down grasp, carry and place of the sphere (about 18.5 s at 30 Hz, the duration varied by ±7 %)."""
    scale = rng.uniform(0.93, 1.07)
    phases = [0.0, 0.5, 4.5, 6.0, 7.5, 10.5, 13.0, 14.5, 16.0, 18.5]  # hold, approach, descend, close, carry,
    times = [scale * p for p in phases]  # place, open, rise, retreat (seconds)
    t = np.arange(0.0, times[-1], 1.0 / RATE_HZ)
    yaw0 = rng.uniform(-0.6, 0.6)
    yaw1 = yaw0 + rng.uniform(-0.5, 0.5)
    centre0 = np.array([rng.uniform(0.35, 0.55), rng.uniform(-0.15, 0.15), SPHERE_RADIUS_M])
    centre1 = centre0 + np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12), 0.0])

    def palm_over(centre: np.ndarray, yaw: float, up: float) -> np.ndarray:
        """Gantry values with the palm facing down over ``centre``, ``up`` metres above the grasp height."""
        finger_dir = _rz(yaw) @ np.array([0.0, 1.0, 0.0])
        p = centre + np.array([0.0, 0.0, SPHERE_RADIUS_M + 0.0125 + 0.004 + up]) - 0.035 * finger_dir
        return np.array([*p, yaw, 0.0, -np.pi / 2])

    start = palm_over(centre0, yaw0, 0.22) + np.array([*rng.uniform(-0.1, 0.1, 2), 0.0, 0.0, 0.0, 0.0])
    pre, grasp = palm_over(centre0, yaw0, 0.06), palm_over(centre0, yaw0, 0.0)
    lifted, placed = palm_over(0.5 * (centre0 + centre1), 0.5 * (yaw0 + yaw1), 0.12), palm_over(centre1, yaw1, 0.0)
    above, end = palm_over(centre1, yaw1, 0.06), palm_over(centre1, yaw1, 0.25)
    arm = _segments(t, times, [start, start, pre, grasp, grasp, lifted, placed, placed, above, end])
    hand = _segments(t, [times[3], times[4], times[6], times[7]], [_OPEN, _CLOSED, _CLOSED, _OPEN])
    q = np.concatenate([arm, hand], axis=1)
    # the sphere: still until the hand has closed, carried rigidly with the palm until it opens, then still
    held = (t >= times[4]) & (t < times[6])
    pose = np.repeat(np.eye(4)[None], len(t), axis=0)
    pose[:, :3, 3] = np.where((t < times[4])[:, None], centre0, centre1)
    T_palm = _gantry_poses(q[:, :6])
    T_grasp = _gantry_poses(grasp[None])[0]
    T_obj0 = np.eye(4)
    T_obj0[:3, 3] = centre0
    pose[held] = T_palm[held] @ np.linalg.inv(T_grasp) @ T_obj0
    release = pose[np.flatnonzero(held)[-1]] if held.any() else pose[-1]
    pose[t >= times[6]] = release
    valid = np.ones(len(t), bool)
    for _ in range(rng.integers(1, 4)):  # short tracking gaps
        a = rng.integers(0, len(t) - 8)
        valid[a : a + rng.integers(2, 8)] = False
    pose[~valid] = np.nan
    action = np.concatenate([q[1:], q[-1:]])
    return generated_episode(
        f"generated:dexterous-grasp:{index}",
        1.0 / RATE_HZ,
        q,
        action,
        pose[:, None],
        valid[:, None],
        JOINT_NAMES,
        ["sphere"],
    )


def _gantry_poses(g: np.ndarray) -> np.ndarray:
    """Palm poses (T, 4, 4) in the base frame for gantry values (T, 6): translation, then Rz Ry Rx."""
    out = np.repeat(np.eye(4)[None], len(g), axis=0)
    cz, sz, cy, sy, cx, sx = (
        np.cos(g[:, 3]),
        np.sin(g[:, 3]),
        np.cos(g[:, 4]),
        np.sin(g[:, 4]),
        np.cos(g[:, 5]),
        np.sin(g[:, 5]),
    )
    out[:, 0, :3] = np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], 1)
    out[:, 1, :3] = np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], 1)
    out[:, 2, :3] = np.stack([-sy, cy * sx, cy * cx], 1)
    out[:, :3, 3] = g[:, :3]
    return out


def write_dexterous_data(folder: Path, episodes: int = 30, seed: int = 0) -> dict[str, Path]:
    """Write the hand (``hand.urdf``), the sphere (``sphere.zarr``, a calibrated-object artifact) and
    ``episodes`` grasps (``episodes.zarr``) into ``folder``; returns their paths by role."""
    folder.mkdir(parents=True, exist_ok=True)
    hand = folder / "hand.urdf"
    hand.write_text(dexterous_hand_urdf())
    sphere = sphere_mesh()
    obj = folder / "sphere.zarr"
    with ArtifactWriter(plan_output(obj, CALIBRATED_OBJECT, {"generated": "sphere"}, [], force=True)) as w:
        write_known_geometry(w, np.asarray(sphere.vertices), np.asarray(sphere.faces))
    rng = np.random.default_rng(seed)
    eps = [grasp_episode(k, rng) for k in range(episodes)]
    out = folder / "episodes.zarr"
    with ArtifactWriter(
        plan_output(out, EPISODES, {"generated": "dexterous-grasp", "seed": seed}, [], force=True)
    ) as w:
        write_episodes(w, eps, split_flags([], len(eps), 0.1, seed), ["sphere"], "base")
    return {"hand": hand, "object": obj, "episodes": out}
