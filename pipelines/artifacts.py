"""Versioned Zarr artifacts: kinds, schema versions, atomic writes, checked reads, digests, lineage.

Every pdx step writes exactly one artifact, a Zarr (format 3) group whose root attribute
``pdx`` holds the metadata described in ``docs/artifacts.md``. This module is the one place
where kinds, their schema versions and their required arrays are defined.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import functools
import hashlib
import json
import logging
import os
import re
import shutil
import uuid
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence, Set
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

from pipelines import __version__
from pipelines.errors import PdxError, StaleArtifact, input_error
from pipelines.output_lock import claim_output, release_output, writing

META_KEY = "pdx"
DIGEST_PREFIX = "sha256:"
_READ_SLAB_BYTES = 8 * 2**20


@dataclass(frozen=True)
class ArtifactKind:
    """A kind of artifact, its current schema version and the arrays every instance holds."""

    name: str
    schema_version: int
    required_arrays: tuple[str, ...] = ()


CALIBRATED_OBJECT = ArtifactKind(
    "calibrated-object",
    1,
    ("vertices", "faces", "ratios", "extents_rgbd", "extents_mesh", "views/points_kept", "views/points_removed"),
)

EPISODES = ArtifactKind(
    "episodes",
    1,
    (
        "data/timestamp",
        "data/joint_pos",
        "data/action",
        "data/object_pose",
        "data/pose_valid",
        "meta/episode_ends",
        "meta/split",
    ),
)

DATASET = ArtifactKind(
    "dataset",
    1,
    (
        "data/point_cloud",
        "data/state",
        "data/action",
        "data/object_pose",
        "data/prox",
        "data/hand_eta",
        "data/traj",
        "data/valid",
        "data/timestamp",
        "meta/episode_ends",
        "meta/split",
        "meta/point_part",
        "meta/hand_region",
        "meta/region_sizes",
    ),
)

SCENE_CLOUD = "data/scene_cloud"  # optional in episodes and dataset artifacts: a depth camera's scene cloud
# (T, points, 3) float32, base frame, metres; its attributes say how it was made (sim/scene_camera.py)

STAGE1_MODEL = ArtifactKind("stage1-model", 2, ("meta/point_part", "metrics/epoch"))

POLICY = ArtifactKind("policy", 2, ("meta/point_part", "metrics/epoch", "metrics/val_loss"))

EVALUATION = ArtifactKind("evaluation", 1, ("frames/e_dyn", "frames/mode", "chunks/error_first", "occlusion/deviation"))

SIM_EVALUATION = ArtifactKind(
    "sim-evaluation", 1, ("episodes/success", "episodes/goal_steps", "episodes/env_seed", "occlusion/success")
)

# a simulated task's expert trained by RL (sim/expert_policy.py): its policy and critic, per-iteration metrics
EXPERT_POLICY = ArtifactKind("expert-policy", 1, ("metrics/iteration", "metrics/eval_success_steps"))

DP3_EXPORT = ArtifactKind(
    "dp3-export", 1, ("data/state", "data/action", "data/point_cloud", "data/img", "data/valid", "meta/episode_ends")
)

KINDS: dict[str, ArtifactKind] = {
    k.name: k
    for k in (
        CALIBRATED_OBJECT,
        EPISODES,
        DATASET,
        STAGE1_MODEL,
        POLICY,
        EVALUATION,
        SIM_EVALUATION,
        EXPERT_POLICY,
        DP3_EXPORT,
    )
}


# --------------------------------------------------------------------------- digests


def _canonical_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (a folder: of its files' relative paths and bytes, sorted)."""
    h = hashlib.sha256()
    if path.is_dir():
        for sub in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(sub.relative_to(path).as_posix().encode() + b"\0")
            h.update(bytes.fromhex(file_digest(sub)[len(DIGEST_PREFIX) :]))
    else:
        with path.open("rb") as f:
            for block in iter(lambda: f.read(2**20), b""):
                h.update(block)
    return DIGEST_PREFIX + h.hexdigest()


