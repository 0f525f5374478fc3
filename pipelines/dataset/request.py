"""What ``pdx build-dataset`` builds: the inputs and parameters of the dataset step."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipelines.errors import PdxError
from pipelines.geometry.proximity import ProximityConfig


@dataclass(frozen=True)
class BuildRequest:
    """What to build. ``objects`` pairs each tracked object name (None: by position) with its artifact."""

    episodes: Path
    objects: tuple[tuple[str | None, Path], ...]
    hand: Path
    regions: Path | None = None
    sigma_m: float = 0.01
    tau_palm: float = 0.1
    hand_points: int = 512
    object_points: int = 512
    geometry: str = "collision"
    package_dirs: dict[str, Path] = field(default_factory=dict)
    hand_root: str | None = None
    inside_test: bool = True
    seed: int = 0
    workers: int = 1
    zarr_format: int = 3
    goals: tuple[str, ...] = ()  # tracked objects that are goal markers: in the cloud, not in proximity

    def params(self) -> dict[str, Any]:
        return {
            "sigma_m": self.sigma_m,
            "tau_palm": self.tau_palm,
            "hand_points": self.hand_points,
            "object_points": self.object_points,
            "geometry": self.geometry,
            "hand_root": self.hand_root,
            "inside_test": self.inside_test,
            "seed": self.seed,
            "zarr_format": self.zarr_format,
            "cutoff_sigmas": ProximityConfig().cutoff_sigmas,
            "goals": list(self.goals),
        }

    def check(self) -> None:
        if not 0 < self.sigma_m <= 1.0:
            raise PdxError(f"--sigma must be in (0, 1] metres, got {self.sigma_m}")
        if not 0 < self.tau_palm < 1:
            raise PdxError(f"--tau must be in (0, 1), got {self.tau_palm}")
        if self.hand_points < 1 or self.object_points < 1:
            raise PdxError("--hand-points and --object-points must be positive")
        if self.workers < 1:
            raise PdxError(f"--workers must be 1 or more, got {self.workers}")
        if self.zarr_format not in (2, 3):
            raise PdxError(f"--zarr-format must be 2 or 3, got {self.zarr_format}")
        if not self.objects:
            raise PdxError("--object: at least one calibrated object is needed")
