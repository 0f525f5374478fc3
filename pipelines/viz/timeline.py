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
``eval/dream`` (1 in Dream mode), ``eval/p_int`` and ``eval/gate``. A ``sim-evaluation`` gives, for each
rollout it kept (``pdx eval sim --frames``), the same entities under ``rollout_S`` (S its environment seed),
the clouds rebuilt from the simulator state it kept, with ``eval/e_dyn``, ``eval/dream``, ``eval/tau_dyn``
and ``eval/goal_achieved``. Positions are metres in the robot base frame. rerun-sdk is the optional extra
``pdx[viz]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pipelines.artifacts import DATASET, EVALUATION, SIM_EVALUATION, Artifact, open_artifact, replace_atomic
from pipelines.calibration.calibrated_object import load_calibrated_object
from pipelines.errors import PdxError, input_error
from pipelines.viz.pictures import C_OBJECT, proximity_colours

if TYPE_CHECKING:
    from pipelines.dataset.interaction import Scene
    from pipelines.evaluation.closed_loop import KeptRollout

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


@dataclass(frozen=True)
class EpisodeFrames:
    """What the recording shows of one episode, L frames: seconds from its start, the interaction cloud
    (L, N, 3) m with its point parts (N,), the hand points' η (L, N_h), object poses (L, O, 4, 4), region
    proximity (L, K), the phase label, frame validity, joint states and commanded actions."""

    time_s: np.ndarray
    cloud: np.ndarray
    part: np.ndarray
    eta: np.ndarray
    poses: np.ndarray
    prox: np.ndarray
    traj: np.ndarray
    valid: np.ndarray
    state: np.ndarray
    action: np.ndarray


def _dataset_frames(art: Artifact, e: int) -> EpisodeFrames:
    a, b = _episode_range(art, e)
    t = art.read("data/timestamp", slice(a, b)).astype(np.float64)
    return EpisodeFrames(
        t - t[0],
        art.read("data/point_cloud", slice(a, b)).astype(np.float32),
        art.read("meta/point_part"),
        art.read("data/hand_eta", slice(a, b)),
        art.read("data/object_pose", slice(a, b)),
        art.read("data/prox", slice(a, b)),
        art.read("data/traj", slice(a, b)),
        art.read("data/valid", slice(a, b)),
        art.read("data/state", slice(a, b)),
        art.read("data/action", slice(a, b)),
    )


def _rollout_frames(scene: Scene, art: Artifact, rollout: KeptRollout) -> EpisodeFrames:
    """A kept closed-loop rollout's frames, its clouds rebuilt from the simulator state it kept with the
    code and samples the controller used (``compute_frames`` on the policy's dataset scene)."""
    from pipelines.dataset.interaction import compute_frames, phase_label  # the hand model: torch, MuJoCo

    T = len(rollout.joint_pos)
    seen = np.ones(rollout.object_pose.shape[:2], bool)
    block = compute_frames(scene, rollout.joint_pos.astype(np.float64), rollout.object_pose.astype(np.float64), seen)
    tau_palm = float(art.meta.params["tau_palm"])
    return EpisodeFrames(
        np.arange(T) * rollout.dt_s,
        block.point_cloud,
        art.read("meta/point_part"),
        block.hand_eta,
        rollout.object_pose,
        block.prox,
        phase_label(block.prox, scene.regions.palm, scene.regions.sizes, tau_palm),
        block.valid,
        rollout.joint_pos,
        rollout.action,
    )


