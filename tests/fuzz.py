"""A fuzzer of damaged artifacts: every way a disk, a copy or a hand edit can break a Zarr artifact, fed to
every command that reads it.

The damage, on one array (its chunks or its metadata), one group, or the root:

- ``garbage``, ``truncated``, ``empty``, ``missing``: one chunk that the reader reads replaced by 7 random
  bytes, cut to half its bytes, emptied, or deleted;
- ``metadata-garbled``, ``metadata-missing``: the node's ``zarr.json`` (``.zarray``/``.zgroup`` in Zarr 2)
  cut and ended with bytes that are no JSON, or deleted;
- ``wrong-dtype``, ``wrong-shape``: an array's metadata naming another data type, or one row more;
- ``root-garbled``, ``root-missing``: the same on the artifact's root metadata.

Every case must end as bad input does: exit status 2, one line ``pdx: error: …`` naming the artifact (and
the array or group, where one was damaged), no traceback, and nothing at the output path.

Which chunks a reader reads is measured, not guessed: each reader first runs on the intact artifact with the
store's reads recorded (:func:`probe`); chunk damage is applied only to chunks it read (damage it never
reads cannot change what it does). The suite runs a seeded sample of the cases; ``PDX_FUZZ=all`` runs
every one, ``PDX_FUZZ_SEED`` picks another sample.
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import re
import shutil
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zarr.storage
from typer.testing import CliRunner

from pdx_cli.main import app

CHUNK_DAMAGE = ("garbage", "truncated", "empty", "missing")
ARRAY_METADATA_DAMAGE = ("metadata-garbled", "metadata-missing", "wrong-dtype", "wrong-shape")
GROUP_METADATA_DAMAGE = ("metadata-garbled", "metadata-missing")
ROOT_DAMAGE = ("root-garbled", "root-missing")
_OTHER_DTYPE = {  # Zarr 3 names, Zarr 2 type strings
    **{"float32": "float64", "float64": "float32", "int64": "int32", "int32": "int64", "int16": "int32"},
    **{"int8": "int16", "uint8": "uint16", "uint16": "uint32", "uint32": "uint64", "uint64": "int64", "bool": "uint8"},
    **{
        "<f4": "<f8",
        "<f8": "<f4",
        "<i8": "<i4",
        "<i4": "<i8",
        "|i1": "<i2",
        "|u1": "<u2",
        "<u2": "<u4",
        "<u4": "<u8",
        "<u8": "<i8",
        "|b1": "|u1",
    },
}
_V2_CHUNK = re.compile(r"^\d+(\.\d+)*$")


@dataclass(frozen=True)
class Reader:
    """A command that reads an artifact: ``argv(damaged, output)`` (output: a fresh path it may write).
    ``slow``: its run on the intact artifact takes a minute or more (``pdx eval offline``: its diagnostics),
    so only ``PDX_FUZZ=all`` runs it."""

    name: str
    argv: Callable[[Path, Path], list[str]]
    slow: bool = False


@dataclass(frozen=True)
class Case:
    reader: Reader
    damage: str
    node: str = ""  # the array or group ("" for the root)
    chunk: str = ""  # the chunk's store key, for chunk damage

    def __str__(self) -> str:
        where = self.chunk or self.node or "root"
        return f"{self.reader.name}: {self.damage} {where}"


PER_READER = 2  # cases drawn for each reader in the suite's sampled form


def inspectors() -> list[Reader]:
    """``pdx inspect`` and ``pdx inspect --verify``, which read every kind."""
    return [
        Reader("inspect", lambda a, o: ["inspect", str(a)]),
        Reader("inspect-verify", lambda a, o: ["inspect", str(a), "--verify"]),
    ]


def eval_table() -> list[Reader]:
    """``pdx eval table``, which reads evaluations of both kinds (their metadata and headline figures)."""
    return [Reader("eval-table", lambda a, o: ["eval", "table", str(a), "-o", str(o)])]


def rerun_viz() -> list[Reader]:
    """``pdx viz --rerun`` (datasets, evaluations, sim-evaluations), where the viz extra is installed."""
    if importlib.util.find_spec("rerun") is None:
        return []
    return [Reader("viz-rerun", lambda a, o: ["viz", str(a), "--rerun", str(o.with_suffix(".rrd"))])]


def invoke(argv: list[str]):
    return CliRunner().invoke(app, argv, catch_exceptions=False)


def _owner(key: str) -> str | None:
    """The array a chunk key belongs to (None for metadata keys)."""
    if "/c/" in key:
        return key.split("/c/", 1)[0]
    parent, _, leaf = key.rpartition("/")
    return parent if parent and _V2_CHUNK.match(leaf) else None


@contextmanager
def recorded_reads(root: Path) -> Iterator[set[str]]:
    """The store keys read below ``root`` while the block runs (every zarr read goes through LocalStore.get),
    those that exist: zarr asks for chunks never written too (the DP3 export's image placeholder)."""
    keys: set[str] = set()
    original = zarr.storage.LocalStore.get
    prefix = os.path.realpath(root)

    async def get(self, key, prototype=None, byte_range=None):
        value = await original(self, key, prototype, byte_range)
        where = os.path.realpath(os.path.join(str(self.root), key))
        if value is not None and where.startswith(prefix + os.sep):  # a chunk never written reads as None
            keys.add(os.path.relpath(where, prefix))
        return value

    zarr.storage.LocalStore.get = get
    try:
        yield keys
    finally:
        zarr.storage.LocalStore.get = original


def probe(artifact: Path, reader: Reader, scratch: Path) -> dict[str, list[str]]:
    """The chunks (store keys) of each array that ``reader`` reads from the intact ``artifact``; the reader
    must succeed on it."""
    out = scratch / f"probe-{reader.name}"
    with recorded_reads(artifact) as keys:
        result = invoke(reader.argv(artifact, out))
    assert result.exit_code == 0, f"{reader.name} fails on the intact artifact: {result.output}"
    read: dict[str, list[str]] = {}
    for key in sorted(keys):
        owner = _owner(key)
        if owner is not None:
            read.setdefault(owner, []).append(key)
    shutil.rmtree(out, ignore_errors=True)
    return read


def _metadata_file(artifact: Path, node: str) -> Path:
    folder = artifact / node if node else artifact
    if (folder / "zarr.json").exists():
        return folder / "zarr.json"
    return folder / (".zarray" if (folder / ".zarray").exists() else ".zgroup")


def nodes(artifact: Path) -> tuple[list[str], list[str]]:
    """The artifact's arrays and groups (paths below the root)."""
    arrays, groups = [], []
    for name in ("zarr.json", ".zarray", ".zgroup"):
        for f in artifact.rglob(name):
            node = f.parent.relative_to(artifact).as_posix()
            if node == ".":
                continue
            is_array = name == ".zarray" or (name == "zarr.json" and json.loads(f.read_text())["node_type"] == "array")
            (arrays if is_array else groups).append(node)
    return sorted(arrays), sorted(groups)


def cases(artifact: Path, readers: list[Reader], reads: dict[str, dict[str, list[str]]], rng: random.Random):
    """Every case for ``artifact``: chunk damage on a chunk each reader reads (one chunk an array, chosen by
    ``rng``), metadata damage on every array and group, root damage, for every reader."""
    arrays, groups = nodes(artifact)
    out: list[Case] = []
    for reader in readers:
        for array in arrays:
            read = reads[reader.name].get(array)
            if read:
                chunk = rng.choice(read)
                out += [Case(reader, d, array, chunk) for d in CHUNK_DAMAGE]
            out += [Case(reader, d, array) for d in ARRAY_METADATA_DAMAGE]
        for group in groups:
            out += [Case(reader, d, group) for d in GROUP_METADATA_DAMAGE]
        out += [Case(reader, d) for d in ROOT_DAMAGE]
    return out


def chosen(all_cases: list[Case], per_reader: int, rng: random.Random) -> list[Case]:
    """The cases to run: all of them with ``PDX_FUZZ=all``, else ``per_reader`` drawn for each reader."""
    if full_form():
        return all_cases
    picked = []
    for name in dict.fromkeys(c.reader.name for c in all_cases):
        mine = [c for c in all_cases if c.reader.name == name]
        picked += rng.sample(mine, min(per_reader, len(mine)))
    return picked


def full_form() -> bool:
    return os.environ.get("PDX_FUZZ") == "all"


def fuzz_seed() -> int:
    return int(os.environ.get("PDX_FUZZ_SEED", "0"))


@contextmanager
def damaged(artifact: Path, case: Case, rng: random.Random) -> Iterator[None]:
    """``artifact`` with the case's damage while the block runs; put back as it was after."""
    if case.chunk:
        target = artifact / case.chunk
    elif case.damage.startswith("root"):
        target = _metadata_file(artifact, "")
        if target.name == ".zgroup":  # Zarr 2 keeps the pdx metadata in the root's .zattrs
            target = artifact / (".zattrs" if case.damage == "root-garbled" else ".zgroup")
    else:
        target = _metadata_file(artifact, case.node)
    before = target.read_bytes()
    damage = case.damage.removeprefix("root-").removeprefix("metadata-")
    try:
        if damage == "missing":
            target.unlink()
        elif damage == "garbage":
            target.write_bytes(rng.randbytes(7))
        elif damage == "truncated":
            target.write_bytes(before[: len(before) // 2])
        elif damage == "empty":
            target.write_bytes(b"")
        elif damage == "garbled":
            target.write_bytes(before[: len(before) // 2] + b"\x00\xff garbled")
        else:
            meta = json.loads(before)
            dtype_key = "data_type" if "data_type" in meta else "dtype"
            if damage == "wrong-dtype":
                meta[dtype_key] = _OTHER_DTYPE[meta[dtype_key]]
            else:
                meta["shape"] = [meta["shape"][0] + 1, *meta["shape"][1:]] if meta["shape"] else [1]
            target.write_text(json.dumps(meta))
        yield
    finally:
        target.write_bytes(before)


def check(case: Case, artifact: Path, output: Path, result) -> str | None:
    """Why the case's result is not the one line of bad input (None: it is)."""
    lines = [ln for ln in result.stderr.strip().splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("pdx: error: ")]
    if "Traceback" in result.output or "internal error" in result.output:
        return f"not a one-line error: {result.output.strip()[-400:]}"
    if result.exit_code != 2:
        return f"exit {result.exit_code} (2 expected): {result.output.strip()[-400:]}"
    if len(errors) != 1 or lines[-1] != errors[0]:
        return f"not one error line at the end: {lines[-3:]}"
    if str(artifact) not in errors[0]:
        return f"the error does not name the artifact: {errors[0]}"
    if case.node and case.node not in errors[0]:
        return f"the error does not name '{case.node}': {errors[0]}"
    # the case's folder held nothing before: only a training's resume state may stay (OUT.ckpt, .topk, metrics)
    left = [p.name for p in output.parent.iterdir() if not p.name.endswith((".ckpt", ".metrics.csv", ".topk"))]
    if left:
        return f"left {left} at the output"
    return None


def run_cases(artifact: Path, readers: list[Reader], scratch: Path, per_reader: int) -> list[str]:
    """Run the chosen cases of ``artifact``'s damage against ``readers``; the failures, one line each.

    ``artifact`` is damaged in place (one case at a time, put back after each): pass a copy."""
    rng = random.Random(fuzz_seed())
    if not full_form():
        readers = [r for r in readers if not r.slow]
    reads = {r.name: probe(artifact, r, scratch) for r in readers}
    failures = []
    for k, case in enumerate(chosen(cases(artifact, readers, reads, rng), per_reader, rng)):
        output = scratch / f"case{k}" / "out.zarr"
        output.parent.mkdir(parents=True)
        with damaged(artifact, case, rng), warnings.catch_warnings(record=True) as warned:
            warnings.simplefilter("always")  # a warning is a line on stderr too (pytest would swallow it)
            result = invoke(case.reader.argv(artifact, output))
        problem = check(case, artifact, output, result)
        if problem is None and warned:
            problem = f"a warning besides the error: {warned[0].category.__name__}: {warned[0].message}"
        if problem is not None:
            failures.append(f"{case}: {problem}")
        shutil.rmtree(output.parent, ignore_errors=True)
    return failures
