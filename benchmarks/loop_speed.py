"""The benchmark loop's speed: a short stage-1 and stage-2 training and a closed-loop evaluation, end to end.

    python benchmarks/loop_speed.py [--baseline DIR] [--repeat 3] [--episodes 20] [--steps 200] [--batch 10]

Set-up (once, with this tree): 10 Relocate expert demonstrations and their dataset (the parameters of
``benchmarks/sim/relocate.toml``). Then, each ``--repeat`` times and alternating with the ``--baseline``
tree (a checkout of older code, e.g. ``git worktree add /tmp/base COMMIT``) when given, three commands in
child processes, start-up included, each tree on its own artifacts (one tree's models need not load in
the other's code):

- ``pdx train stage1`` at the tiny preset for ``--steps`` optimiser steps of the joint stage (no VAE
  pre-training: ``vae.epochs = 0``, so every timed step runs the encoder, FDM and IDM): steps/s;
- ``pdx train stage2`` (ProxiDex, tiny, the ``policy.*`` settings of each tree's own Relocate benchmark row:
  conditions and planning recipe) on that stage-1 model for ``--steps`` steps: steps/s;
- ``pdx eval sim`` of that policy on ``--episodes`` Relocate episodes (one seed, no occlusion rows, no
  kept frames), planning as the tree's benchmark plans: episodes/s; this tree with ``--batch`` (a baseline
  without the option steps one episode at a time). A policy this short-trained rarely succeeds; the
  figure is the loop's speed.

It prints the CPU model, each run's seconds, the medians and the ratios (this tree / baseline).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from machine import cpu_model

HERE = Path(__file__).resolve().parents[1]


def _pdx(tree: Path, args: list[str], cwd: Path) -> float:
    """Wall seconds of ``pdx ARGS`` run from ``tree``'s sources (one torch thread per process, as the
    benchmark files' trainings have at two jobs)."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "pdx_cli", *args], cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"pdx {' '.join(args)} failed (from {tree}):\n{done.stderr[-2000:]}")
    return wall


def _knows(tree: Path, command: list[str], option: str, cwd: Path) -> bool:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    shown = subprocess.run(
        [sys.executable, "-m", "pdx_cli", *command, "--help"], cwd=cwd, env=env, capture_output=True, text=True
    )
    return option in shown.stdout


def set_up(d: Path, tree: Path) -> None:
    """Demonstrations and dataset for the timed commands."""
    _pdx(
        tree,
        ["sim", "record", "relocate", "-n", "10", "--val-fraction", "0.2", "--assets", "assets", "-o", "rel.zarr"],
        d,
    )
    _pdx(
        tree,
        [
            "build-dataset",
            "rel.zarr",
            "--object",
            "Object=assets/Object.zarr",
            "--object",
            "target=assets/target.zarr",
            "--goal",
            "target",
            "--hand",
            "assets/hand.xml",
            "--hand-root",
            "palm",
            "--tau",
            "0.05",
            "-o",
            "ds.zarr",
        ],
        d,
    )


def _stage1(out: str, steps: int) -> list[str]:
    """``pdx train stage1`` at the tiny preset for ``steps`` optimiser steps of the joint stage."""
    train = ["train", "stage1", "ds.zarr", "--preset", "tiny", "--set", "vae.epochs=0", "--epochs", "1000"]
    return [*train, "--max-steps", str(steps), "-o", out]


def benchmark_policy(tree: Path) -> list[str]:
    """The ``policy.*`` settings of the ProxiDex row of ``tree``'s own ``benchmarks/sim/relocate.toml`` (its
    conditions and planning recipe), as ``--set`` options: each tree trains and plans as its benchmark does."""
    with open(tree / "benchmarks" / "sim" / "relocate.toml", "rb") as f:
        rows = tomllib.load(f)["train-stage2"]
    row = next(r for r in rows if r["output"] == "relocate-proxidex.zarr")
    text = {True: "true", False: "false"}
    return [
        opt
        for k, v in row.get("set", {}).items()
        if k.startswith("policy.")
        for opt in ("--set", f"{k}={text.get(v, v) if isinstance(v, bool) else v}")
    ]


def _stage2(tree: Path, stage1: str, out: str, steps: int) -> list[str]:
    """``pdx train stage2`` of the benchmark's ProxiDex row (tiny, the row's policy settings)."""
    train = ["train", "stage2", "ds.zarr", "--stage1", stage1, "--preset", "tiny", *benchmark_policy(tree)]
    return [*train, "--epochs", "1000", "--max-steps", str(steps), "-o", out]


def timed(d: Path, tree: Path, steps: int, episodes: int, batch: int | None, tag: str) -> dict[str, float]:
    """One run of the three timed commands from ``tree``, into the fresh folder ``tag`` (a folder of its own
    for each run: no stage-1 training finds a VAE pre-training of another run's to share)."""
    (d / tag).mkdir()
    s1 = _pdx(tree, _stage1(f"{tag}/t1.zarr", steps), d)
    s2 = _pdx(tree, _stage2(tree, f"{tag}/t1.zarr", f"{tag}/t2.zarr", steps), d)
    extra = ["--batch", str(batch)] if batch is not None else []
    evaluation = ["eval", "sim", f"{tag}/t2.zarr", "--task", "relocate", "--episodes", str(episodes), "--seeds", "0"]
    ev = _pdx(tree, [*evaluation, "--occlusion-episodes", "0", "--frames", "0", *extra, "-o", f"{tag}/e.zarr"], d)
    attrs = json.loads((d / tag / "e.zarr" / "zarr.json").read_text())["attributes"]
    return {
        "stage1": steps / s1,
        "stage2": steps / s2,
        "eval": episodes / ev,
        "success": attrs["success_mean"],
        "s": (s1, s2, ev),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, help="a checkout of older code to compare with, run alternately")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--batch", type=int, default=10)
    ap.add_argument("--work", type=Path, help="a folder for the data (default: a temporary one)")
    args = ap.parse_args()
    d = args.work or Path(tempfile.mkdtemp(prefix="pdx-loop-"))
    d.mkdir(parents=True, exist_ok=True)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; data in {d}")
    if not (d / "ds.zarr").exists():
        set_up(d, HERE)
    trees = {"this": HERE} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    batch = {name: args.batch if _knows(t, ["eval", "sim"], "--batch", d) else None for name, t in trees.items()}
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
    for r in range(args.repeat):
        for name, tree in trees.items():
            out = timed(d, tree, args.steps, args.episodes, batch[name], f"run{r}-{name}-{time.time_ns()}")
            runs[name].append(out)
            s1, s2, ev = out["s"]
            print(
                f"run {r + 1} {name}: stage 1 {s1:.1f} s, stage 2 {s2:.1f} s, eval {ev:.1f} s "
                f"(success {out['success']:.0%})",
                flush=True,
            )
    med = {
        name: {k: statistics.median(x[k] for x in rs) for k in ("stage1", "stage2", "eval")}
        for name, rs in runs.items()
    }
    for name, m in med.items():
        print(
            f"{name} (batch {batch[name] or 1}): stage 1 {m['stage1']:.2f} steps/s, "
            f"stage 2 {m['stage2']:.2f} steps/s, eval {m['eval']:.3f} episodes/s"
        )
    if "baseline" in med:
        ratio = {k: med["this"][k] / med["baseline"][k] for k in ("stage1", "stage2", "eval")}
        print(
            f"this / baseline: stage 1 {ratio['stage1']:.2f}x, stage 2 {ratio['stage2']:.2f}x, "
            f"eval {ratio['eval']:.2f}x"
        )


if __name__ == "__main__":
    main()
