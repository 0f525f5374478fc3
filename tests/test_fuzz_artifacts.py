"""Damaged artifacts of every kind the README chain makes, read by every command that reads them: one line of
bad input each time (tests/fuzz.py says how the cases are made and chosen; ``PDX_FUZZ=all`` runs them all).
The sim-evaluation kind is fuzzed beside its own fixture, in tests/test_sim.py."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from fuzz import PER_READER, Reader, eval_table, inspectors, rerun_viz, run_cases

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "sample_data"
HAND = SAMPLE / "hand" / "hand.urdf"
DEMO = SAMPLE / "demos" / "demo0.mcap"
EXTRINSICS = SAMPLE / "camera" / "extrinsics.json"
TINY = ("--preset", "tiny", "--epochs", "1", "--max-steps", "2")


def readers(kind: str, chain: Path) -> list[Reader]:
    """Every command that reads an artifact of ``kind``, the other inputs taken from the README chain."""
    ds, obj, s1, pol = (str(chain / n) for n in ("dataset.zarr", "object.zarr", "stage1.zarr", "policy.zarr"))
    episodes = str(chain / "episodes.zarr")
    stream = ["--source", f"mcap:{DEMO}", "--speed", "0", "--no-viewer", "--exit-at-end", "--publish"]
    table: dict[str, list[Reader]] = {
        "calibrated-object": [
            Reader(
                "build-dataset",
                lambda a, o: ["build-dataset", episodes, "--object", str(a), "--hand", str(HAND), "-o", str(o)],
            ),
            Reader(
                "stream",
                lambda a, o: ["stream", "--hand", str(HAND), "--object", f"object={a}", *stream, f"ipc://@{o}"],
            ),
        ],
        "episodes": [
            Reader(
                "ingest-append",
                lambda a, o: ["ingest", str(DEMO), "--extrinsics", str(EXTRINSICS), "--append", str(a), "-o", str(o)],
            ),
            Reader(
                "build-dataset",
                lambda a, o: ["build-dataset", str(a), "--object", obj, "--hand", str(HAND), "-o", str(o)],
            ),
        ],
        "dataset": [
            Reader("label", lambda a, o: ["label", str(a), "--tau", "0.2", "-o", str(o)]),
            Reader("train-stage1", lambda a, o: ["train", "stage1", str(a), *TINY, "-o", str(o)]),
            Reader("train-stage2", lambda a, o: ["train", "stage2", str(a), "--stage1", s1, *TINY, "-o", str(o)]),
            Reader(
                "eval-offline",
                lambda a, o: ["eval", "offline", pol, str(a), "-o", str(o), "--occlusion", "1"],
                slow=True,
            ),
            Reader("export-dp3", lambda a, o: ["export", str(a), "--format", "dp3", "-o", str(o)]),
            Reader("export-lerobot", lambda a, o: ["export", str(a), "--format", "lerobot", "-o", str(o)]),
            Reader("viz", lambda a, o: ["viz", str(a), "--episode", "0", "--out", str(o)]),
            Reader("stream", lambda a, o: ["stream", "--dataset", str(a), *stream, f"ipc://@{o}"]),
            *rerun_viz(),
        ],
        "stage1-model": [
            Reader("train-stage2", lambda a, o: ["train", "stage2", ds, "--stage1", str(a), *TINY, "-o", str(o)]),
        ],
        "policy": [
            Reader(
                "eval-offline",
                lambda a, o: ["eval", "offline", str(a), ds, "-o", str(o), "--occlusion", "1"],
                slow=True,
            ),
        ],
        "evaluation": [*eval_table(), *rerun_viz()],
        "dp3-export": [],
        "dataset-shard": [  # shard 0 of a two-shard build, merged with shard 1
            Reader("merge", lambda a, o: ["merge", str(a), str(chain / "shard1.zarr"), "-o", str(o)]),
        ],
    }
    return table[kind] + ([] if kind == "dataset-shard" else inspectors())


ARTIFACTS = {
    "calibrated-object": "object.zarr",
    "episodes": "episodes.zarr",
    "dataset": "dataset.zarr",
    "stage1-model": "stage1.zarr",
    "policy": "policy.zarr",
    "evaluation": "eval.zarr",
    "dp3-export": "dp3.zarr",
    "dataset-shard": "shard0.zarr",
}


@pytest.fixture(scope="module")
def chain(chain_outputs: Path, tmp_path_factory) -> Path:
    """The README chain's artifacts, with a DP3 export of its dataset and a two-shard build of its episodes."""
    from pipelines.dataset.build import BuildRequest, run_build_dataset
    from pipelines.export.dp3 import Dp3Options, run_export_dp3

    folder = tmp_path_factory.mktemp("fuzz-chain")
    for name in ("dataset.zarr", "object.zarr", "stage1.zarr", "policy.zarr", "episodes.zarr", "eval.zarr"):
        (folder / name).symlink_to(chain_outputs / name)
    run_export_dp3(chain_outputs / "dataset.zarr", Dp3Options(), folder / "dp3.zarr")
    for k in (0, 1):
        req = BuildRequest(
            episodes=chain_outputs / "episodes.zarr",
            objects=((None, chain_outputs / "object.zarr"),),
            hand=HAND,
            shard=f"{k}/2",
        )
        run_build_dataset(req, folder / f"shard{k}.zarr")
    return folder


@pytest.mark.parametrize("kind", list(ARTIFACTS))
def test_damaged_artifacts_are_one_line_for_every_reader(kind: str, chain: Path, tmp_path: Path) -> None:
    copy = tmp_path / ARTIFACTS[kind]  # damaged in place, one case at a time
    shutil.copytree(chain / ARTIFACTS[kind], copy)
    failures = run_cases(copy, readers(kind, chain), tmp_path / "scratch", PER_READER)
    assert not failures, "\n".join(failures)
