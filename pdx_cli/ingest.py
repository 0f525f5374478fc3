"""``pdx ingest``: recordings and pose tracks -> a synchronised episodes artifact."""

from __future__ import annotations

from pathlib import Path

import typer

from pdx_cli.common import guarded, say, stdout
from pipelines.errors import PdxError
from pipelines.ingest.mcap_io import list_topics
from pipelines.ingest.step import IngestRequest, load_config, run_ingest
from pipelines.ingest.sync import SyncConfig

_S = SyncConfig()


def _pairs(values: list[str], flag: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values:
        name, sep, target = v.partition("=")
        if not sep or not name or not target:
            raise PdxError(f"{flag} '{v}': expected NAME=VALUE")
        if name in out:
            raise PdxError(f"{flag}: object '{name}' given twice")
        out[name] = target
    return out


def _pick(cli_value, config: dict, key: str, default):
    return cli_value if cli_value is not None else config.get(key, default)


@guarded
def ingest(
    recordings: list[Path] = typer.Argument(..., help="ROS 2 MCAP recordings, one episode each."),
    output: Path | None = typer.Option(None, "-o", "--output", help="Output episodes artifact (.zarr)."),
    state_topic: str | None = typer.Option(
        None, help="Robot state (sensor_msgs/msg/JointState). [default: /joint_states]"
    ),
    action_topic: str | None = typer.Option(
        None, help="Commanded actions (JointState or Float64MultiArray). [default: /joint_commands]"
    ),
    object_topic: list[str] = typer.Option(
        [],
        help="NAME=/topic of a tracked object's PoseStamped; repeat for "
        "several objects. [default: object=/object_pose]",
    ),
    poses: list[str] = typer.Option(
        [],
        help="NAME=DIR: a FoundationPose-style folder (ob_in_cam/*.txt + "
        "timestamps) for that object, instead of a topic.",
    ),
    extrinsics: Path | None = typer.Option(
        None, help="Camera-to-base 4x4 (JSON or text); without it poses are taken as already in the robot base frame."
    ),
    rate: float | None = typer.Option(None, help="Control-clock rate in Hz. [default: the state topic's median]"),
    max_pose_gap: float | None = typer.Option(
        None, help=f"Longest pose gap (s) to interpolate. [default: {_S.max_pose_gap_s}]"
    ),
    max_speed: float | None = typer.Option(None, help=f"Pose outlier limit, m/s. [default: {_S.max_speed_m_s}]"),
    max_angular_speed: float | None = typer.Option(
        None, help=f"Pose outlier limit, rad/s. [default: {_S.max_angular_speed_rad_s:.3g}]"
    ),
    rigid_tol: float | None = typer.Option(
        None, help=f"Repairable deviation from a rigid matrix. [default: {_S.rigid_tol}]"
    ),
    min_frames: int | None = typer.Option(None, help=f"Shortest episode in frames. [default: {_S.min_frames}]"),
    val_fraction: float | None = typer.Option(None, help="Fraction of episodes for validation. [default: 0.2]"),
    split_seed: int | None = typer.Option(None, help="Seed of the train/validation split. [default: 0]"),
    config: Path | None = typer.Option(
        None, help="Ingest config (TOML or YAML) with these options as keys; flags override it."
    ),
    append: Path | None = typer.Option(
        None,
        help="Existing episodes artifact: write a new artifact with its "
        "episodes plus these (the old one is not changed).",
    ),
    list_topics_: bool = typer.Option(
        False, "--list-topics", help="Only list each recording's topics (type, count, rate)."
    ),
    force: bool = typer.Option(False, "--force", help="Replace an existing output."),
) -> None:
    """Synchronise demonstrations (robot state, actions, object poses) into one episodes artifact.

    Examples:

      pdx ingest sample_data/demos/demo0.mcap --list-topics

      pdx ingest sample_data/demos/demo*.mcap --extrinsics sample_data/camera/extrinsics.json -o episodes.zarr

      pdx ingest sample_data/demos/demo0.mcap --poses object=sample_data/demos/demo0_poses
      --extrinsics sample_data/camera/extrinsics.json -o demo0.zarr
    """
    if list_topics_:
        for rec in recordings:
            stdout(f"{rec}")
            for t in list_topics(rec):
                stdout(f"  {t.topic:30s} {t.type:34s} {t.count:8d} msgs  {t.rate_hz:8.2f} Hz")
        return
    if output is None:
        raise PdxError("-o/--output: an output path is needed (or use --list-topics)")
    cfg = load_config(config) if config is not None else {}
    topics = _pairs(object_topic, "--object-topic") or cfg.get("object_topic") or {"object": "/object_pose"}
    folders = {n: Path(p) for n, p in _pairs(poses, "--poses").items()}
    if folders and not object_topic and "object_topic" not in cfg:
        topics = {n: t for n, t in topics.items() if n in folders} or {}
    sync = SyncConfig(
        rate_hz=_pick(rate, cfg, "rate", None),
        max_pose_gap_s=float(_pick(max_pose_gap, cfg, "max_pose_gap", _S.max_pose_gap_s)),
        max_speed_m_s=float(_pick(max_speed, cfg, "max_speed", _S.max_speed_m_s)),
        max_angular_speed_rad_s=float(_pick(max_angular_speed, cfg, "max_angular_speed", _S.max_angular_speed_rad_s)),
        rigid_tol=float(_pick(rigid_tol, cfg, "rigid_tol", _S.rigid_tol)),
        min_frames=int(_pick(min_frames, cfg, "min_frames", _S.min_frames)),
    )
    req = IngestRequest(
        recordings=tuple(recordings),
        state_topic=str(_pick(state_topic, cfg, "state_topic", "/joint_states")),
        action_topic=str(_pick(action_topic, cfg, "action_topic", "/joint_commands")),
        object_topics=dict(topics),
        pose_folders=folders,
        extrinsics=extrinsics,
        sync=sync,
        val_fraction=float(_pick(val_fraction, cfg, "val_fraction", 0.2)),
        split_seed=int(_pick(split_seed, cfg, "split_seed", 0)),
        append=append,
        config_file=config,
    )
    outcome = run_ingest(req, output, force=force, progress=say)
    if outcome.up_to_date:
        say(f"{output}: up to date (same inputs and parameters); use --force to rebuild")
        return
    frames = sum(len(e.timestamp) for e in outcome.episodes)
    say(
        f"{len(outcome.episodes)} episode(s), {frames} frames ingested; {outcome.total_episodes} episode(s) in {output}"
    )
