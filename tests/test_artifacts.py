"""Artifact round trips, digests, atomicity, version checks, up-to-date and --force rules."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from pipelines.artifacts import (
    CALIBRATED_OBJECT,
    ArtifactKind,
    ArtifactWriter,
    artifact_input,
    code_digest,
    file_input,
    open_artifact,
    plan_output,
)
from pipelines.errors import PdxError, StaleArtifact

TOY = ArtifactKind("toy", 2, ("values",))


def _write(
    path: Path, values: np.ndarray, params: dict | None = None, inputs=(), force: bool = False, kind: ArtifactKind = TOY
) -> None:
    plan = plan_output(path, kind, params or {"n": len(values)}, list(inputs), force)
    with ArtifactWriter(plan) as w:
        w.array("values", values, units="m")
        w.array("meta/index", np.arange(len(values)))
        w.group_attrs("meta", names=[f"v{i}" for i in range(len(values))])
        w.attrs(total=float(values.sum()))


def test_round_trip_metadata_and_arrays(tmp_path: Path) -> None:
    src = tmp_path / "in.txt"
    src.write_text("hello")
    out = tmp_path / "a.zarr"
    _write(out, np.array([1.0, 2.0, 3.5]), inputs=[file_input("source", src)])
    art = open_artifact(out, TOY)
    assert art.meta.kind == "toy" and art.meta.schema_version == 2
    assert art.meta.params == {"n": 3}
    assert art.meta.inputs[0].path == str(src)
    assert art.meta.inputs[0].digest == "sha256:2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
    np.testing.assert_array_equal(art.array("values")[...], [1.0, 2.0, 3.5])
    assert art.array("values").attrs["units"] == "m"
    assert art.root["meta"].attrs["names"] == ["v0", "v1", "v2"]
    assert art.attrs["total"] == 6.5
    assert art.meta.created.endswith("+00:00")
    assert art.verify()


def test_digest_is_stable_and_content_sensitive(tmp_path: Path) -> None:
    _write(tmp_path / "a.zarr", np.arange(5.0))
    _write(tmp_path / "b.zarr", np.arange(5.0))
    _write(tmp_path / "c.zarr", np.arange(5.0) + 1e-9)
    da, db, dc = (open_artifact(tmp_path / f"{n}.zarr").meta.digest for n in "abc")
    assert da == db
    assert da != dc


def _slabs(path: Path, order: list[int]) -> None:
    """A toy artifact whose 'values' (10 rows) are written in slabs of 4 rows, in ``order``."""
    with ArtifactWriter(plan_output(path, TOY, {"n": 10}, [])) as w:
        arr = w.create("values", (10, 3), np.float32, (4, 3), units="m")
        for k in order:
            arr[4 * k : 4 * k + 4] = np.arange(30.0).reshape(10, 3)[4 * k : 4 * k + 4]


def test_digest_taken_while_writing_equals_the_read_back_one(tmp_path: Path) -> None:
    _slabs(tmp_path / "in_order.zarr", [0, 1, 2])  # hashed as written
    _slabs(tmp_path / "shuffled.zarr", [2, 0, 1])  # out of order: read back at the end
    a, b = (open_artifact(tmp_path / n) for n in ("in_order.zarr", "shuffled.zarr"))
    assert a.meta.digest == b.meta.digest and a.meta.digest_scheme == 2
    assert a.verify() and b.verify()
    zarr.open_array(str(tmp_path / "in_order.zarr" / "values"), mode="r+")[9, 2] = -1.0
    assert not open_artifact(tmp_path / "in_order.zarr").verify()


@pytest.mark.parametrize("zarr_format", [3, 2])
def test_arrays_written_in_one_pass_equal_arrays_written_one_by_one(tmp_path: Path, zarr_format: int) -> None:
    rng = np.random.default_rng(0)
    tensors = {"w": rng.normal(size=(64, 33)).astype(np.float32), "net/b": np.arange(7), "net/deep/m": np.ones(3, bool)}
    for way in ("one_by_one", "one_pass"):
        with ArtifactWriter(plan_output(tmp_path / f"{way}.zarr", TOY, {"n": 1}, []), zarr_format=zarr_format) as w:
            w.array("values", np.zeros(1))
            if way == "one_pass":
                w.arrays("model/weights", tensors)
            else:
                for name, t in tensors.items():
                    w.array(f"model/weights/{name}", t)
            w.group_attrs("model", note="kept")
    a, b = (open_artifact(tmp_path / f"{way}.zarr") for way in ("one_by_one", "one_pass"))
    assert a.meta.digest == b.meta.digest and b.verify()
    for name, t in tensors.items():
        got = b.array(f"model/weights/{name}")[...]
        assert got.dtype == t.dtype and np.array_equal(got, t)
    assert b.root["model"].attrs["note"] == "kept"
    with (
        pytest.raises(ValueError, match="group 'g' exists already"),
        ArtifactWriter(plan_output(tmp_path / "twice.zarr", TOY, {"n": 1}, [])) as w,
    ):
        w.arrays("g", {"x": np.zeros(2)})
        w.arrays("g", {"y": np.zeros(2)})
    assert not (tmp_path / "twice.zarr").exists()


def test_a_group_read_in_one_pass_names_a_damaged_array(tmp_path: Path) -> None:
    tensors = {"a": np.arange(6.0).reshape(2, 3), "net/b": np.arange(4), "net/s": np.array(2.5)}
    for way in ("fine", "undecodable", "missing"):
        path = tmp_path / f"{way}.zarr"
        with ArtifactWriter(plan_output(path, TOY, {"n": 1}, [])) as w:
            w.array("values", np.zeros(1))
            w.arrays("model", tensors)
        chunk = next(f for f in (path / "model" / "net" / "b").rglob("*") if f.is_file() and f.name != "zarr.json")
        if way == "undecodable":
            chunk.write_bytes(b"\x00" * 5)
        elif way == "missing":
            chunk.unlink()
        art = open_artifact(path)
        if way == "fine":
            got = art.read_group("model")
            assert got.keys() == tensors.keys()
            assert all(np.array_equal(got[k], v) and got[k].dtype == v.dtype for k, v in tensors.items())
            continue
        message = "does not decode" if way == "undecodable" else "lacks 1 of its 1 chunks"
        with pytest.raises(PdxError, match=f"{way}.zarr: array 'model/net/b' {message}"):
            art.read_group("model")


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def test_artifacts_of_the_first_digest_scheme_still_verify(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    _write(out, np.arange(5.0))
    root = zarr.open_group(str(out), mode="r+")
    meta = dict(root.attrs["pdx"])
    assert meta.pop("digest_scheme") == 2
    scheme_2 = meta["digest"]
    # the digest as pdx wrote it before 2026-12-18: each array's values themselves in the one digest
    h = hashlib.sha256(_canonical({k: v for k, v in meta.items() if k not in ("created", "digest")}))
    h.update(_canonical({"total": 10.0}))
    for name in ("meta", "meta/index", "values"):
        member = root[name]
        h.update(name.encode() + b"\0" + _canonical(member.attrs.asdict()))
        if isinstance(member, zarr.Array):
            h.update(f"{member.dtype.str}{tuple(member.shape)}".encode())
            h.update(np.ascontiguousarray(member[...], dtype=member.dtype.newbyteorder("<")).tobytes())
    meta["digest"] = "sha256:" + h.hexdigest()
    root.attrs["pdx"] = meta
    art = open_artifact(out)
    assert art.meta.digest_scheme == 1 and art.meta.digest != scheme_2 and art.verify()
    zarr.open_array(str(out / "values"), mode="r+")[0] = 42.0
    assert not open_artifact(out).verify()


def test_tampered_content_fails_verification(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    _write(out, np.arange(5.0))
    zarr.open_array(str(out / "values"), mode="r+")[0] = 42.0
    assert not open_artifact(out).verify()


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_exception_mid_write_leaves_nothing(tmp_path: Path, exc: type[BaseException]) -> None:
    out = tmp_path / "a.zarr"
    plan = plan_output(out, TOY, {}, [])
    with pytest.raises(exc), ArtifactWriter(plan) as w:
        w.array("values", np.arange(3.0))
        raise exc()
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_failed_replace_keeps_the_old_artifact(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    _write(out, np.arange(3.0))
    before = open_artifact(out).meta.digest
    plan = plan_output(out, TOY, {"n": 9}, [], force=True)
    with pytest.raises(RuntimeError), ArtifactWriter(plan) as w:
        w.array("values", np.arange(9.0))
        raise RuntimeError("crash")
    assert open_artifact(out).meta.digest == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zarr"]


def test_kind_and_version_mismatch_are_one_line_errors(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    _write(out, np.arange(3.0))
    with pytest.raises(PdxError, match=r"expected a 'calibrated-object' artifact, found 'toy'"):
        open_artifact(out, CALIBRATED_OBJECT)
    with pytest.raises(PdxError, match=r"expected 'toy' schema version 3, found version 2"):
        open_artifact(out, ArtifactKind("toy", 3))


def test_not_an_artifact(tmp_path: Path) -> None:
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w")
    with pytest.raises(PdxError, match="not a pdx artifact"):
        open_artifact(tmp_path / "plain.zarr")
    (tmp_path / "dir").mkdir()
    with pytest.raises(PdxError, match="not a Zarr group"):
        open_artifact(tmp_path / "dir")
    with pytest.raises(PdxError, match="no such artifact"):
        open_artifact(tmp_path / "missing.zarr")


def test_missing_required_array_is_reported(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    plan = plan_output(out, CALIBRATED_OBJECT, {}, [])
    with ArtifactWriter(plan) as w:
        w.array("vertices", np.zeros((3, 3)))
    with pytest.raises(PdxError, match="lacks faces"):
        open_artifact(out, CALIBRATED_OBJECT)


def test_up_to_date_exists_and_force(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    _write(out, np.arange(3.0))
    assert plan_output(out, TOY, {"n": 3}, []).up_to_date
    with pytest.raises(PdxError, match=r"stale \(parameters changed: n\); use --force"):
        plan_output(out, TOY, {"n": 4}, [])
    forced = plan_output(out, TOY, {"n": 3}, [], force=True)
    assert not forced.up_to_date and forced.replaces
    _write(out, np.arange(4.0), force=True)
    assert open_artifact(out).meta.params == {"n": 4}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.zarr"]


def test_force_never_replaces_a_foreign_folder(tmp_path: Path) -> None:
    out = tmp_path / "precious"
    out.mkdir()
    (out / "data.txt").write_text("keep me")
    with pytest.raises(PdxError, match="not a pdx artifact"):
        plan_output(out, TOY, {}, [], force=True)
    assert (out / "data.txt").read_text() == "keep me"


def test_lineage_of_artifact_inputs_is_recursive(tmp_path: Path) -> None:
    src = tmp_path / "raw.bin"
    src.write_bytes(b"\x00\x01")
    _write(tmp_path / "first.zarr", np.arange(2.0), inputs=[file_input("raw", src)])
    first = open_artifact(tmp_path / "first.zarr")
    _write(tmp_path / "second.zarr", np.arange(2.0), inputs=[artifact_input("first", first)])
    rec = open_artifact(tmp_path / "second.zarr").meta.inputs[0]
    assert rec.kind == "toy" and rec.digest == first.meta.digest
    assert rec.inputs[0].role == "raw" and rec.inputs[0].digest == first.meta.inputs[0].digest


def test_recipe_depends_on_input_content_not_path(tmp_path: Path) -> None:
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("same")
    b.write_text("same")
    _write(tmp_path / "x.zarr", np.arange(2.0), inputs=[file_input("src", a)])
    assert plan_output(tmp_path / "x.zarr", TOY, {"n": 2}, [file_input("src", b)]).up_to_date
    b.write_text("changed")
    with pytest.raises(PdxError, match=r"input 'src' changed .*b\.txt"):
        plan_output(tmp_path / "x.zarr", TOY, {"n": 2}, [file_input("src", b)])


def test_arrays_must_be_numeric_and_params_json(tmp_path: Path) -> None:
    with (
        pytest.raises(TypeError, match="hold numbers"),
        ArtifactWriter(plan_output(tmp_path / "a.zarr", TOY, {}, [])) as w,
    ):
        w.array("names", np.array(["a", "b"]))
    assert not (tmp_path / "a.zarr").exists()
    with pytest.raises(TypeError):
        plan_output(tmp_path / "b.zarr", TOY, {"bad": object()}, [])
    assert json.loads(json.dumps(plan_output(tmp_path / "c.zarr", TOY, {"p": Path("x").as_posix()}, []).params))


def _rewrite_meta(path: Path, **changes: str) -> None:
    root = zarr.open_group(str(path), mode="r+")
    meta = dict(root.attrs["pdx"])
    meta.update(changes)
    root.attrs["pdx"] = meta


def test_an_artifact_from_another_pdx_version_or_code_is_stale(tmp_path: Path) -> None:
    out = tmp_path / "a.zarr"
    _write(out, np.arange(3.0))
    assert open_artifact(out).meta.code == code_digest()
    assert plan_output(out, TOY, {"n": 3}, []).up_to_date
    _rewrite_meta(out, pdx_version="0.0.0")
    with pytest.raises(PdxError, match=r"a\.zarr: output exists and is stale \(made by pdx 0\.0\.0, this is pdx "):
        plan_output(out, TOY, {"n": 3}, [])
    _write(out, np.arange(3.0), force=True)
    _rewrite_meta(out, code="sha256:" + "0" * 64)
    with pytest.raises(PdxError, match=r"made by other pdx code \(code digest 000000000000, this code "):
        plan_output(out, TOY, {"n": 3}, [])
    with pytest.raises(StaleArtifact) as stale:
        plan_output(out, TOY, {"n": 3}, [])
    assert stale.value.path == out and stale.value.reason.startswith("made by other pdx code")
    with pytest.raises(PdxError, match="output holds a 'toy' artifact, not 'calibrated-object'"):
        plan_output(out, CALIBRATED_OBJECT, {"n": 3}, [])