@functools.cache
def code_digest() -> str:
    """SHA-256 of the installed library's source: every ``pipelines/**/*.py``, relative path and bytes.

    It enters every recipe, so an artifact made by other code (an upgrade, a fix) is stale."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for src in sorted(root.rglob("*.py")):
        h.update(src.relative_to(root).as_posix().encode() + b"\0" + src.read_bytes() + b"\0")
    return DIGEST_PREFIX + h.hexdigest()


def iter_slabs(arr: zarr.Array | CheckedArray) -> Iterator[np.ndarray]:
    """Yield an array's contents in slabs along axis 0, never the whole array at once."""
    if arr.ndim == 0:
        yield np.asarray(arr[...])
        return
    row_bytes = max(1, arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64)))
    step = max(int(arr.chunks[0]), (_READ_SLAB_BYTES // row_bytes) // max(1, arr.chunks[0]) * arr.chunks[0])
    for start in range(0, arr.shape[0], step):
        yield np.asarray(arr[start : start + step])


DIGEST_SCHEME = 2  # 2: each array enters the content digest as the SHA-256 of its values; 1 (artifacts
# written before 2026-12-18, whose metadata names no scheme): the values themselves, array after array


def array_sha256(arr: zarr.Array | CheckedArray) -> bytes:
    """SHA-256 of an array's values (little-endian, C order), read slab by slab."""
    h = hashlib.sha256()
    for slab in iter_slabs(arr):
        h.update(_le_bytes(slab, arr.dtype))
    return h.digest()


def _le_bytes(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """The values' bytes (little-endian, C order) as a flat uint8 array (no copy when they already are)."""
    return np.ascontiguousarray(values, dtype=dtype.newbyteorder("<")).reshape(-1).view(np.uint8)


def _content_digest(
    root: zarr.Group,
    meta: Mapping[str, Any],
    known: Mapping[str, bytes] | None = None,
    read: Callable[[str], Any] | None = None,
    members: Sequence[tuple[str, Any]] | None = None,
) -> str:
    """Digest of an artifact's content: arrays, attributes, and the stable part of its metadata.

    ``created`` and ``digest`` are left out, so the same inputs and parameters give the same digest.
    ``known`` holds array digests (``array_sha256``) computed while the arrays were written; the others
    are read back, through ``read(name)`` when given (an artifact's checked arrays). ``members``: the
    root's ``members(max_depth=None)`` when the caller has listed them already."""
    h = hashlib.sha256()
    stable = {k: v for k, v in meta.items() if k not in ("created", "digest")}
    h.update(_canonical_json(stable))
    root_attrs = {k: v for k, v in root.attrs.asdict().items() if k != META_KEY}
    h.update(_canonical_json(root_attrs))
    scheme = int(meta.get("digest_scheme", 1))
    for name, member in sorted(members if members is not None else root.members(max_depth=None), key=lambda m: m[0]):
        h.update(name.encode() + b"\0")
        h.update(_canonical_json(member.attrs.asdict()))
        if isinstance(member, zarr.Array):
            h.update(f"{member.dtype.str}{tuple(member.shape)}".encode())
            member = read(name) if read is not None else member
            if scheme >= 2:
                h.update(known[name] if known and name in known else array_sha256(member))
            else:
                for slab in iter_slabs(member):
                    h.update(_le_bytes(slab, member.dtype))
    return DIGEST_PREFIX + h.hexdigest()


class SlabArray:
    """An output array written slab by slab (``a[start:stop] = values``): the SHA-256 of its values is
    taken as the slabs arrive, in order from row 0, so that the content digest need not read the array
    back (it does when the writes were not in order or left rows unwritten)."""

    def __init__(self, arr: zarr.Array) -> None:
        self.array = arr
        self._hash = hashlib.sha256()
        self._rows: int | None = 0 if arr.ndim else None  # rows hashed so far; None: not in order

    def __setitem__(self, key: slice, values: Any) -> None:
        values = np.asarray(values, dtype=self.array.dtype)
        self.array[key] = values
        if self._rows is None:
            return
        if isinstance(key, slice) and key.start == self._rows and key.step is None and len(values):
            self._hash.update(_le_bytes(values, self.array.dtype))
            self._rows += len(values)
        else:
            self._rows = None

    def __getitem__(self, key: Any) -> np.ndarray:
        return self.array[key]

    def __getattr__(self, name: str) -> Any:  # shape, dtype, chunks, attrs: the zarr array's
        return getattr(self.array, name)

    def sha256(self) -> bytes | None:
        """The array's ``array_sha256``, or None when the writes did not cover it in order."""
        return self._hash.digest() if self._rows is not None and self._rows == self.array.shape[0] else None


# --------------------------------------------------------------------------- metadata


@dataclass(frozen=True)
class InputRecord:
    """One input of a step: a plain file or folder, or another artifact (with its own lineage)."""

    role: str
    path: str
    digest: str
    kind: str | None = None
    schema_version: int | None = None
    inputs: tuple[InputRecord, ...] = ()

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"role": self.role, "path": self.path, "digest": self.digest}
        if self.kind is not None:
            out.update(kind=self.kind, schema_version=self.schema_version)
            out["inputs"] = [i.to_json() for i in self.inputs]
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> InputRecord:
        return cls(
            role=str(d["role"]),
            path=str(d["path"]),
            digest=str(d["digest"]),
            kind=d.get("kind"),
            schema_version=d.get("schema_version"),
            inputs=tuple(cls.from_json(i) for i in d.get("inputs", ())),
        )


def file_input(role: str, path: Path | str) -> InputRecord:
    """Describe an input file or folder by its path (as given) and content digest."""
    p = Path(path)
    if not p.exists():
        raise input_error(p, "no such file")
    return InputRecord(role=role, path=str(path), digest=file_digest(p))


def artifact_input(role: str, artifact: Artifact) -> InputRecord:
    """Describe an input artifact: kind, version, digest and its own inputs (lineage)."""
    m = artifact.meta
    return InputRecord(
        role=role,
        path=str(artifact.path),
        digest=m.digest,
        kind=m.kind,
        schema_version=m.schema_version,
        inputs=m.inputs,
    )


@dataclass(frozen=True)
class ArtifactMeta:
    """The validated root attribute ``pdx`` of an artifact."""

    kind: str
    schema_version: int
    pdx_version: str
    created: str
    params: dict[str, Any]
    inputs: tuple[InputRecord, ...]
    recipe: str
    digest: str
    code: str = ""  # code_digest() of the library that wrote it ("" before it was recorded)
    digest_scheme: int = 1  # DIGEST_SCHEME of the code that wrote it (1 when the metadata names none)
    layout: dict[str, Any] | None = None  # what was written (:func:`written_layout`; None before 2026-12-19)

    def to_json(self) -> dict[str, Any]:
        scheme = {"digest_scheme": self.digest_scheme} if self.digest_scheme > 1 else {}
        if self.layout is not None:
            scheme["layout"] = self.layout
        return {
            "kind": self.kind,
            "schema_version": self.schema_version,
            "pdx_version": self.pdx_version,
            "code": self.code,
            "created": self.created,
            "params": self.params,
            "inputs": [i.to_json() for i in self.inputs],
            "recipe": self.recipe,
            "digest": self.digest,
            **scheme,
        }

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any], path: Path) -> ArtifactMeta:
        raw = attrs.get(META_KEY)
        if not isinstance(raw, Mapping):
            raise input_error(path, f"not a pdx artifact (no '{META_KEY}' root attribute)")
        missing = [k for k in ("kind", "schema_version", "params", "inputs", "digest") if k not in raw]
        if missing:
            raise input_error(path, f"damaged pdx artifact: metadata lacks {', '.join(missing)}")
        try:
            return cls(
                kind=str(raw["kind"]),
                schema_version=int(raw["schema_version"]),
                pdx_version=str(raw.get("pdx_version", "")),
                created=str(raw.get("created", "")),
                params=dict(raw["params"]),
                inputs=tuple(InputRecord.from_json(i) for i in raw["inputs"]),
                recipe=str(raw.get("recipe", "")),
                digest=str(raw["digest"]),
                code=str(raw.get("code", "")),
                digest_scheme=int(raw.get("digest_scheme", 1)),
                layout=_checked_layout(raw.get("layout")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise input_error(path, f"damaged pdx artifact metadata ({exc})") from None


def written_layout(
    root: zarr.Group, whole: Set[str] = frozenset(), members: Sequence[tuple[str, Any]] | None = None
) -> dict[str, Any]:
    """What a writer leaves in an artifact, recorded in its metadata as ``layout``: every group, every array
    with its dtype, shape and chunks, and whether every chunk of the array was written (then a chunk missing
    from the store is damage, not an all-fill chunk left out; an array created and never filled, such as the
    DP3 export's all-zero image array, has none). A reader compares the Zarr metadata it finds with this before
    it reads a value (:func:`open_artifact`). Arrays named in ``whole`` were written whole (every chunk,
    without listing the store); ``members`` as for :func:`_content_digest`."""
    groups, arrays = [], {}
    for name, member in sorted(members if members is not None else root.members(max_depth=None), key=lambda m: m[0]):
        if isinstance(member, zarr.Array):
            arrays[name] = {
                "dtype": member.dtype.str,
                "shape": list(member.shape),
                "chunks": list(member.chunks),
                "every_chunk": name in whole or _missing_chunks(member) == 0,
            }
        else:
            groups.append(name)
    return {"groups": groups, "arrays": arrays}


def _checked_layout(raw: Any) -> dict[str, Any] | None:
    """A ``layout`` read from metadata, its form checked (TypeError / KeyError when it is not that form)."""
    if raw is None:
        return None
    if not isinstance(raw["groups"], list) or not isinstance(raw["arrays"], Mapping):
        raise TypeError("layout is not {groups: [...], arrays: {...}}")
    for name, spec in raw["arrays"].items():
        if not isinstance(spec, Mapping) or not {"dtype", "shape", "chunks"} <= spec.keys():
            raise TypeError(f"the layout of '{name}' lacks its dtype, shape or chunks")
    return dict(raw)


def _layout_problem(layout: Mapping[str, Any], members: Mapping[str, Any]) -> str | None:
    """The first difference between an artifact's recorded layout and the Zarr metadata found, or None."""
    for name in layout["groups"]:
        if not isinstance(members.get(name), zarr.Group):
            return f"lacks the group '{name}' (its zarr.json is missing or damaged)"
    for name, spec in layout["arrays"].items():
        arr = members.get(name)
        if not isinstance(arr, zarr.Array):
            return f"lacks the array '{name}' (its metadata is missing or damaged)"
        found = {"dtype": arr.dtype.str, "shape": list(arr.shape), "chunks": list(arr.chunks)}
        for key in ("dtype", "shape", "chunks"):
            want = str(spec[key]) if key == "dtype" else [int(n) for n in spec[key]]
            if found[key] != want:
                return f"array '{name}' has {key} {found[key]} in its metadata, but was written with {spec[key]}"
    return None


def recipe_digest(kind: ArtifactKind, params: Mapping[str, Any], inputs: Sequence[InputRecord]) -> str:
    """Digest of what a step was asked to do and by which code: kind, schema version, pdx version,
    code digest, parameters and input digests."""
    key = {
        "kind": kind.name,
        "schema_version": kind.schema_version,
        "pdx_version": __version__,
        "code": code_digest(),
        "params": params,
        "inputs": [(i.role, i.digest) for i in inputs],
    }
    return DIGEST_PREFIX + hashlib.sha256(_canonical_json(key)).hexdigest()


# --------------------------------------------------------------------------- reading


def decode_error(path: Path, name: str, exc: BaseException) -> PdxError:
    """The one line for an array of the artifact at ``path`` whose chunks do not decode."""
    return input_error(path, f"array '{name}' does not decode ({type(exc).__name__}: {exc}); the artifact is damaged")


def missing_chunks_error(path: Path, name: str, missing: int, total: int) -> PdxError:
    """The one line for an array of the artifact at ``path`` that lacks chunks its writer wrote."""
    return input_error(path, f"array '{name}' lacks {missing} of its {total} chunks; the artifact is damaged")


class CheckedArray:
    """An artifact's Zarr array whose reads turn any failure to decode a chunk (whatever the codec: zstd,
    Blosc, raw bytes) into one line naming the artifact and the array. Everything else (``shape``,
    ``dtype``, ``chunks``, ``attrs``) is the Zarr array's."""

    def __init__(self, arr: zarr.Array, path: Path, name: str) -> None:
        self.zarr = arr
        self.path, self.name = path, name

    def _read(self, read: Callable[..., Any], selection: Any) -> np.ndarray:
        try:
            return read(selection)
        except (IndexError, TypeError):  # a selection that does not fit the array: the caller's mistake
            raise
        except Exception as exc:  # the codecs raise many types on damaged chunks
            raise decode_error(self.path, self.name, exc) from None

    def __getitem__(self, selection: Any) -> np.ndarray:
        return self._read(self.zarr.__getitem__, selection)

    def get_orthogonal_selection(self, selection: Any) -> np.ndarray:
        return self._read(self.zarr.get_orthogonal_selection, selection)

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        return np.asarray(self[...], dtype=dtype)

    def __len__(self) -> int:
        return len(self.zarr)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.zarr, name)


def _missing_chunks(arr: zarr.Array) -> int:
    """How many of the array's chunks are absent from the store."""
    return int(arr.nchunks) - int(arr.nchunks_initialized)


@dataclass
class Artifact:
    """An opened, checked artifact (read-only)."""

    path: Path
    root: zarr.Group
    meta: ArtifactMeta
    attrs: dict[str, Any] = field(default_factory=dict)
    members: dict[str, zarr.Array | zarr.Group] = field(default_factory=dict, repr=False, compare=False)
    _opened: dict[str, CheckedArray] = field(default_factory=dict, repr=False, compare=False)

    def array(self, name: str) -> CheckedArray:
        """The array ``name`` (a path such as ``views/points_kept``), lazily read (opened once). Where the
        artifact says every chunk was written, a chunk missing from the store is one line here."""
        if name in self._opened:
            return self._opened[name]
        try:
            member = self.members[name] if name in self.members else self.root[name]
        except KeyError:
            raise input_error(self.path, f"artifact lacks the array '{name}'") from None
        except Exception as exc:
            raise input_error(
                self.path, f"the metadata of '{name}' does not parse ({exc}); the artifact is damaged"
            ) from None
        if not isinstance(member, zarr.Array):
            raise input_error(self.path, f"'{name}' is a group, not an array")
        spec = self.meta.layout["arrays"].get(name, {}) if self.meta.layout is not None else {}
        if spec.get("every_chunk"):
            missing = _missing_chunks(member)
            if missing:
                raise missing_chunks_error(self.path, name, missing, member.nchunks)
        self._opened[name] = CheckedArray(member, self.path, name)
        return self._opened[name]

    def read(self, name: str, selection: Any = slice(None)) -> np.ndarray:
        """The values of ``array(name)[selection]``, as a numpy array."""
        return np.asarray(self.array(name)[selection])

    def read_group(self, group: str) -> dict[str, np.ndarray]:
        """The values of every array below ``group`` (a model's tensors), by path relative to it, read in one
        pass of Zarr's event loop instead of one hand-over each (the counterpart of
        :meth:`ArtifactWriter.arrays`). Checked as :meth:`array` checks: a missing chunk or a chunk that
        does not decode is one line naming the array (the first by path)."""
        prefix = f"{group}/"
        members = self.members or dict(self.root.members(max_depth=None))
        names = sorted(n for n, m in members.items() if isinstance(m, zarr.Array) and n.startswith(prefix))
        layout = self.meta.layout["arrays"] if self.meta.layout is not None else {}

        async def one(name: str) -> Any:
            arr = members[name].async_array
            if layout.get(name, {}).get("every_chunk"):
                missing = arr.nchunks - await arr.nchunks_initialized()
                if missing:
                    return missing_chunks_error(self.path, name, missing, arr.nchunks)
            try:
                return np.asarray(await arr.getitem(slice(None) if arr.ndim else ()))
            except Exception as exc:  # the codecs raise many types on damaged chunks
                return decode_error(self.path, name, exc)

        async def read_all() -> list[Any]:
            return await asyncio.gather(*(one(n) for n in names))

        values = zarr.core.sync.sync(read_all())
        for value in values:
            if isinstance(value, PdxError):
                raise value
        return {n[len(prefix) :]: v for n, v in zip(names, values, strict=True)}

    def arrays(self) -> list[tuple[str, CheckedArray]]:
        """Every array with its path, sorted by path."""
        members = self.members or dict(self.root.members(max_depth=None))
        names = sorted(n for n, m in members.items() if isinstance(m, zarr.Array))
        return [(n, self.array(n)) for n in names]

    def verify(self) -> bool:
        """Recompute the content digest and compare it with the stored one."""
        return _content_digest(self.root, self.meta.to_json(), read=self.array) == self.meta.digest


@dataclass(frozen=True)
class EpisodesOutcome:
    """What a step that writes episodes from other artifacts (an export, a merge) did: its output, whether
    that was up to date already, and how many episodes and frames it wrote."""

    path: Path
    up_to_date: bool
    episodes: int = 0
    frames: int = 0


_NODE_METADATA = ("zarr.json", ".zarray", ".zgroup")


def _members(root: zarr.Group, path: Path) -> dict[str, zarr.Array | zarr.Group]:
    """Every group and array below ``root`` by path; a node whose metadata does not parse is one line naming it."""
    try:
        with warnings.catch_warnings():  # a node without metadata: zarr warns, the layout check says it in one line
            warnings.simplefilter("ignore", zarr.errors.ZarrUserWarning)
            return dict(root.members(max_depth=None))
    except Exception:  # zarr raises JSON, value and type errors for damaged metadata
        pass
    for meta_file in sorted(f for name in _NODE_METADATA for f in path.rglob(name)):
        node = meta_file.parent.relative_to(path).as_posix()
        if node == ".":
            continue
        try:
            zarr.open(store=str(path), path=node, mode="r")
        except Exception as exc:
            raise input_error(
                path, f"the metadata of '{node}' ({meta_file.name}) does not parse ({exc}); the artifact is damaged"
            ) from None
    raise input_error(path, "the artifact's metadata does not parse; the artifact is damaged")


def open_artifact(path: Path | str, expect: ArtifactKind | None = None) -> Artifact:
    """Open an artifact and check its kind and schema version against ``expect``.

    Raises PdxError with one line naming the expected and found kind/version.
    """
    p = Path(path)
    if not p.exists():
        raise input_error(p, "no such artifact")
    try:
        root = zarr.open_group(str(p), mode="r")
    except Exception:  # zarr raises several types for a folder that is not a group
        raise input_error(p, "not a Zarr group (is this a pdx artifact?)") from None
    attrs = root.attrs.asdict()
    meta = ArtifactMeta.from_attrs(attrs, p)
    if expect is not None:
        if meta.kind != expect.name:
            raise input_error(p, f"expected a '{expect.name}' artifact, found '{meta.kind}'")
        if meta.schema_version != expect.schema_version:
            raise input_error(
                p,
                f"expected '{expect.name}' schema version {expect.schema_version}, found version "
                f"{meta.schema_version} (rebuild it with this pdx, {__version__})",
            )
    members = _members(root, p)
    if meta.layout is not None:
        problem = _layout_problem(meta.layout, members)
        if problem is not None:
            raise input_error(p, f"damaged '{meta.kind}' artifact: {problem}")
    kind = KINDS.get(meta.kind)
    if kind is not None and meta.schema_version == kind.schema_version:
        lacking = [a for a in kind.required_arrays if not isinstance(members.get(a), zarr.Array)]
        if lacking:
            raise input_error(p, f"damaged '{meta.kind}' artifact: lacks {', '.join(lacking)}")
    return Artifact(
        path=p, root=root, meta=meta, attrs={k: v for k, v in attrs.items() if k != META_KEY}, members=members
    )


# --------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class OutputPlan:
    """What writing an artifact to ``path`` will do, decided before any work is done."""

    path: Path
    kind: ArtifactKind
    params: dict[str, Any]
    inputs: tuple[InputRecord, ...]
    recipe: str
    up_to_date: bool
    replaces: bool


def _flat(params: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in params.items():
        if isinstance(v, Mapping):
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def stale_reason(
    existing: ArtifactMeta, kind: ArtifactKind, params: Mapping[str, Any], inputs: Sequence[InputRecord], recipe: str
) -> str | None:
    """Why an artifact of ``kind`` is not what this step would write now (None: up to date).

    The first difference found, in order: pdx version, code, schema version, parameters, inputs;
    ``recipe`` is this step's ``recipe_digest`` (the last word when nothing else differs)."""
    if existing.pdx_version != __version__:
        return f"made by pdx {existing.pdx_version or '(unknown)'}, this is pdx {__version__}"
    if existing.code != code_digest():
        return (
            f"made by other pdx code (code digest {existing.code[len(DIGEST_PREFIX) :][:12] or '(none)'}, "
            f"this code {code_digest()[len(DIGEST_PREFIX) :][:12]})"
        )
    if existing.schema_version != kind.schema_version:
        return f"schema version {existing.schema_version}, this pdx writes {kind.schema_version}"
    old, new = _flat(existing.params), _flat(params)
    changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    if changed:
        return "parameters changed: " + ", ".join(changed[:6]) + (" …" if len(changed) > 6 else "")
    before = {i.role: i for i in existing.inputs}
    for i in inputs:
        if i.role not in before or before[i.role].digest != i.digest:
            return f"input '{i.role}' changed ({i.path})"
    if existing.recipe != recipe:
        return "its recipe differs (inputs removed)"
    return None


_log = logging.getLogger(__name__)


def sibling(path: Path, role: str) -> Path:
    """A hidden sibling ``.NAME.ROLE-PID-RANDOM[SUFFIX]`` of ``path``, ``role`` ``tmp`` (being written) or
    ``old`` (moved aside): the names :func:`recover_leftovers` knows. The suffix is kept, since writers
    (images, meshes) choose the format by it."""
    return path.parent / f".{path.name}.{role}-{os.getpid()}-{uuid.uuid4().hex[:8]}{path.suffix}"


def move_into_place(tmp: Path, path: Path) -> None:
    """Rename a finished file or folder ``tmp`` to ``path``. An existing ``path`` is moved aside first and
    removed after, so ``path`` always holds the old or the new version, never half of one."""
    old = None
    if path.exists() or path.is_symlink():
        old = sibling(path, "old")
        os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        if old is not None:
            os.replace(old, path)
        raise
    if old is not None:
        _remove(old)


def replace_atomic(path: Path, write: Callable[[Path], object]) -> Path:
    """Write the file or folder ``path`` through a temporary sibling: ``write(tmp)`` builds it there, then
    :func:`move_into_place`. Whatever fails on the way, the temporary is removed and ``path`` untouched.
    While it writes, ``path`` is claimed (:func:`~pipelines.output_lock.writing`)."""
    with writing(path):
        tmp = sibling(path, "tmp")
        try:
            write(tmp)
            move_into_place(tmp, path)
        finally:
            _remove(tmp)
    return path


_LEFTOVER = re.compile(r"\.(?:tmp|old)-(\d+)-")


def _writer_alive(leftover: Path) -> bool:
    """Whether the process named in a ``.NAME.tmp-PID-…`` / ``.NAME.old-PID-…`` leftover still runs."""
    found = _LEFTOVER.search(leftover.name)
    if found is None:
        return False
    pid = int(found.group(1))
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return pid != os.getpid()


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        p.unlink(missing_ok=True)


def recover_leftovers(path: Path) -> None:
    """Tidy what a killed writer of ``path`` (an artifact or a checkpoint) left (SIGKILL, power loss): its
    temporary folder or file is removed;
    a previous artifact it had moved aside is put back when nothing took its place, else removed. Folders
    of a writer that still runs are left alone. Each action is logged (stderr by default)."""
    dead = []
    for left in sorted(path.parent.glob(f".{path.name}.tmp-*")) + sorted(path.parent.glob(f".{path.name}.old-*")):
        if _writer_alive(left):
            _log.warning("%s: left %s alone: the process that wrote it is still running", path, left)
        else:
            dead.append(left)
    for tmp in (t for t in dead if ".tmp-" in t.name):
        _remove(tmp)
        _log.warning("%s: removed %s, the unfinished output of a run that was killed", path, tmp.name)
    for old in (o for o in dead if ".old-" in o.name):
        if not (path.exists() or path.is_symlink()):
            os.replace(old, path)
            _log.warning("%s: put back the previous artifact (%s) that a killed run had moved aside", path, old.name)
        else:
            _remove(old)
            _log.warning("%s: removed %s, the replaced artifact a killed run had not deleted", path, old.name)


def plan_output(
    path: Path | str,
    kind: ArtifactKind,
    params: Mapping[str, Any],
    inputs: Sequence[InputRecord],
    force: bool = False,
) -> OutputPlan:
    """Check the output path before a step runs.

    - nothing there: the step writes a new artifact;
    - an artifact of the same recipe (kind, version, pdx version and code, parameters, input
      digests): up to date, nothing to do unless ``force``;
    - an artifact of the same kind from other inputs, parameters or code: stale, ``StaleArtifact``
      naming what changed unless ``force``;
    - anything else there: an error unless ``force``; with ``force`` only a pdx artifact is
      replaced (a folder that is not one is never deleted).

    The output is claimed first (:func:`~pipelines.output_lock.claim_output`): while another command
    writes it, this one refuses at once. The claim lasts until the artifact is written (``ArtifactWriter``)
    and is given back at once when the output is up to date or the check fails.
    """
    p = Path(path)
    claim_output(p)  # before anything else: a second writer of the same path refuses here, at once
    try:
        plan = _plan(p, kind, params, inputs, force)
    except BaseException:
        release_output(p)
        raise
    if plan.up_to_date:
        release_output(p)
    return plan


def _plan(
    p: Path, kind: ArtifactKind, params: Mapping[str, Any], inputs: Sequence[InputRecord], force: bool
) -> OutputPlan:
    if p.parent.is_dir():
        recover_leftovers(p)
    params = json.loads(_canonical_json(dict(params)))  # JSON-clean copy; fails early on odd values
    recipe = recipe_digest(kind, params, inputs)
    up_to_date = replaces = False
    if p.exists() or p.is_symlink():
        try:
            existing = open_artifact(p).meta
        except PdxError:
            existing = None
        if existing is None:
            raise input_error(p, "output path exists and is not a pdx artifact; choose another path")
        if not force:
            if existing.kind != kind.name:
                raise input_error(
                    p,
                    f"output holds a '{existing.kind}' artifact, not '{kind.name}'; "
                    "choose another path or use --force to replace it",
                )
            reason = stale_reason(existing, kind, params, inputs, recipe)
            if reason is not None:
                raise StaleArtifact(p, reason)
            up_to_date = True
        replaces = True
    return OutputPlan(p, kind, params, tuple(inputs), recipe, up_to_date, replaces)


class ArtifactWriter:
    """Builds an artifact in a temporary sibling folder and renames it into place on success.

    Use as a context manager; any exception (Ctrl-C included) removes the temporary folder and
    leaves the output path as it was::

        with ArtifactWriter(plan) as w:
            w.array("vertices", v, units="m")
            w.attrs(kappa=0.2)
    """

    def __init__(self, plan: OutputPlan, zarr_format: int = 3) -> None:
        self.plan = plan
        self._tmp = sibling(plan.path, "tmp")
        self._zarr_format = zarr_format
        self.root: zarr.Group | None = None
        self._known: dict[str, bytes] = {}  # array digests taken while writing
        self._slabs: dict[str, SlabArray] = {}

    def __enter__(self) -> ArtifactWriter:
        self.plan.path.parent.mkdir(parents=True, exist_ok=True)
        self.root = zarr.open_group(str(self._tmp), mode="w-", zarr_format=self._zarr_format)
        return self

    def _parent(self, name: str, dtype: np.dtype) -> tuple[zarr.Group, str]:
        """The group that holds array ``name`` (created as needed) and the array's own name."""
        assert self.root is not None, "use ArtifactWriter as a context manager"
        if dtype.kind not in "biuf":
            raise TypeError(f"artifact arrays hold numbers; '{name}' has dtype {dtype}")
        parent, _, leaf = name.rpartition("/")
        return (self.root.require_group(parent) if parent else self.root), leaf

    def array(self, name: str, data: np.ndarray, chunks: tuple[int, ...] | None = None, **attrs: Any) -> None:
        """Write an array at ``name`` (``group/name`` creates the group); ``attrs`` describe it."""
        data = np.asarray(data)
        group, leaf = self._parent(name, data.dtype)
        arr = group.create_array(
            leaf,
            data=data,
            chunks=chunks if chunks is not None else "auto",
            config={"write_empty_chunks": True},
            **self._codecs(zarr.codecs.ZstdCodec(), numcodecs.Zstd()),
        )
        if attrs:
            arr.attrs.update(attrs)
        h = hashlib.sha256(_le_bytes(data, arr.dtype))
        self._known[name] = h.digest()

    def arrays(self, group: str, arrays: Mapping[str, np.ndarray]) -> None:
        """Write many small arrays (a model's tensors, per-epoch metrics) under the new group ``group``, as
        :meth:`array` would one by one, in one pass: Zarr builds them in memory and each object it stores is
        then written as one file, the layout Zarr's local store reads (a third of the time of 422 separate
        array writes, each of which waits on Zarr's I/O thread: docs/training.md)."""
        assert self.root is not None, "use ArtifactWriter as a context manager"
        if group in self.root:
            raise ValueError(f"group '{group}' exists already")
        for name, data in arrays.items():
            if np.asarray(data).dtype.kind not in "biuf":
                raise TypeError(f"artifact arrays hold numbers; '{group}/{name}' has dtype {np.asarray(data).dtype}")
        objects: dict[str, Any] = {}
        codecs = self._codecs(zarr.codecs.ZstdCodec(), numcodecs.Zstd())

        async def build() -> None:  # one event loop for all arrays: no hand-over to Zarr's I/O thread per array
            root = await zarr.api.asynchronous.open_group(
                store=zarr.storage.MemoryStore(objects), mode="w-", zarr_format=self._zarr_format
            )
            groups = {"": root}
            for name, data in arrays.items():
                parent, _, leaf = name.rpartition("/")
                if parent not in groups:
                    groups[parent] = await root.require_group(parent)
                await groups[parent].create_array(
                    leaf, data=np.asarray(data), chunks="auto", config={"write_empty_chunks": True}, **codecs
                )

        asyncio.run(build())
        for name, data in arrays.items():
            data = np.asarray(data)
            self._known[f"{group}/{name}"] = hashlib.sha256(_le_bytes(data, data.dtype)).digest()
        head, _, _ = group.rpartition("/")
        if head:
            self.root.require_group(head)
        for key, value in objects.items():
            path = self._tmp / group / key
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(value.to_bytes())

    def create(
        self, name: str, shape: tuple[int, ...], dtype: Any, chunks: tuple[int, ...], fill_value: Any = 0, **attrs: Any
    ) -> SlabArray:
        """Create an empty array at ``name`` to be filled slab by slab (for outputs larger than memory).

        Compressed with Blosc's LZ4 after a bit shuffle: on build-dataset's clouds as small as zstd at
        level 1 (ratio 2.41 vs 2.42) and 1.9x as fast to write, 3.3x to read (measured, docs/dataset.md);
        Zstandard level 1 in Zarr 2 outputs (:meth:`_codecs`)."""
        group, leaf = self._parent(name, np.dtype(dtype))
        codecs = self._codecs(
            zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), numcodecs.Zstd(level=1)
        )
        arr = group.create_array(  # every chunk is written: zarr's test for all-fill chunks is a pass over the data
            leaf,
            shape=shape,
            dtype=dtype,
            chunks=chunks,
            fill_value=fill_value,
            config={"write_empty_chunks": True},
            **codecs,
        )
        if attrs:
            arr.attrs.update(attrs)
        self._slabs[name] = SlabArray(arr)
        return self._slabs[name]

    def _codecs(self, v3: Any, v2: Any) -> dict[str, Any]:
        """A compressor and a checksum of every chunk: Zarr 3's crc32c codec after the compressor (of the
        stored bytes, checked before they are decompressed), or in Zarr 2 numcodecs' CRC32 filter (of the
        values, checked after decompression: Zarr 2 has no place after the compressor). Without it some
        damage decodes silently: Blosc reads a truncated chunk it stored uncompressed past its end (found by
        tests/fuzz.py; it can also crash), which is why Zarr 2 outputs are Zstandard, never Blosc: Zstandard
        checks a frame's length itself."""
        if self._zarr_format == 3:
            return {"compressors": [v3, zarr.codecs.Crc32cCodec()]}
        return {"compressors": v2, "filters": [numcodecs.CRC32()]}

    def group_attrs(self, group: str, **attrs: Any) -> None:
        """Set JSON attributes on a group (name lists such as ``meta/joint_names``)."""
        assert self.root is not None
        self.root.require_group(group).attrs.update(attrs)

    def attrs(self, **attrs: Any) -> None:
        """Set root attributes besides ``pdx`` (headline figures readable by other programs)."""
        assert self.root is not None
        if META_KEY in attrs:
            raise ValueError(f"'{META_KEY}' is reserved for the artifact metadata")
        self.root.attrs.update(json.loads(_canonical_json(attrs)))

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is not None:
                shutil.rmtree(self._tmp, ignore_errors=True)
                return
            try:
                self._finish()
            except BaseException:
                shutil.rmtree(self._tmp, ignore_errors=True)
                raise
        finally:
            release_output(self.plan.path)

    def _finish(self) -> None:
        assert self.root is not None
        plan = self.plan
        members = list(self.root.members(max_depth=None))
        meta = {
            "kind": plan.kind.name,
            "schema_version": plan.kind.schema_version,
            "pdx_version": __version__,
            "code": code_digest(),
            "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            "params": plan.params,
            "inputs": [i.to_json() for i in plan.inputs],
            "recipe": plan.recipe,
            "digest_scheme": DIGEST_SCHEME,
            "layout": written_layout(self.root, whole=self._known.keys(), members=members),
        }
        known = dict(self._known)
        known.update({n: d for n, a in self._slabs.items() if (d := a.sha256()) is not None})
        meta["digest"] = _content_digest(self.root, meta, known, members=members)
        self.root.attrs[META_KEY] = meta
        # an existing artifact is only replaced with --force on a checked pdx artifact (plan_output)
        move_into_place(self._tmp, self.plan.path)
