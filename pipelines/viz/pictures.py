"""Pictures of a dataset: a frame's interaction cloud coloured by proximity, an episode's proximity over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from pipelines.artifacts import DATASET, open_artifact, replace_atomic  # noqa: E402
from pipelines.errors import PdxError  # noqa: E402

C_BASE = np.array([0.20, 0.45, 1.00])  # hand colour far from objects
C_HOT = np.array([1.00, 0.15, 0.10])  # hand colour in contact
C_OBJECT = np.array([0.55, 0.55, 0.55])


def proximity_colours(eta: np.ndarray) -> np.ndarray:
    """The seed's VR feedback colouring: c = c_base + eta (c_hot - c_base), eta in [0, 1] (NaN -> base)."""
    e = np.nan_to_num(np.clip(eta, 0.0, 1.0), nan=0.0)[:, None]
    return C_BASE + e * (C_HOT - C_BASE)


def visualise(dataset: Path, episode: int, frame: int | None, out: Path) -> list[Path]:
    """Write ``episode<E>_frame<F>_cloud.png`` and ``.ply`` and ``episode<E>_proximity.png`` into ``out``."""
    art = open_artifact(dataset, DATASET)
    ends = art.array("meta/episode_ends")[...]
    if not 0 <= episode < len(ends):
        raise PdxError(f"--episode {episode}: {dataset} has episodes 0..{len(ends) - 1}")
    a, b = (0 if episode == 0 else int(ends[episode - 1])), int(ends[episode])
    meta = art.root["meta"].attrs.asdict()
    names = list(meta["region_names"])
    prox = art.array("data/prox")[a:b].astype(np.float64)
    traj = art.array("data/traj")[a:b]
    valid = art.array("data/valid")[a:b].astype(bool)
    t = art.array("data/timestamp")[a:b]
    t = t - t[0]
    palm = np.array([k for k, n in enumerate(names) if n == "palm" or n.startswith("palm.")])
    if frame is None:
        frame = int(np.argmax(np.where(valid, np.nan_to_num(prox[:, palm], nan=0.0).mean(axis=1), -1.0)))
    if not 0 <= frame < b - a:
        raise PdxError(f"--frame {frame}: episode {episode} has frames 0..{b - a - 1}")
    cloud = art.array("data/point_cloud")[a + frame].astype(np.float64)
    eta = art.array("data/hand_eta")[a + frame].astype(np.float64)
    part = art.array("meta/point_part")[...]
    out.mkdir(parents=True, exist_ok=True)  # once everything is read: a damaged dataset leaves no folder
    hand = part >= 0
    colours = np.tile(C_OBJECT, (len(cloud), 1))
    colours[hand] = proximity_colours(eta)
    finite = np.isfinite(cloud).all(axis=1)

    stem = f"episode{episode}_frame{frame}"
    written = []

    def cloud_png(path: Path) -> None:
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
        p, c = cloud[finite], colours[finite]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=c, s=3, depthshade=False)
        span = (p.max(axis=0) - p.min(axis=0)).max() / 2
        mid = (p.max(axis=0) + p.min(axis=0)) / 2
        ax.set(
            xlim=(mid[0] - span, mid[0] + span),
            ylim=(mid[1] - span, mid[1] + span),
            zlim=(mid[2] - span, mid[2] + span),
            xlabel="x (m)",
            ylabel="y (m)",
            zlabel="z (m)",
        )
        ax.set_title(
            f"episode {episode}, frame {frame} (t = {t[frame]:.2f} s): hand coloured by proximity"
            + ("" if valid[frame] else " — object pose invalid"),
            fontsize=9,
        )
        fig.savefig(path, dpi=110, format="png")
        plt.close(fig)

    written.append(replace_atomic(out / f"{stem}_cloud.png", cloud_png))
    written.append(
        replace_atomic(
            out / f"{stem}_cloud.ply",
            lambda p: trimesh.PointCloud(cloud[finite], colors=(colours[finite] * 255).astype(np.uint8)).export(
                str(p), file_type="ply"
            ),
        )
    )

    def proximity_png(path: Path) -> None:
        fig, (ax, ax2) = plt.subplots(
            2,
            1,
            figsize=(10, 2 + 0.25 * len(names)),
            sharex=True,
            layout="constrained",
            gridspec_kw={"height_ratios": [max(3, len(names) // 3), 1]},
        )
        cmap = plt.get_cmap("inferno").with_extremes(bad="0.6")  # invalid frames (proximity unknown) in grey
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 1 / 30  # s per frame (one frame: 30 Hz assumed)
        im = ax.imshow(
            np.ma.masked_invalid(prox.T),
            aspect="auto",
            origin="lower",
            cmap=cmap,
            vmin=0,
            vmax=1,
            extent=(t[0] - dt / 2, t[-1] + dt / 2, -0.5, len(names) - 0.5),
            interpolation="nearest",
        )
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.set_title(f"region proximity, episode {episode} (sigma {art.attrs['sigma']} m)", fontsize=9)
        fig.colorbar(im, ax=[ax, ax2], label="gamma")
        ax2.step(t, traj, where="mid", color="k", label=f"phase (tau {art.attrs['tau_palm']})")
        for i in np.flatnonzero(~valid):
            ax2.axvspan(t[i] - dt / 2, t[i] + dt / 2, color="tab:red", alpha=0.3, lw=0)
        ax2.axvline(t[frame], color="tab:blue", lw=0.8)
        ax2.set(ylim=(-0.1, 1.1), yticks=[0, 1], xlabel="time (s)", xlim=(t[0] - dt / 2, t[-1] + dt / 2))
        ax2.legend(loc="upper right", fontsize=7, title="red: invalid frames", title_fontsize=7)
        fig.savefig(path, dpi=110, format="png")
        plt.close(fig)

    written.append(replace_atomic(out / f"episode{episode}_proximity.png", proximity_png))
    return written
