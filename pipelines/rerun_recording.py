"""``pdx viz --rerun``: a dataset's episodes (or an offline evaluation's) as a rerun recording (.rrd).

Per episode ``E`` the time line ``frame`` (the frame index within the episode; the series ``time``
gives seconds from the episode's start) and these entities:

- ``episode_E/world/cloud/hand``: the hand points, coloured by their proximity η (blue far, red in
  contact, the colouring of ``pdx viz``'s PNG);
- ``episode_E/world/cloud/OBJECT``: each tracked object's points (grey; none where it was not tracked);
- ``episode_E/world/OBJECT``: the object's calibrated mesh, posed by its tracked pose at each valid frame;
- ``episode_E/proximity/REGION``, ``episode_E/phase``, ``episode_E/valid``, ``episode_E/state/JOINT``,
  ``episode_E/action/JOINT``: scalar series, sent as columns (one call per series, not per frame).

An ``evaluation`` artifact adds, for the episodes it evaluated, ``episode_E/eval/e_dyn``, ``eval/tau_dyn``,
``eval/dream`` (1 in Dream mode), ``eval/p_int`` and ``eval/gate``. Positions are metres in the
robot base frame. rerun-sdk is the optional extra ``pdx[viz]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.artifacts import DATASET, EVALUATION, Artifact, open_artifact, replace_atomic
from pipelines.calibration.step import load_calibrated_object
from pipelines.errors import PdxError, input_error
from pipelines.viz import C_OBJECT, proximity_colours

Progress = Callable[[str], None]
TIMELINE = "frame"


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise PdxError("pdx viz --rerun needs rerun-sdk: pip install 'pdx[viz]'") from None
    return rr


@dataclass(frozen=True)
class RecordingOutcome:
    path: Path | None  # None when only spawned
    episodes: list[int]
    frames: int


def _episode_range(art: Artifact, e: int) -> tuple[int, int]:
    ends = art.read("meta/episode_ends")
    if not 0 <= e < len(ends):
        raise PdxError(f"--episode {e}: {art.path} has episodes 0..{len(ends) - 1}")
    return (0 if e == 0 else int(ends[e - 1])), int(ends[e])


def _object_meshes(art: Artifact) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{object name: (vertices (V, 3) m, faces (F, 3))} from the dataset's lineage, where the files exist."""
    out = {}
    for i in art.meta.inputs:
        if i.role.startswith("object[") and Path(i.path).exists():
            mesh = load_calibrated_object(i.path).mesh_m
            out[i.role[len("object[") : -1]] = (mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    return out


def _scalars(rr, rec, path: str, frames: np.ndarray, values: np.ndarray) -> None:
    """One scalar series as columns; NaN values are left out."""
    ok = np.isfinite(values)
    if ok.any():
        rr.send_columns(
            path,
            indexes=[rr.TimeColumn(TIMELINE, sequence=frames[ok])],
            columns=rr.Scalars.columns(scalars=values[ok].astype(np.float64)),
            recording=rec,
        )


def _points(rr, rec, path: str, frames: np.ndarray, points: np.ndarray, colours: np.ndarray) -> None:
    """Per-frame point sets (L, N, 3) with per-point colours (L, N, 3) in [0, 1]; NaN points left out."""
    ok = np.isfinite(points).all(-1)
    lengths = ok.sum(1)
    keep = lengths > 0
    if not keep.any():
        return
    rr.send_columns(
        path,
        indexes=[rr.TimeColumn(TIMELINE, sequence=frames[keep])],
        columns=rr.Points3D.columns(positions=points[ok], colors=(colours[ok] * 255).astype(np.uint8)).partition(
            lengths[keep]
        ),
        recording=rec,
    )


def _log_episode(rr, rec, art: Artifact, e: int, meshes: dict, evaluation: dict[str, np.ndarray] | None) -> int:
    a, b = _episode_range(art, e)
    L = b - a
    frames = np.arange(L)
    root = f"episode_{e}"
    meta = art.root["meta"].attrs
    t = art.read("data/timestamp", slice(a, b)).astype(np.float64)
    _scalars(rr, rec, f"{root}/time", frames, t - t[0])
    cloud = art.read("data/point_cloud", slice(a, b)).astype(np.float32)
    part = art.read("meta/point_part")
    hand = part >= 0
    eta = art.read("data/hand_eta", slice(a, b))
    _points(
        rr,
        rec,
        f"{root}/world/cloud/hand",
        frames,
        cloud[:, hand],
        proximity_colours(eta.reshape(-1)).reshape(L, -1, 3),
    )
    objects = list(meta["object_names"]) + list(meta.get("goal_names", []))
    poses = art.read("data/object_pose", slice(a, b))
    for k, name in enumerate(objects):
        mine = part == -(k + 1)
        if mine.any():
            grey = np.broadcast_to(C_OBJECT, (L, int(mine.sum()), 3))
            _points(rr, rec, f"{root}/world/cloud/{name}", frames, cloud[:, mine], grey)
        if name in meshes and k < poses.shape[1]:
            v, f = meshes[name]
            rr.log(
                f"{root}/world/{name}", rr.Mesh3D(vertex_positions=v, triangle_indices=f), static=True, recording=rec
            )
            T = poses[:, k]
            ok = np.isfinite(T).all((1, 2))
            if ok.any():
                rr.send_columns(
                    f"{root}/world/{name}",
                    indexes=[rr.TimeColumn(TIMELINE, sequence=frames[ok])],
                    columns=rr.Transform3D.columns(translation=T[ok, :3, 3], mat3x3=T[ok, :3, :3]),
                    recording=rec,
                )
    prox = art.read("data/prox", slice(a, b)).astype(np.float64)
    for r, name in enumerate(meta["region_names"]):
        _scalars(rr, rec, f"{root}/proximity/{name}", frames, prox[:, r])
    _scalars(rr, rec, f"{root}/phase", frames, art.read("data/traj", slice(a, b)).astype(np.float64))
    _scalars(rr, rec, f"{root}/valid", frames, art.read("data/valid", slice(a, b)).astype(np.float64))
    for key, names in (("state", meta["joint_names"]), ("action", meta["action_names"])):
        values = art.read(f"data/{key}", slice(a, b)).astype(np.float64)
        for j, name in enumerate(names):
            _scalars(rr, rec, f"{root}/{key}/{name}", frames, values[:, j])
    if evaluation is not None:
        mine = evaluation["index"] - a
        inside = (mine >= 0) & (mine < L)
        at = mine[inside]
        for key in ("e_dyn", "p_int", "gate"):
            if key in evaluation:
                _scalars(rr, rec, f"{root}/eval/{key}", at, evaluation[key][inside].astype(np.float64))
        _scalars(rr, rec, f"{root}/eval/dream", at, evaluation["mode"][inside].astype(np.float64))
        _scalars(rr, rec, f"{root}/eval/tau_dyn", at, np.full(len(at), evaluation["tau_dyn"]))
    return L


def _evaluation_frames(ev: Artifact) -> dict[str, np.ndarray]:
    out = {k: ev.read(f"frames/{k}") for k in ("e_dyn", "mode", "p_int", "index", "episode")}
    if "gate" in ev.root["frames"]:
        out["gate"] = ev.read("frames/gate")
    out["tau_dyn"] = np.float64(ev.attrs["tau_dyn"])
    return out


def record(
    source: Path, out: Path | None, episodes: list[int] | None, spawn: bool = False, progress: Progress | None = None
) -> RecordingOutcome:
    """Write the rerun recording of ``source`` (a ``dataset`` or an ``evaluation`` artifact) to ``out`` (.rrd),
    and/or open it in a live viewer (``spawn``). ``episodes``: default every episode of a dataset, the
    evaluated ones of an evaluation."""
    rr = _rerun()
    say = progress or (lambda _m: None)
    art = open_artifact(source)
    evaluation = None
    if art.meta.kind == EVALUATION.name:
        roles = {i.role: Path(i.path) for i in art.meta.inputs}
        if not roles.get("dataset", Path("")).exists():
            raise input_error(source, f"the evaluation's dataset {roles.get('dataset')} is missing")
        evaluation = _evaluation_frames(open_artifact(source, EVALUATION))
        dataset = open_artifact(roles["dataset"], DATASET)
        default = sorted({int(e) for e in evaluation["episode"]})
    elif art.meta.kind == DATASET.name:
        dataset = art
        default = list(range(len(dataset.read("meta/episode_ends"))))
    else:
        raise input_error(source, f"expected a 'dataset' or an 'evaluation' artifact, found '{art.meta.kind}'")
    chosen = default if not episodes else list(episodes)
    for e in chosen:
        _episode_range(dataset, e)  # a bad --episode before anything is written
    meshes = _object_meshes(dataset)
    if spawn and out is not None:
        raise PdxError("--spawn and --rerun: choose one (open a written recording with: rerun OUT.rrd)")
    rec = rr.RecordingStream("pdx", recording_id=f"{dataset.meta.digest}:{source.name}")
    if spawn:
        rec.spawn()
    frames = 0

    def write(path: Path | None) -> None:
        nonlocal frames
        if path is not None:
            rec.save(str(path))
        for e in chosen:
            frames += _log_episode(rr, rec, dataset, e, meshes, evaluation)
            say(f"episode {e}: logged")
        rec.flush()
        if path is not None:
            rec.disconnect()

    if out is None:
        write(None)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        replace_atomic(out, write)
    return RecordingOutcome(out, chosen, frames)
