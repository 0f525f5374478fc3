"""Every consumer over the degenerate-data corpus (tests/corpus.py): nothing crashes, nothing warns, and
where a figure does not apply the headline holds null and the report says why."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import SAMPLE
from corpus import SHORTER_THAN_T, SHORTER_THAN_TO, make_corpus, one_region_file

from pipelines.artifacts import open_artifact
from pipelines.dataset.build import relabel
from pipelines.geometry.hand_model import load_hand
from pipelines.run import run_pipeline
from pipelines.viz.pictures import visualise

HAND = SAMPLE / "hand" / "hand.urdf"
_QUICK = '{ "optim.epochs" = 2, "vae.epochs" = 1, "optim.max_steps" = 6 }'
_QUICK2 = (
    '{ "optim.epochs" = 1, "optim.max_steps" = 4, "policy.state_condition" = true, "policy.geometry_condition" = true }'
)


def _pipeline(folder: Path, chain: Path, episodes: Path, name: str, regions: Path | None = None) -> Path:
    """A pipeline file over a corpus variant: build-dataset, viz, both trainings (a few steps), eval."""
    obj = chain / "object.zarr"
    tracked = json.loads(json.dumps(open_artifact(episodes).root["meta"].attrs["object_names"]))
    objects = ", ".join(f'{n} = "{obj}"' for n in tracked)
    text = f"""
[build-dataset]
episodes = "{episodes}"
objects = {{ {objects} }}
hand = "{HAND}"
{f'regions = "{regions}"' if regions else ""}
output = "{name}-dataset.zarr"

[viz]
dataset = "{name}-dataset.zarr"
episode = 0
output = "{name}-viz"

[train-stage1]
dataset = "{name}-dataset.zarr"
preset = "tiny"
set = {_QUICK}
output = "{name}-stage1.zarr"

[train-stage2]
dataset = "{name}-dataset.zarr"
stage1 = "{name}-stage1.zarr"
preset = "tiny"
set = {_QUICK2}
output = "{name}-policy.zarr"

[eval]
policy = "{name}-policy.zarr"
dataset = "{name}-dataset.zarr"
occlusion = [0.5]
output = "{name}-eval.zarr"
"""
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="session")
def corpus_runs(chain_data: Path, tmp_path_factory) -> dict[str, Path]:
    """``pdx run`` over each corpus variant (the one-region hand on ``mixed``), with warnings as errors."""
    folder = tmp_path_factory.mktemp("corpus")
    episodes = make_corpus(chain_data, folder)
    links = sorted(load_hand(HAND).meshes)
    variants = {
        "mixed": (episodes["mixed"], None),
        "one-val-frame": (episodes["one-val-frame"], None),
        "one-region": (episodes["mixed"], one_region_file(links, folder)),
    }
    out = folder / "runs"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name, (eps, regions) in variants.items():
            steps = [r.step for r in run_pipeline(_pipeline(folder, chain_data, eps, name, regions), out)]
            assert steps == ["build-dataset", "viz", "train-stage1", "train-stage2", "eval"]
    return {name: out for name in variants}


def _episode_slices(art) -> list[slice]:
    ends = np.concatenate([[0], art.array("meta/episode_ends")[...]])
    return [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:], strict=True)]


def test_build_dataset_over_the_corpus(corpus_runs: dict[str, Path]) -> None:
    art = open_artifact(corpus_runs["mixed"] / "mixed-dataset.zarr")
    eps = _episode_slices(art)
    assert [e.stop - e.start for e in eps][2:4] == [SHORTER_THAN_T, SHORTER_THAN_TO]
    valid, traj = art.array("data/valid")[...].astype(bool), art.array("data/traj")[...]
    assert not valid[eps[4]].any(), "an episode with every pose invalid has no valid frame"
    assert not traj[eps[0]].any(), "the object 1 m away: no contact"
    assert traj[eps[1]][0] == 1, "cut at contact: contact from the first frame"
    part = art.array("meta/point_part")[...]
    cloud = art.array("data/point_cloud")[eps[5]]
    spare = part == 1
    assert np.isnan(cloud[:, spare]).all() and np.isfinite(cloud[:, part == 0]).all()
    one = open_artifact(corpus_runs["one-region"] / "one-region-dataset.zarr")
    assert one.root["meta"].attrs["region_names"] == ["palm"] and one.array("data/prox").shape[1] == 1


def test_label_over_the_corpus(corpus_runs: dict[str, Path], tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("mixed", "one-region"):
            out = tmp_path / f"{name}-relabelled.zarr"
            relabel(corpus_runs[name] / f"{name}-dataset.zarr", 0.99, out)
            assert not open_artifact(out).array("data/traj")[...].any()


def test_viz_over_the_corpus(corpus_runs: dict[str, Path], tmp_path: Path) -> None:
    ds = corpus_runs["mixed"] / "mixed-dataset.zarr"
    assert (corpus_runs["mixed"] / "mixed-viz" / "episode0_proximity.png").is_file()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for episode in (3, 4, 5):  # shorter than T_o, every pose invalid, spare never tracked
            files = visualise(ds, episode, None, tmp_path / f"e{episode}")
            assert files and all(f.is_file() for f in files)


def test_trainings_over_the_corpus(corpus_runs: dict[str, Path]) -> None:
    for name, out in corpus_runs.items():
        for kind in ("stage1", "policy"):
            attrs = open_artifact(out / f"{name}-{kind}.zarr").attrs
            assert attrs["epochs"] >= 1, (name, kind)
            figures = {k: v for k, v in attrs.items() if k.startswith("val_")}
            assert figures and all(v is None or math.isfinite(v) for v in figures.values()), (name, kind, figures)


def test_eval_over_the_corpus(corpus_runs: dict[str, Path]) -> None:
    mixed = open_artifact(corpus_runs["mixed"] / "mixed-eval.zarr").attrs
    assert mixed["episodes"] == 2 and math.isfinite(mixed["action_mse"])
    assert mixed["occlusion"] and all(row["episodes"] == 1 for row in mixed["occlusion"])  # one has no onset
    one = open_artifact(corpus_runs["one-val-frame"] / "one-val-frame-eval.zarr").attrs
    assert one["episodes"] == 1 and one["frames"] == 1
    report = (corpus_runs["one-val-frame"] / "one-val-frame-eval_report" / "report.md").read_text()
    assert "action" in report
