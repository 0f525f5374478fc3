"""Shared test helpers: small synthetic views written to disk, a CLI runner, the README's chain run once."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from filelock import FileLock, Timeout
from typer.testing import CliRunner

from pdx_cli.main import app
from pipelines.geometry.mesh import Mesh
from pipelines.synthetic.shapes import shape_mesh
from pipelines.synthetic.views import SensorModel, default_intrinsics, random_object_pose, render_view

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"

if os.environ.get("PYTEST_XDIST_WORKER"):
    # one thread per worker (and for the pdx processes the tests start): the workers share the cores
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    # and they yield to the README chain, which every test file of the last group waits for: while it runs
    # it keeps one core, the workers share the others (once it is done, the workers are alike again)
    os.nice(10)


def write_view_files(
    folder: Path,
    shape: str = "box",
    kappa: float = 0.25,
    seed: int = 3,
    sensor: SensorModel | None = None,
    size_m: float = 0.12,
) -> dict[str, Path]:
    """Render a view of a test shape and write mesh (at scale 1/kappa), depth PNG, mask, intrinsics."""
    rng = np.random.default_rng(seed)
    mesh = shape_mesh(shape, size_m)
    K = default_intrinsics(320, 240, 300.0)
    view = render_view(mesh, random_object_pose(rng, 0.45), K, sensor or SensorModel(), rng)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {
        "mesh": folder / "mesh.obj",
        "depth": folder / "depth.png",
        "mask": folder / "mask.png",
        "intrinsics": folder / "K.json",
        "rgb": folder / "rgb.png",
    }
    trimesh.Trimesh(mesh.vertices / kappa, mesh.faces, process=False).export(str(paths["mesh"]))
    cv2.imwrite(str(paths["depth"]), np.round(view.depth_m * 1000).astype(np.uint16))
    cv2.imwrite(str(paths["mask"]), view.mask.astype(np.uint8) * 255)
    cv2.imwrite(str(paths["rgb"]), view.rgb)
    paths["intrinsics"].write_text(json.dumps(K.to_json()))
    return paths


def record_relocate(
    out: Path, hand_points: int, object_points: int, scene_cloud: bool = False, exact_poses: bool = False
) -> dict[str, Path]:
    """Two recorded Relocate expert episodes (one validation) and their dataset in ``out``: paths of the episodes,
    the dataset and the exported assets (needs the simulator: call it after ``pytest.importorskip("mujoco")``)."""
    from pipelines.dataset.build import run_build_dataset
    from pipelines.dataset.request import BuildRequest
    from pipelines.sim.export import SAMPLE_ROOT
    from pipelines.sim.record import RecordRequest, run_record
    from pipelines.sim.tracker import TrackerModel

    episodes, assets = out / "relocate.zarr", out / "assets"
    req = RecordRequest(
        "relocate", episodes=2, val_fraction=0.5, scene_cloud=scene_cloud, tracker=TrackerModel(exact=exact_poses)
    )
    rec = run_record(req, episodes, assets)
    dataset = out / "dataset.zarr"
    run_build_dataset(
        BuildRequest(
            episodes=episodes,
            objects=(("Object", rec.assets["Object"]), ("target", rec.assets["target"])),
            hand=rec.assets["hand"],
            hand_root=SAMPLE_ROOT,
            tau_palm=0.05,
            hand_points=hand_points,
            object_points=object_points,
            goals=("target",),
        ),
        dataset,
    )
    return {"episodes": episodes, "dataset": dataset, **rec.assets}


def calibrate_args(p: dict[str, Path], out: Path, *extra: str) -> list[str]:
    return [
        "calibrate",
        "--mesh",
        str(p["mesh"]),
        "--depth",
        str(p["depth"]),
        "--mask",
        str(p["mask"]),
        "--intrinsics",
        str(p["intrinsics"]),
        "-o",
        str(out),
        *extra,
    ]


@pytest.fixture()
def cli():
    runner = CliRunner()

    def invoke(*args: str):
        return runner.invoke(app, list(args), catch_exceptions=False)

    return invoke


@pytest.fixture()
def box_view(tmp_path: Path) -> dict[str, Path]:
    return write_view_files(tmp_path / "box")


def unit_cube() -> Mesh:
    tm = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return Mesh(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64))


def readme_main_command() -> str:
    """The README's first code block: set-up && the pdx command that runs the chain."""
    block = re.search(r"```\n(.*?)\n```", (REPO / "README.md").read_text(), re.S)
    assert block is not None
    command = block.group(1).strip()
    assert command.startswith("bash scripts/setup.sh && ")
    return command.split("&& ", 1)[1]


@dataclass(frozen=True)
class ChainRun:
    """The README's main command as run by :func:`readme_chain`: its output folder and its process."""

    out: Path
    result: subprocess.CompletedProcess[str]


