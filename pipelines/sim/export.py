"""Export a task's robot and objects from its MuJoCo model, for ``pdx build-dataset``.

- ``hand.xml``: the MJCF of the forearm subtree (the arm's slide/hinge joints, wrist, fingers,
  tendons, actuators), collision geometry only (primitives: no mesh files), in the world frame
  of the task, which is the robot base frame of the recorded episodes.
- ``<object>.zarr``: one ``calibrated-object`` artifact per tracked body: its collision geoms as one
  mesh in the body frame, metres (κ = 1, method ``known-geometry``); one per goal marker too: a goal
  site's marker sphere (Relocate's target, radius its ``size``) in the site frame, or a goal body's
  collision geoms in its frame (Pen's target pen).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from pipelines.artifacts import CALIBRATED_OBJECT, ArtifactWriter, file_input, plan_output
from pipelines.calibration.calibrated_object import write_known_geometry
from pipelines.errors import PdxError
from pipelines.geometry.hand_model import geom_mesh
from pipelines.sim.robot import SimRobot

HAND_ROOT_BODY = "forearm"
HAND_FILE = "hand.xml"
SAMPLE_ROOT = "palm"  # build-dataset samples the hand from the palm down (forearm and wrist are the arm)


def _visual(geom: Any) -> bool:
    return geom.contype == 0 and geom.conaffinity == 0


def hand_mjcf(mujoco: Any, model_file: Path) -> str:
    """The task model reduced to the robot (forearm subtree), collision geoms only, as MJCF text."""
    spec = mujoco.MjSpec.from_file(str(model_file))
    for body in list(spec.worldbody.bodies):
        if body.name != HAND_ROOT_BODY:
            spec.delete(body)
    if not any(b.name == HAND_ROOT_BODY for b in spec.worldbody.bodies):
        raise PdxError(f"{model_file}: no '{HAND_ROOT_BODY}' body to export as the robot")
    for geom in list(spec.geoms):
        if _visual(geom) or geom.parent.name == "world":
            spec.delete(geom)
    for material in list(spec.materials):
        if any(material.textures):
            spec.delete(material)
    for element in [*spec.textures, *spec.meshes, *spec.cameras, *spec.lights, *spec.sites, *spec.sensors]:
        spec.delete(element)
    spec.compile()  # fails here, not in build-dataset, if the reduction broke the model
    return spec.to_xml()


def body_mesh(mujoco: Any, model: Any, body: int) -> trimesh.Trimesh:
    """The collision geoms of one body as a single mesh in the body frame, metres."""
    parts = []
    for g in range(model.ngeom):
        if model.geom_bodyid[g] != body or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        mesh = geom_mesh(mujoco, model, g)
        if mesh is not None:
            parts.append(mesh)
    if not parts:
        raise PdxError(f"body {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, body)} has no collision geometry")
    return trimesh.util.concatenate(parts)


def site_mesh(model: Any, site: int) -> trimesh.Trimesh:
    """A goal site's marker as a sphere of the site's radius in the site frame, metres."""
    return trimesh.creation.icosphere(subdivisions=3, radius=float(model.site_size[site, 0]))


def export_assets(robot: SimRobot, out: Path, force: bool = False) -> dict[str, Path]:
    """Write ``hand.xml`` and one calibrated-object artifact per tracked object into folder ``out``.

    Returns ``{"hand": path, object name: artifact path, ...}``. The hand file is rewritten only when
    its text changes; the artifacts follow the usual up-to-date / --force rules."""
    mj = robot.mujoco
    model_file = Path(robot.sim.fullpath)
    out.mkdir(parents=True, exist_ok=True)
    hand = out / HAND_FILE
    text = hand_mjcf(mj, model_file)
    if not hand.exists() or hand.read_text() != text:
        tmp = out / f".{HAND_FILE}.tmp"
        tmp.write_text(text)
        tmp.replace(hand)
    paths = {"hand": hand}
    meshes = [
        (name, body_mesh(mj, robot.model, body), "body")
        for name, body in zip(robot.spec.objects, robot.object_ids, strict=True)
    ]
    kind = robot.spec.goal_kind
    meshes += [
        (name, body_mesh(mj, robot.model, i) if kind == "body" else site_mesh(robot.model, i), kind)
        for name, i in zip(robot.spec.goals, robot.goal_ids, strict=True)
    ]
    for name, mesh, element in meshes:
        path = out / f"{name}.zarr"
        params = {"task": robot.spec.name, element: name, "mujoco": mj.__version__}
        plan = plan_output(path, CALIBRATED_OBJECT, params, [file_input("task-model", model_file)], force)
        if not plan.up_to_date:
            with ArtifactWriter(plan) as w:
                write_known_geometry(w, np.asarray(mesh.vertices), np.asarray(mesh.faces))
        paths[name] = path
    return paths
