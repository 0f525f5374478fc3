"""Describe an artifact: metadata, lineage, and every array with layout and statistics."""

from __future__ import annotations

from typing import Any

import numpy as np
import zarr

from pipelines.artifacts import Artifact, CheckedArray, code_digest, iter_slabs


def array_stats(arr: CheckedArray) -> dict[str, Any]:
    """Min, max, mean, std and non-finite count, computed slab by slab (never the whole array)."""
    n = 0
    total = total_sq = 0.0
    lo, hi = np.inf, -np.inf
    nonfinite = 0
    for slab in iter_slabs(arr):
        x = slab.astype(np.float64, copy=False).ravel()
        finite = np.isfinite(x)
        nonfinite += int(x.size - finite.sum())
        x = x[finite]
        if x.size == 0:
            continue
        n += x.size
        total += float(x.sum())
        total_sq += float(np.square(x).sum())
        lo, hi = min(lo, float(x.min())), max(hi, float(x.max()))
    if n == 0:
        return {"count": 0, "nonfinite": nonfinite}
    mean = total / n
    var = max(0.0, total_sq / n - mean * mean)
    return {"count": n, "min": lo, "max": hi, "mean": mean, "std": var**0.5, "nonfinite": nonfinite}


def _codec_names(arr: CheckedArray) -> list[str]:
    codecs = [*arr.filters, arr.serializer, *arr.compressors]
    return [repr(c) for c in codecs if c is not None]


def describe(artifact: Artifact) -> dict[str, Any]:
    """Everything ``pdx inspect --json`` prints: metadata, root attributes, arrays with statistics."""
    arrays = []
    for name, arr in artifact.arrays():
        arrays.append(
            {
                "name": name,
                "shape": list(arr.shape),
                "dtype": str(arr.dtype),
                "chunks": list(arr.chunks),
                "codecs": _codec_names(arr),
                "attrs": arr.attrs.asdict(),
                "stats": array_stats(arr),
            }
        )
    groups = {
        name: g.attrs.asdict()
        for name, g in (artifact.members or dict(artifact.root.members(max_depth=None))).items()
        if isinstance(g, zarr.Group) and g.attrs.asdict()
    }
    return {
        "path": str(artifact.path),
        "pdx": artifact.meta.to_json(),
        "attrs": artifact.attrs,
        "group_attrs": groups,
        "arrays": arrays,
    }


def _fmt_num(x: float) -> str:
    return f"{x:.6g}"


def _short(value: Any, limit: int = 160) -> str:
    """A one-line rendering, cut at ``limit`` characters (``--json`` has everything)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    if isinstance(value, list):
        return f"[{len(value)} items] {text[: limit - 20]}…"
    return text[:limit] + "…"


def _lineage_lines(inputs: list[dict[str, Any]], depth: int) -> list[str]:
    lines = []
    for i in inputs:
        kind = f" [{i['kind']} v{i['schema_version']}]" if i.get("kind") else ""
        lines.append(f"{'  ' * depth}- {i['role']}: {i['path']}{kind} {i['digest'][:19]}")
        lines += _lineage_lines(i.get("inputs", []), depth + 1)
    return lines


_LISTED_PER_GROUP = 24  # a group with more arrays (model weights) is summarised in one line


def render_text(desc: dict[str, Any]) -> str:
    """A human-readable rendering of :func:`describe`'s result."""
    m = desc["pdx"]
    lines = [
        f"{desc['path']}",
        f"  kind       {m['kind']} (schema version {m['schema_version']})",
        f"  created    {m['created']} by pdx {m['pdx_version']}",
        f"  digest     {m['digest']}",
        f"  code       {m.get('code') or '(not recorded)'}"
        + ("" if m.get("code") == code_digest() else "  (not this pdx's code: stale)"),
        "  parameters",
    ]
    lines += [f"    {k} = {_short(v)}" for k, v in sorted(m["params"].items())]
    if desc["attrs"]:
        lines.append("  attributes")
        for k, v in sorted(desc["attrs"].items()):
            lines.append(f"    {k} = {_fmt_num(v) if isinstance(v, float) else _short(v)}")
    for g, attrs in sorted(desc["group_attrs"].items()):
        lines.append(f"  group {g}")
        lines += [f"    {k} = {_short(v)}" for k, v in attrs.items()]
    lines.append("  lineage")
    lines += ["  " + ln for ln in _lineage_lines(m["inputs"], 1)] or ["    (no inputs)"]
    lines.append("  arrays")
    groups: dict[str, list[dict[str, Any]]] = {}
    for a in desc["arrays"]:
        groups.setdefault(a["name"].split("/")[0] if "/" in a["name"] else "", []).append(a)
    for g, members in groups.items():
        if g and len(members) > _LISTED_PER_GROUP:
            values = sum(int(np.prod(a["shape"])) for a in members)
            dtypes = ", ".join(sorted({a["dtype"] for a in members}))
            lines.append(f"    {g}/…  {len(members)} arrays, {values:,} values ({dtypes}); --json lists each")
    for a in desc["arrays"]:
        g = a["name"].split("/")[0] if "/" in a["name"] else ""
        if g and len(groups[g]) > _LISTED_PER_GROUP:
            continue
        s = a["stats"]
        stats = (
            f"min {_fmt_num(s['min'])} max {_fmt_num(s['max'])} mean {_fmt_num(s['mean'])} std {_fmt_num(s['std'])}"
            if s["count"]
            else "empty"
        )
        if s["nonfinite"]:
            stats += f" nonfinite {s['nonfinite']}"
        units = f" [{a['attrs']['units']}]" if "units" in a["attrs"] else ""
        codecs = "+".join(c.split("(")[0] for c in a["codecs"])
        lines.append(
            f"    {a['name']}{units}  {tuple(a['shape'])} {a['dtype']} chunks {tuple(a['chunks'])} {codecs}  {stats}"
        )
    return "\n".join(lines)
