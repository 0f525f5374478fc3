"""Proximity over frames: the nearest sample carried from frame to frame equals a KD query of every point;
the chunk-aligned block writer; the generated 16-joint hand of the speed benchmark."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from pipelines.dataset.build import BlockWriter
from pipelines.dataset.interaction import FrameBlock, build_scene, compute_frames
from pipelines.dataset.request import BuildRequest
from pipelines.geometry.hand_model import load_hand
from pipelines.geometry.mesh import Mesh
from pipelines.geometry.proximity import ObjectField, voronoi_cells
from pipelines.geometry.proximity_reference import reference_distances, reference_hand_points
from pipelines.ingest.step import load_episodes
from pipelines.synthetic.dexterous import GANTRY_JOINTS, write_dexterous_data

BOUND = 0.05
SHAPES = {
    "sphere": lambda: trimesh.creation.icosphere(subdivisions=3, radius=0.04),  # samples on one sphere
    "box": lambda: trimesh.creation.box(extents=(0.1, 0.05, 0.2)),  # samples on planes
    "can": lambda: trimesh.creation.cylinder(radius=0.033, height=0.122, sections=48),
    "torus": lambda: trimesh.creation.torus(major_radius=0.05, minor_radius=0.015),  # not convex
}


def _every_point(field: ObjectField, points: np.ndarray) -> np.ndarray:
    """The definition: a KD query of each point, inf beyond the bound, 0 inside the mesh (within its box)."""
    flat = points.reshape(-1, 3)
    d, _ = field.tree.query(flat, k=1)
    d[d > BOUND] = np.inf
    if field.scene is not None:
        inside = field.scene.compute_occupancy(o3d.core.Tensor(flat.astype(np.float32))).numpy() > 0.5
        d[inside & np.all((flat >= field.lo) & (flat <= field.hi), axis=1)] = 0.0
    return d.reshape(points.shape[:2])


def _wander(rng: np.random.Generator, frames: int, n: int, reach: float) -> np.ndarray:
    """Points (frames, n, 3) on random walks of 0-3 mm steps around the origin, with a few jumps."""
    steps = rng.normal(scale=0.0015, size=(frames, n, 3))
    steps[rng.random((frames, n)) < 0.01] *= 30.0  # the odd jump (a tracking glitch, a new episode)
    steps[rng.random(frames) < 0.3] = 0.0  # still frames (hand and object moving together)
    return rng.uniform(-reach, reach, size=(1, n, 3)) + np.cumsum(steps, axis=0)


@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_frame_distances_equal_a_kd_query_of_every_point(shape: str) -> None:
    tm = SHAPES[shape]()
    field = ObjectField(Mesh(np.asarray(tm.vertices), np.asarray(tm.faces)), 1024, 3, inside_test=True)
    assert field.cells is not None
    rng = np.random.default_rng(len(shape))
    points = _wander(rng, 200, 300, 0.12)
    d = field.frame_distances(points, BOUND)
    expected = _every_point(field, points)
    near = np.isfinite(expected)
    assert 0.2 < near.mean() < 0.95 and (expected == 0).any()  # the walks cover inside, near and far
    np.testing.assert_array_equal(np.isfinite(d), near)
    np.testing.assert_allclose(d[near], expected[near], rtol=0, atol=1e-12)
    # any frame order gives the same (the carried sample only saves queries)
    order = rng.permutation(len(points))
    np.testing.assert_allclose(field.frame_distances(points[order], BOUND), d[order], rtol=0, atol=1e-12)


def test_samples_in_one_plane_and_too_few_samples() -> None:
    plate = trimesh.creation.box(extents=(0.1, 0.1, 0.002))
    top = plate.faces[plate.triangles_center[:, 2] > 0]  # one face of the plate: every sample in one plane
    mesh = Mesh(np.asarray(plate.vertices), np.asarray(top))
    field = ObjectField(mesh, 256, 0, inside_test=False)
    assert voronoi_cells(field.samples[:3]) is None  # no triangulation: every point goes to the KD-tree
    points = _wander(np.random.default_rng(1), 40, 100, 0.08)
    np.testing.assert_allclose(field.frame_distances(points, BOUND), _every_point(field, points), atol=1e-12)
    field.cells = None  # as for samples qhull cannot triangulate
    np.testing.assert_allclose(field.frame_distances(points, BOUND), _every_point(field, points), atol=1e-12)


def _block(start: int, n: int) -> FrameBlock:
    f = np.arange(start, start + n, dtype=np.float32)
    return FrameBlock(np.repeat(f[:, None, None], 3, 2), f[:, None], f[:, None], np.ones(n, bool))


def test_block_writer_writes_whole_chunks_in_frame_order() -> None:
    written: list[tuple[int, np.ndarray]] = []
    with BlockWriter(lambda start, block: written.append((start, block.hand_eta[:, 0])), chunk=128) as w:
        start = 0
        for n in (100, 300, 50, 7, 128):
            w.put(start, _block(start, n))
            start += n
    assert all(s % 128 == 0 and len(v) % 128 == 0 for s, v in written[:-1])  # whole chunks, then the rest
    assert written[-1][0] % 128 == 0 and written[-1][0] + len(written[-1][1]) == 585
    np.testing.assert_array_equal(np.concatenate([v for _, v in written]), np.arange(585))
    with pytest.raises(ValueError, match="frame order"), BlockWriter(lambda s, b: None, chunk=8) as w:
        w.put(0, _block(0, 4))
        w.put(8, _block(8, 4))

    def fail(start: int, block: FrameBlock) -> None:
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"), BlockWriter(fail, chunk=4) as w:
        w.put(0, _block(0, 4))


def test_the_generated_dexterous_hand_and_its_grasps(tmp_path: Path) -> None:
    paths = write_dexterous_data(tmp_path, episodes=2)
    hand = load_hand(paths["hand"])
    assert len(hand.chain_joints) - len(GANTRY_JOINTS) == 16 and len(hand.meshes) == 22
    assert {m.multiplier for m in hand.mimics.values()} == {0.8} and len(hand.mimics) == 5
    ep = load_episodes(paths["episodes"])
    assert len(ep.episode_ends) == 2 and 480 < ep.episode_ends[0] < 600
    assert 0.9 < ep.pose_valid.mean() < 1.0 and list(ep.split) in ([0, 1], [1, 0])
    req = BuildRequest(episodes=paths["episodes"], objects=((None, paths["object"]),), hand=paths["hand"])
    scene = build_scene(req, ep.joint_names, ep.object_names, req.episodes)
    frames = np.flatnonzero(ep.pose_valid[: ep.episode_ends[0], 0])[::12]
    block = compute_frames(scene, ep.joint_pos[frames], ep.object_pose[frames], ep.pose_valid[frames])
    n_h = len(scene.samples.points)
    ref_hand = reference_hand_points(
        paths["hand"], ep.joint_names, ep.joint_pos[frames], scene.links, scene.samples.link, scene.samples.points
    )
    np.testing.assert_allclose(block.point_cloud[:, :n_h], ref_hand, atol=1e-6)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    mesh = Mesh(np.asarray(sphere.vertices), np.asarray(sphere.faces))
    d_ref = reference_distances(ref_hand, ep.object_pose[frames], [mesh], [scene.fields[0].samples])
    near = d_ref < scene.prox.bound_m
    assert near.mean() > 0.1 and (d_ref == 0).any()  # the grasps reach into the sphere's near field
    eta_ref = np.where(near, np.exp(-0.5 * (d_ref / scene.prox.sigma_m) ** 2), 0.0)
    np.testing.assert_allclose(block.hand_eta, eta_ref, atol=1e-6)