def _log_frames(rr, rec, root: str, fr: EpisodeFrames, meta: Any, meshes: dict) -> int:
    """The entities of one episode under ``root`` (module docstring); returns its frame count."""
    L = len(fr.time_s)
    frames = np.arange(L)
    _scalars(rr, rec, f"{root}/time", frames, fr.time_s)
    hand = fr.part >= 0
    _points(
        rr,
        rec,
        f"{root}/world/cloud/hand",
        frames,
        fr.cloud[:, hand],
        proximity_colours(fr.eta.reshape(-1)).reshape(L, -1, 3),
    )
    objects = list(meta["object_names"]) + list(meta.get("goal_names", []))
    for k, name in enumerate(objects):
        mine = fr.part == -(k + 1)
        if mine.any():
            grey = np.broadcast_to(C_OBJECT, (L, int(mine.sum()), 3))
            _points(rr, rec, f"{root}/world/cloud/{name}", frames, fr.cloud[:, mine], grey)
        if name in meshes and k < fr.poses.shape[1]:
            v, f = meshes[name]
            rr.log(
                f"{root}/world/{name}", rr.Mesh3D(vertex_positions=v, triangle_indices=f), static=True, recording=rec
            )
            T = fr.poses[:, k]
            ok = np.isfinite(T).all((1, 2))
            if ok.any():
                rr.send_columns(
                    f"{root}/world/{name}",
                    indexes=[rr.TimeColumn(TIMELINE, sequence=frames[ok])],
                    columns=rr.Transform3D.columns(translation=T[ok, :3, 3], mat3x3=T[ok, :3, :3]),
                    recording=rec,
                )
    prox = fr.prox.astype(np.float64)
    for r, name in enumerate(meta["region_names"]):
        _scalars(rr, rec, f"{root}/proximity/{name}", frames, prox[:, r])
    _scalars(rr, rec, f"{root}/phase", frames, fr.traj.astype(np.float64))
    _scalars(rr, rec, f"{root}/valid", frames, fr.valid.astype(np.float64))
    for values, names, key in ((fr.state, meta["joint_names"], "state"), (fr.action, meta["action_names"], "action")):
        for j, name in enumerate(names):
            _scalars(rr, rec, f"{root}/{key}/{name}", frames, values[:, j].astype(np.float64))
    return L


def _log_evaluation(rr, rec, root: str, at: np.ndarray, series: dict[str, np.ndarray], tau_dyn: float) -> None:
    """The controller's series at frames ``at``: e_dyn, p_int, gate where present, Dream mode (1) and tau_dyn."""
    for key in ("e_dyn", "p_int", "gate"):
        if key in series:
            _scalars(rr, rec, f"{root}/eval/{key}", at, series[key].astype(np.float64))
    _scalars(rr, rec, f"{root}/eval/dream", at, series["dream"].astype(np.float64))
    _scalars(rr, rec, f"{root}/eval/tau_dyn", at, np.full(len(at), tau_dyn))


def _log_episode(rr, rec, art: Artifact, e: int, meshes: dict, evaluation: dict[str, np.ndarray] | None) -> int:
    root = f"episode_{e}"
    L = _log_frames(rr, rec, root, _dataset_frames(art, e), art.root["meta"].attrs, meshes)
    if evaluation is not None:
        a, _ = _episode_range(art, e)
        mine = evaluation["index"] - a
        inside = (mine >= 0) & (mine < L)
        series = {k: evaluation[k][inside] for k in ("e_dyn", "p_int", "gate") if k in evaluation}
        series["dream"] = evaluation["mode"][inside]
        _log_evaluation(rr, rec, root, mine[inside], series, float(evaluation["tau_dyn"]))
    return L


def _log_rollout(rr, rec, scene: Scene, art: Artifact, rollout: KeptRollout, tau_dyn: float, meshes: dict) -> int:
    root = f"rollout_{rollout.env_seed}"
    L = _log_frames(rr, rec, root, _rollout_frames(scene, art, rollout), art.root["meta"].attrs, meshes)
    frames = np.arange(L)
    _log_evaluation(rr, rec, root, frames, {"e_dyn": rollout.e_dyn, "dream": rollout.dream}, tau_dyn)
    _scalars(rr, rec, f"{root}/eval/goal_achieved", frames, rollout.achieved.astype(np.float64))
    return L


def _layout(roots: list[str], evaluated: bool) -> Any:
    """The viewer's opening layout, one tab per episode or rollout: the interaction cloud and the posed meshes
    large on the left; region proximity, the phase label (with the controller's series of an evaluation) and
    the joint states stacked on the right."""
    import rerun.blueprint as rrb

    def tab(root: str) -> Any:
        phase = [f"{root}/phase", f"{root}/valid"] + ([f"{root}/eval/**"] if evaluated else [])
        return rrb.Horizontal(
            rrb.Spatial3DView(origin=f"{root}/world", name=f"{root}: interaction cloud (colour: proximity)"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"{root}/proximity", name="region proximity"),
                rrb.TimeSeriesView(origin="/", contents=phase, name="phase" + (", controller" if evaluated else "")),
                rrb.TimeSeriesView(origin=f"{root}/state", name="joint states"),
            ),
            column_shares=[3, 2],
            name=root,
        )

    return rrb.Blueprint(
        rrb.Tabs(*(tab(r) for r in roots)),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE),
    )