def chain_root(base: Path) -> Path:
    """The folder the test processes share for the README chain: the session's temporary folder, which
    for a pytest-xdist worker is its parent (the workers' own folders sit inside the controller's)."""
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def run_readme_chain(root: Path) -> None:
    """Run the README's main command into ``root/chain/runs`` unless another process did: under a file
    lock, the result (exit status and output) kept in ``root/chain/result.json``."""
    args = shlex.split(readme_main_command())
    assert args[0] == ".venv/bin/pdx"
    record = root / "chain" / "result.json"
    with FileLock(str(root / "chain.lock")):
        if record.is_file():
            return
        args[args.index("--out") + 1] = str(root / "chain" / "runs")
        pdx = Path(sys.executable).with_name("pdx")
        # the timeout guards against a hang; it is not a speed target (benchmarks/ time the steps)
        # one torch thread, as the workers beside it have: a multi-threaded torch job beside busy processes
        # spins its idle threads and slows every process down (docs/sim.md measured it)
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        done = subprocess.run([str(pdx), *args[1:]], cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
        kept = {"args": done.args, "returncode": done.returncode, "stdout": done.stdout, "stderr": done.stderr}
        record.write_text(json.dumps(kept))


@pytest.hookimpl(trylast=True)  # after the tmp_path plugin set up the session folder
def pytest_configure(config: pytest.Config) -> None:
    """On a whole-suite run the README chain starts at once, in the background of the controlling process,
    so that no worker waits for it idle; a run of chosen tests starts it when a test first needs it."""
    whole = config.args_source == pytest.Config.ArgsSource.TESTPATHS and not config.option.collectonly
    if os.environ.get("PYTEST_XDIST_WORKER") or not whole:
        return
    root = config._tmp_path_factory.getbasetemp()  # the controller's folder: the workers' parent
    threading.Thread(target=run_readme_chain, args=(root,), name="readme-chain").start()


# what a test file needs of the README chain, by fixture: its data artifacts (there within its first half
# minute), stage 1 too (within about two minutes), all of it (its trainings and evaluation included)
CHAIN_NEEDS = {"chain_data": 1, "chain_stage1": 2, "readme_chain": 3, "chain_outputs": 3}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Test files in the order of what they need of the README chain (nothing, its data, stage 1, all of it),
    and a file's tests likewise. pytest-xdist hands out whole files in this order (``--no-loadscope-reorder``),
    so the workers are busy while the chain trains."""

    def need(item: pytest.Item) -> int:
        return max((CHAIN_NEEDS.get(f, 0) for f in getattr(item, "fixturenames", ())), default=0)

    file_need: dict[Path, int] = {}
    first: dict[Path, int] = {}
    for i, item in enumerate(items):
        file_need[item.path] = max(file_need.get(item.path, 0), need(item))
        first.setdefault(item.path, i)
    items.sort(key=lambda item: (file_need[item.path], first[item.path], need(item)))


@pytest.fixture(scope="session")
def readme_chain(tmp_path_factory) -> ChainRun:
    """The README's main command, run once per test session as a user runs it (a subprocess from the
    repository root, ``--out`` moved into a temporary folder); every test that needs the sample
    chain's artifacts shares them, whichever process ran it (:func:`run_readme_chain`)."""
    root = chain_root(tmp_path_factory.getbasetemp())
    run_readme_chain(root)
    kept = json.loads((root / "chain" / "result.json").read_text())
    result = subprocess.CompletedProcess(kept["args"], kept["returncode"], kept["stdout"], kept["stderr"])
    return ChainRun(root / "chain" / "runs", result)


def wait_for_chain_artifact(tmp_path_factory, name: str) -> Path:
    """The README chain's output folder as soon as its artifact ``name`` is there (each is renamed into place
    whole), while the chain may still train; runs the chain when no process does."""
    root = chain_root(tmp_path_factory.getbasetemp())
    runs, record = root / "chain" / "runs", root / "chain" / "result.json"
    while not (runs / name).is_dir() and not record.is_file():
        try:
            with FileLock(str(root / "chain.lock"), timeout=0):
                pass  # no process runs it
        except Timeout:  # another process runs it: wait for the artifact
            time.sleep(1)
            continue
        run_readme_chain(root)
    if not (runs / name).is_dir():
        pytest.fail(f"the README chain wrote no {name}: {json.loads(record.read_text())['stderr']}")
    return runs


@pytest.fixture(scope="session")
def chain_data(tmp_path_factory) -> Path:
    """The README chain's folder once its data artifacts are there (``object.zarr``, ``episodes.zarr``,
    ``dataset.zarr``)."""
    return wait_for_chain_artifact(tmp_path_factory, "dataset.zarr")


@pytest.fixture(scope="session")
def chain_stage1(tmp_path_factory) -> Path:
    """The README chain's folder once its stage-1 model (``stage1.zarr``) is there, beside the data."""
    return wait_for_chain_artifact(tmp_path_factory, "stage1.zarr")


@pytest.fixture(scope="session")
def chain_outputs(readme_chain: ChainRun) -> Path:
    """The sample pipeline's artifacts (calibrate, ingest, build-dataset, viz, stage 1, stage 2, eval)."""
    assert readme_chain.result.returncode == 0, readme_chain.result.stderr
    return readme_chain.out
