"""The scene camera's frame (the dp3 and w/o Int. PC rows' observation, rendered at every recorded and every
evaluated step): its depth render and its crop-and-sample, each against the way pdx did it before, one thread.

    python benchmarks/scene_camera_speed.py [--tasks relocate door hammer pen] [--frames 40]

Per task, on ``--frames`` frames of a seeded episode driven by random joint targets:

- depth render: pdx's (:class:`~pipelines.sim.scene_camera.SceneCamera`, one sample at each pixel's centre)
  against the same camera through a multisampled context (the model's ``offsamples``, MuJoCo's default 8: what
  pdx rendered through before), ms a frame and their ratio; and how far apart their depths are (share of
  pixels more than 1 mm apart: the multisampled render resolves an off-centre sample);
- crop and farthest-point sampling to 512 points: pdx's (open3d's sampler) against pdx's numpy sampler
  (``farthest_point_indices``, what the scene camera used before), ms a frame and their ratio, and how
  alike the two samples are: the sample's coverage radius (the farthest crop point from its nearest sample,
  the quantity farthest-point sampling keeps small) of each, and the share of frames where both take the
  same points (a depth image's pixel grid has many equidistant points; such ties may break either way).

Prints one line a task and the CPU; each task runs in a child process (one GL context freed or not, a second
multisampled one in the same process renders nothing). Needs MuJoCo's off-screen rendering (``MUJOCO_GL``,
default egl).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numpy as np
from machine import cpu_model

from pipelines.geometry.point_sampling import farthest_point_indices
from pipelines.sim.robot import SimRobot
from pipelines.sim.scene_camera import crop_and_sample, depth_to_world, linear_depth
from pipelines.sim.tasks import TASKS


def _frames(robot: SimRobot, frames: int, seed: int = 0) -> list[np.ndarray]:
    """The simulator states (qpos, qvel) of ``frames`` steps of an episode under random joint targets."""
    rng = np.random.default_rng(seed)
    robot.reset(seed)
    states = []
    for _ in range(frames):
        robot.step(robot.observe().joint_pos + rng.normal(0.0, 0.05, len(robot.joint_names)))
        states.append(np.concatenate([robot.data.qpos, robot.data.qvel]))
    return states


def _multisampled_depth(camera, robot: SimRobot):
    """A depth render of ``camera``'s view through a context with the model's multisampling (``offsamples``)."""
    from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

    px = camera.setup.pixels
    viewer = OffScreenViewer(robot.model, robot.data, px, px)
    for flag, value in enumerate(camera.viewer.scn.flags):
        viewer.scn.flags[flag] = value
    viewer.cam.azimuth, viewer.cam.elevation, viewer.cam.distance = (
        camera.viewer.cam.azimuth,
        camera.viewer.cam.elevation,
        camera.viewer.cam.distance,
    )
    viewer.cam.lookat[:] = camera.viewer.cam.lookat

    def depth() -> np.ndarray:
        viewer.make_context_current()
        return linear_depth(viewer.render("depth_array", camera_id=camera.camera), camera.near_m, camera.far_m)

    return depth, viewer


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--frames", type=int, default=40)
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    if len(args.tasks) > 1:
        print(f"CPU: {cpu_model()}; one thread (OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')})")
        for task in args.tasks:
            subprocess.run([sys.executable, __file__, "--tasks", task, "--frames", str(args.frames)], check=True)
        return
    for task in args.tasks:
        robot = SimRobot(TASKS[task])
        states = _frames(robot, args.frames)
        camera = robot.scene_camera()
        multisampled, _ = _multisampled_depth(camera, robot)
        crop_and_sample(np.zeros((1, 3)), np.ones(3), np.ones(3), 1)  # warm-up (imports open3d on its first crop)
        crop_and_sample(np.random.default_rng(0).uniform(0, 1, (600, 3)), np.zeros(3), np.ones(3), 512)
        nq = robot.model.nq
        times = {"centre": 0.0, "multi": 0.0, "open3d": 0.0, "numpy": 0.0}
        apart, same, inside, radius = [], [], [], {"open3d": [], "numpy": []}
        for state in states:
            robot.data.qpos[:], robot.data.qvel[:] = state[:nq], state[nq:]
            robot.mujoco.mj_forward(robot.model, robot.data)
            t0 = time.perf_counter()
            depth = camera.depth()
            t1 = time.perf_counter()
            other = multisampled()
            t2 = time.perf_counter()
            times["centre"] += t1 - t0
            times["multi"] += t2 - t1
            seen = (depth < 0.99 * camera.far_m) | (other < 0.99 * camera.far_m)
            apart.append(float((np.abs(depth - other)[seen] > 1e-3).mean()))
            if camera.camera < 0:
                pos, rot = camera.pos, camera.rot
            else:
                pos, rot = robot.data.cam_xpos[camera.camera], robot.data.cam_xmat[camera.camera].reshape(3, 3)
            world = depth_to_world(depth, camera.K, pos, rot, 0.99 * camera.far_m)
            crop = world[((world >= camera.lo) & (world <= camera.hi)).all(axis=1)]
            inside.append(len(crop))
            t0 = time.perf_counter()
            ours = crop_and_sample(world, camera.lo, camera.hi, camera.setup.points)
            t1 = time.perf_counter()
            before = crop[farthest_point_indices(crop[None], camera.setup.points)[0]].astype(np.float32)
            t2 = time.perf_counter()
            times["open3d"] += t1 - t0
            times["numpy"] += t2 - t1
            for name, sample in (("open3d", ours), ("numpy", before)):
                radius[name].append(float(np.sqrt(((crop[:, None] - sample[None]) ** 2).sum(-1).min(1).max())))
            same.append(set(map(tuple, ours.tolist())) == set(map(tuple, before.tolist())))
        ms = {k: 1e3 * v / len(states) for k, v in times.items()}
        print(
            f"{task}: depth render {ms['centre']:.2f} ms a frame (pixel centres) vs {ms['multi']:.2f} "
            f"(multisampled), ratio {ms['multi'] / ms['centre']:.2f}x, {100 * np.mean(apart):.0f} % of the seen "
            f"pixels more than 1 mm apart; crop + sample of {int(np.median(inside))} points (median) to "
            f"{camera.setup.points}: {ms['open3d']:.2f} ms (open3d) vs {ms['numpy']:.2f} (numpy), ratio "
            f"{ms['numpy'] / ms['open3d']:.2f}x, coverage radius {1e3 * np.mean(radius['open3d']):.2f} vs "
            f"{1e3 * np.mean(radius['numpy']):.2f} mm, same points on {100 * np.mean(same):.0f} % of frames; "
            f"frame {ms['centre'] + ms['open3d']:.2f} ms vs {ms['multi'] + ms['numpy']:.2f}"
        )


if __name__ == "__main__":
    main()