def _evaluation_frames(ev: Artifact) -> dict[str, np.ndarray]:
    out = {k: ev.read(f"frames/{k}") for k in ("e_dyn", "mode", "p_int", "index", "episode")}
    if "gate" in ev.root["frames"]:
        out["gate"] = ev.read("frames/gate")
    out["tau_dyn"] = np.float64(ev.attrs["tau_dyn"])
    return out


def record(
    source: Path, out: Path | None, episodes: list[int] | None, spawn: bool = False, progress: Progress | None = None
) -> RecordingOutcome:
    """Write the rerun recording of ``source`` (a ``dataset``, an ``evaluation`` or a ``sim-evaluation``
    artifact) to ``out`` (.rrd), and/or open it in a live viewer (``spawn``). ``episodes``: default every
    episode of a dataset, the evaluated ones of an evaluation, the kept rollouts of a sim-evaluation (for
    which ``episodes`` index the kept rollouts)."""
    rr = _rerun()
    say = progress or (lambda _m: None)
    art = open_artifact(source)
    kinds = (DATASET.name, EVALUATION.name, SIM_EVALUATION.name)
    if art.meta.kind not in kinds:
        raise input_error(
            source, f"expected a 'dataset', an 'evaluation' or a 'sim-evaluation' artifact, found '{art.meta.kind}'"
        )
    if spawn and out is not None:
        raise PdxError("--spawn and --rerun: choose one (open a written recording with: rerun OUT.rrd)")
    evaluation, rollouts = None, []
    if art.meta.kind == DATASET.name:
        dataset = art
        default = list(range(len(dataset.read("meta/episode_ends"))))
    else:
        roles = {i.role: Path(i.path) for i in art.meta.inputs}
        if not roles.get("dataset", Path("")).exists():
            raise input_error(source, f"the evaluation's dataset {roles.get('dataset')} is missing")
        dataset = open_artifact(roles["dataset"], DATASET)
        if art.meta.kind == EVALUATION.name:
            evaluation = _evaluation_frames(open_artifact(source, EVALUATION))
            default = sorted({int(e) for e in evaluation["episode"]})
        else:  # the simulator's code only here: a dataset's recording needs neither torch nor MuJoCo
            from pipelines.evaluation.closed_loop import read_rollouts

            rollouts = read_rollouts(open_artifact(source, SIM_EVALUATION))
            default = list(range(len(rollouts)))
    chosen = default if not episodes else list(episodes)
    for e in chosen:  # a bad --episode before anything is written
        if rollouts and not 0 <= e < len(rollouts):
            raise PdxError(f"--episode {e}: {source} kept rollouts 0..{len(rollouts) - 1}")
        if not rollouts:
            _episode_range(dataset, e)
    meshes = _object_meshes(dataset)
    scene = None
    if rollouts:
        from pipelines.evaluation.closed_loop import scene_from_dataset

        scene = scene_from_dataset(dataset, str(art.attrs["task"]))
    tau_dyn = float(art.attrs["tau_dyn"]) if rollouts and art.attrs.get("tau_dyn") is not None else float("inf")
    rec = rr.RecordingStream("pdx", recording_id=f"{dataset.meta.digest}:{source.name}")
    if spawn:
        rec.spawn()
    frames = 0

    def write(path: Path | None) -> None:
        nonlocal frames
        if path is not None:
            rec.save(str(path))
        roots = [f"rollout_{rollouts[e].env_seed}" if rollouts else f"episode_{e}" for e in chosen]
        rec.send_blueprint(_layout(roots, evaluation is not None or bool(rollouts)))
        for e in chosen:
            if rollouts:
                frames += _log_rollout(rr, rec, scene, dataset, rollouts[e], tau_dyn, meshes)
                say(f"rollout {rollouts[e].env_seed}: logged")
            else:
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
