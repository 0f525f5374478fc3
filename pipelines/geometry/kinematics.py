"""Batched forward kinematics of a URDF joint tree: numpy, float64, all frames of a block at once.

A link's pose in the root frame is its parent's pose times the joint origin times the joint's motion:
a rotation by q about the joint axis (revolute, continuous; Rodrigues' formula) or a translation by q
along it (prismatic); fixed joints have none. Links are grouped by depth, so one pass per level of the
tree moves every link of that level for every frame. Metres and radians; poses are 4 x 4 transforms
from link frame to the model's root frame (the robot base frame of the episodes).

Movable joints are numbered in depth-first order from the root, children in the order their joints
appear in the file (pytorch-kinematics' ``get_joint_parameter_names``, the test oracle,
tests/test_kinematics.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pipelines.errors import PdxError

MOTION = {"fixed": 0, "revolute": 1, "continuous": 1, "prismatic": 2}


@dataclass(frozen=True)
class JointTree:
    """A kinematic tree: ``links`` (root first, parents before children), each with its ``parent`` index
    (-1: the root), the ``origin`` (4, 4) of its joint in the parent's frame, the unit joint ``axis`` (3,)
    in the joint frame, the ``motion`` code (MOTION) and the ``column`` of its value in q (-1: fixed);
    ``joints`` names the movable joints in column order; ``levels`` groups link indices by depth (the
    root, level 0, excluded)."""

    links: list[str]
    parent: np.ndarray
    origin: np.ndarray
    axis: np.ndarray
    motion: np.ndarray
    column: np.ndarray
    joints: list[str]
    levels: list[np.ndarray]


def joint_tree(link_names: list[str], joints: list[Any]) -> JointTree:
    """The tree of a URDF's links and joints (yourdfpy's ``robot.links`` names and ``robot.joints``); the
    root is the parent of the first joint in the file whose parent is no joint's child (a model without
    joints is its first link). A PdxError names a joint whose type has no kinematics here (floating,
    planar) or a link that the tree does not reach."""
    children = {j.child for j in joints}
    roots = [j.parent for j in joints if j.parent not in children]
    root = roots[0] if roots else link_names[0]
    by_parent: dict[str, list[Any]] = {}
    for j in joints:
        if j.type not in MOTION:
            raise PdxError(
                f"joint {j.name}: type '{j.type}' has no kinematics here (revolute, continuous, prismatic, fixed)"
            )
        by_parent.setdefault(j.parent, []).append(j)
    links, parent, origin, axis = [root], [-1], [np.eye(4)], [np.zeros(3)]
    motion, column, names, depth = [0], [-1], [], [0]

    def visit(link: int) -> None:  # pre-order, children in file order: the movable joints' column order
        for j in by_parent.get(links[link], []):
            links.append(j.child)
            parent.append(link)
            origin.append(np.eye(4) if j.origin is None else np.asarray(j.origin, np.float64))
            a = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), np.float64)
            axis.append(a / np.linalg.norm(a))
            motion.append(MOTION[j.type])
            column.append(len(names) if MOTION[j.type] else -1)
            if MOTION[j.type]:
                names.append(j.name)
            depth.append(depth[link] + 1)
            visit(len(links) - 1)

    visit(0)
    missing = [n for n in link_names if n not in links]
    if missing:
        raise PdxError(f"link {missing[0]} is not connected to the root link {root}")
    depth_arr = np.asarray(depth)
    levels = [np.flatnonzero(depth_arr == d) for d in range(1, int(depth_arr.max()) + 1)]
    return JointTree(
        links,
        np.asarray(parent, np.int64),
        np.stack(origin),
        np.stack(axis),
        np.asarray(motion, np.int64),
        np.asarray(column, np.int64),
        names,
        levels,
    )


def joint_motion(axis: np.ndarray, motion: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The joint transforms (T, K, 4, 4) of K joints (axes (K, 3), MOTION codes (K,)) at values q (T, K):
    radians about the axis (revolute), metres along it (prismatic), identity (fixed)."""
    T, K = q.shape
    out = np.zeros((T, K, 4, 4))
    out[..., 3, 3] = 1.0
    turn = np.where(motion == 1, q, 0.0)
    c, s = np.cos(turn), np.sin(turn)
    k = axis[None]  # (1, K, 3)
    kk = k[..., :, None] * k[..., None, :]  # (1, K, 3, 3)
    cross = np.zeros((1, K, 3, 3))
    cross[..., 0, 1], cross[..., 0, 2], cross[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    cross -= np.swapaxes(cross, -1, -2)
    out[..., :3, :3] = c[..., None, None] * np.eye(3) + s[..., None, None] * cross + (1 - c)[..., None, None] * kk
    out[..., :3, 3] = np.where(motion == 2, q, 0.0)[..., None] * k
    return out


def link_poses(tree: JointTree, q: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Poses (T, len(which), 4, 4) of links ``which`` (indices into ``tree.links``) in the root frame, for
    movable-joint values q (T, len(tree.joints)) in ``tree.joints`` order."""
    T = len(q)
    values = np.zeros((T, len(tree.links)))
    movable = tree.column >= 0
    values[:, movable] = q[:, tree.column[movable]]
    local = tree.origin[None] @ joint_motion(tree.axis, tree.motion, values)  # (T, L, 4, 4), parent frame
    poses = np.empty((T, len(tree.links), 4, 4))
    poses[:, 0] = local[:, 0]
    for level in tree.levels:
        poses[:, level] = poses[:, tree.parent[level]] @ local[:, level]
    return poses[:, which]
