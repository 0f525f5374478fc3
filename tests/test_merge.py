"""Sharded builds (``build-dataset --shard I/N``) and ``pdx merge``: the merge of every shard is the single build."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import zarr
from conftest import SAMPLE
from test_cli_calibrate import _one_line_error


def _arrays(group: zarr.Group, prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, member in group.members():
        if isinstance(member, zarr.Group):
            out.update(_arrays(member, prefix + name + "/"))
        else:
            out[prefix + name] = member[...]
    return out


def _build(cli, chain: Path, out: Path, *extra: str, hand: Path = SAMPLE / "hand" / "hand.urdf"):
    args = ("build-dataset", str(chain / "episodes.zarr"), "--object", str(chain / "object.zarr"), "--hand", str(hand))
    return cli(*args, *extra, "-o", str(out))


def test_merged_shards_equal_the_single_build(cli, chain_data: Path, tmp_path: Path) -> None:
    shards = [tmp_path / f"shard{i}.zarr" for i in range(3)]
    for i, shard in enumerate(shards):
        r = _build(cli, chain_data, shard, "--shard", f"{i}/3")
        assert r.exit_code == 0, r.output
    assert zarr.open_group(str(shards[0]), mode="r")["meta/source_episode"][:].tolist() == [0, 3]  # of 4
    merged = tmp_path / "merged.zarr"
    r = cli("merge", str(shards[2]), str(shards[0]), str(shards[1]), "-o", str(merged))  # any order
    assert r.exit_code == 0, r.output
    single = zarr.open_group(str(chain_data / "dataset.zarr"), mode="r")
    joined = zarr.open_group(str(merged), mode="r")
    a, b = _arrays(single), _arrays(joined)
    assert sorted(a) == sorted(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert single["meta"].attrs.asdict() == joined["meta"].attrs.asdict()
    plain = {k: v for k, v in single.attrs.asdict().items() if k != "pdx"}
    assert plain == {k: v for k, v in joined.attrs.asdict().items() if k != "pdx"}
    assert single.attrs["pdx"]["params"] == joined.attrs["pdx"]["params"]  # the recipe of the single build
    roles = [i["role"] for i in joined.attrs["pdx"]["inputs"]]
    assert roles == ["part[0]", "part[1]", "part[2]"]  # the lineage keeps every shard
    again = cli("merge", str(shards[2]), str(shards[0]), str(shards[1]), "-o", str(merged))
    assert again.exit_code == 0 and "up to date" in again.stderr


def test_shard_and_merge_bad_input(cli, chain_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.zarr"
    for spec, fragment in (("3/3", "0..2"), ("a/b", "expected I/N"), ("1", "expected I/N"), ("5/8", "has no episodes")):
        _one_line_error(_build(cli, chain_data, out, "--shard", spec), "--shard", fragment)
        assert not out.exists()
    part0, part1 = tmp_path / "p0.zarr", tmp_path / "p1.zarr"
    assert _build(cli, chain_data, part0, "--shard", "0/2").exit_code == 0
    assert _build(cli, chain_data, part1, "--shard", "1/2", "--sigma", "0.02").exit_code == 0
    _one_line_error(cli("merge", str(part0), str(part1), "-o", str(out)), "p1.zarr", "other parameters", "sigma_m")
    hand = tmp_path / "hand"
    shutil.copytree(SAMPLE / "hand", hand)
    (hand / "hand.urdf").write_text((hand / "hand.urdf").read_text() + "<!-- another hand -->\n")
    assert _build(cli, chain_data, part1, "--shard", "1/2", "--force", hand=hand / "hand.urdf").exit_code == 0
    _one_line_error(cli("merge", str(part0), str(part1), "-o", str(out)), "p1.zarr", "another hand", "hand")
    _one_line_error(cli("merge", str(part0), str(part0), "-o", str(out)), "p0.zarr", "a shard twice")
    _one_line_error(cli("merge", str(part0), "-o", str(out)), "two or more")
    _one_line_error(
        cli("merge", str(part0), str(chain_data / "episodes.zarr"), "-o", str(out)),
        "episodes.zarr",
        "expected a 'dataset' artifact",
    )
    assert not out.exists()
