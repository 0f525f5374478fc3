"""Recipes that reproduce the structure of the seed's ablation table and data-scalability figure.

    python scripts/ablation_recipes.py ablation --out runs/ablation [--epochs 60] [--seeds 0 1]
    python scripts/ablation_recipes.py scalability --out runs/scalability [--epochs 60]

Both start from the sample chain (``pdx run sample_data/pipeline.toml --out OUT/chain``, run here
if needed) and use the library, not the shell. ``ablation`` trains, with the tiny presets:
full ProxiDex, w/o Prox (``no-prox``), w/o FDM (stage 1 with ``loss.forward = 0``), w/o IDM (stage 1
with ``loss.inverse = 0``), w/o closed-loop (the full policy evaluated with Dream off), the
backbones (``transformer``, ``unet``) and ``no-pretrain`` (no stage 1: its encoder trained end to end), one policy per
seed, and writes ``OUT/table/table.md`` (mean ± std over seeds). ``scalability`` trains the full
policy on 5, 10, 20, 30, 50 and 100 % of the training episodes (at least one) and plots the
chunk action error against the episode count (``OUT/scalability.png``). Sample-data figures show
that the recipe runs end to end, not what ProxiDex achieves on real data.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from pipelines.artifacts import open_artifact  # noqa: E402
from pipelines.evaluation.compare import compare  # noqa: E402
from pipelines.evaluation.offline import EvalConfig, evaluate_offline  # noqa: E402
from pipelines.learning.config import override  # noqa: E402
from pipelines.learning.stage1 import stage1_preset  # noqa: E402
from pipelines.learning.stage2 import stage2_preset  # noqa: E402
from pipelines.learning.train_stage1 import train_stage1  # noqa: E402
from pipelines.learning.train_stage2 import train_stage2  # noqa: E402
from pipelines.run import run_pipeline  # noqa: E402

SAMPLE = Path(__file__).resolve().parent.parent / "sample_data" / "pipeline.toml"
EVAL = EvalConfig(occlusion_s=[1.0, 2.0, 3.0])


def chain(out: Path) -> Path:
    for result in run_pipeline(SAMPLE, out / "chain", progress=print):
        print(f"[{result.step}] {'up to date' if result.up_to_date else 'written'}")
    return out / "chain"


def policy(
    dataset: Path, stage1: Path | None, out: Path, variant: str, epochs: int, seed: int, fraction: float = 1.0
) -> Path:
    cfg = override(
        stage2_preset("tiny"),
        {"policy.variant": variant, "optim.epochs": epochs, "optim.seed": seed, "optim.episode_fraction": fraction},
    )
    train_stage2(dataset, out, cfg, stage1, "auto", progress=None)
    return out


def ablation(out: Path, epochs: int, seeds: list[int]) -> None:
    c = chain(out)
    dataset = c / "dataset.zarr"
    stage1 = {"full": c / "stage1.zarr"}
    for name, key in (("no_fdm", "loss.forward"), ("no_idm", "loss.inverse")):
        stage1[name] = out / f"stage1_{name}.zarr"
        train_stage1(dataset, stage1[name], override(stage1_preset("tiny"), {key: 0.0}), "auto")
    policies = []
    for seed in seeds:
        for variant in ("proxidex", "no-prox", "transformer", "unet", "no-pretrain"):
            s1 = None if variant == "no-pretrain" else stage1["full"]
            policies.append(policy(dataset, s1, out / f"{variant}_s{seed}.zarr", variant, epochs, seed))
        for name in ("no_fdm", "no_idm"):
            policies.append(
                policy(dataset, stage1[name], out / f"proxidex_{name}_s{seed}.zarr", "proxidex", epochs, seed)
            )
    compare(policies, dataset, out / "table", EVAL, progress=print)
    no_loop = dataclasses.replace(EVAL, dream=False)
    compare(
        [p for p in policies if p.name.startswith("proxidex_s")],
        dataset,
        out / "table_no_closed_loop",
        no_loop,
        progress=print,
    )
    print((out / "table" / "table.md").read_text())
    print((out / "table_no_closed_loop" / "table.md").read_text())


def scalability(out: Path, epochs: int) -> None:
    c = chain(out)
    dataset = c / "dataset.zarr"
    counts, errors = [], []
    for pct in (5, 10, 20, 30, 50, 100):
        p = policy(dataset, c / "stage1.zarr", out / f"proxidex_{pct}pct.zarr", "proxidex", epochs, 0, pct / 100)
        h = evaluate_offline(p, dataset, out / f"eval_{pct}pct.zarr", EVAL).headline
        counts.append(int(open_artifact(p).attrs["train_episodes"]))
        errors.append(h["action_mse"])
        print(f"{pct:3d} % -> {counts[-1]} episodes: action MSE {errors[-1]:.4g}")
    fig, ax = plt.subplots(figsize=(5, 3.2), layout="constrained")
    ax.plot(counts, errors, "o-")
    ax.set(xlabel="training episodes", ylabel="action MSE (chunk)", title="data scalability (sample data)")
    fig.savefig(out / "scalability.png", dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recipe", choices=("ablation", "scalability"))
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.recipe == "ablation":
        ablation(args.out, args.epochs, args.seeds)
    else:
        scalability(args.out, args.epochs)


if __name__ == "__main__":
    main()
