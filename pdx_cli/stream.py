"""``pdx stream``: live proximity feedback for teleoperation (browser viewer, ZeroMQ frames)."""

from __future__ import annotations

import inspect
import signal
import threading
from typing import Any

from pdx_cli.common import guarded, say
from pdx_cli.options import cli_parameters, command, request_from_cli
from pipelines.dataset.request import SceneOptions
from pipelines.errors import PdxError
from pipelines.step_params import declared, flag_of
from pipelines.stream.request import StreamRequest


def _scene_parameters() -> list[inspect.Parameter]:
    """The scene options of build-dataset, none required here (``--dataset`` may give the scene instead)."""
    out = []
    for p in cli_parameters(SceneOptions):
        if p.default.default is ...:
            p.default.default = None
        out.append(p)
    return out


SCENE_PARAMETERS = _scene_parameters()
SCENE_DEFAULTS = {p.name: p.default.default for p in SCENE_PARAMETERS}
SCENE_FLAGS = {f.name: flag_of(f, p).split()[-1] for f, p, _ in declared(SceneOptions)}


def _scene_options(request: StreamRequest, values: dict[str, Any]) -> SceneOptions | None:
    changed = [k for k, v in values.items() if v != SCENE_DEFAULTS[k]]
    if request.dataset is not None:
        if changed:
            flags = ", ".join(SCENE_FLAGS[k] for k in changed)
            raise PdxError(
                f"{flags}: --dataset gives the scene (hand, objects, samples, regions, sigma, tau); drop one of them"
            )
        return None
    if values["hand"] is None or not values["objects"]:
        return None  # no scene at all: run_stream says what to give
    return request_from_cli(SceneOptions, values)


def _stream(request: StreamRequest, **scene: Any) -> None:
    from pipelines.stream.session import run_stream  # viser, zmq, the hand model: only when streaming

    options = _scene_options(request, scene)
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        summary = run_stream(request, options, stop, progress=say)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    say(("stopped: " if stop.is_set() else "done: ") + summary.line())


# the options come from StreamRequest's declared fields (pipelines/step_params.py), then the scene's
stream = guarded(
    command(
        StreamRequest,
        SCENE_PARAMETERS,
        _stream,
        """Stream live proximity feedback: each joint state of the source is turned into the interaction cloud
    (the featuriser of build-dataset, with the latest object pose), shown in a browser (viser: hand points
    coloured by proximity, object meshes, region bars, phase, pose age) and published on ZeroMQ.

    Examples:

      pdx stream --dataset runs/sample/dataset.zarr --source mcap:sample_data/demos/demo0.mcap

      pdx stream --hand sample_data/hand/hand.urdf --object object=runs/sample/object.zarr
    --extrinsics sample_data/camera/extrinsics.json --source mcap:sample_data/demos/demo0.mcap --loop

      pdx stream --dataset dataset.zarr --source zmq:tcp://*:5555 --publish tcp://*:5556 --port 8080

      pdx stream --dataset dataset.zarr --source mcap:demo.mcap --speed 0 --no-viewer --publish tcp://*:5556
    --exit-at-end
    """,
    )
)
