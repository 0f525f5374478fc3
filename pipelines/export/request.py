"""``pdx export``'s request: the dataset, the format, and each format's own options (declared once)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path

from pipelines.artifacts import EpisodesOutcome
from pipelines.errors import PdxError
from pipelines.export.dp3 import Dp3Options, run_export_dp3
from pipelines.export.lerobot import LeRobotOptions, run_export_lerobot
from pipelines.step_params import flag_of, param

Progress = Callable[[str], None]
FORMATS = ("dp3", "lerobot")


@dataclass(frozen=True)
class ExportRequest:
    """What to export; the options of the format not chosen must keep their defaults."""

    dataset: Path = param(help="The dataset artifact (from pdx build-dataset).", flag="", recipe=False)
    format: str = param(help=f"Layout: {', '.join(FORMATS)}.", recipe=False)
    dp3: Dp3Options = param(default_factory=Dp3Options, help="DP3's zarr.", key="")
    lerobot: LeRobotOptions = param(default_factory=LeRobotOptions, help="LeRobotDataset v3.0.", key="")

    def check(self) -> None:
        if self.format not in FORMATS:
            raise PdxError(f"--format must be one of {', '.join(FORMATS)}, got '{self.format}'")
        for name in FORMATS:
            if name == self.format:
                continue
            options = getattr(self, name)
            given = [f for f in fields(options) if getattr(options, f.name) != getattr(type(options)(), f.name)]
            if given:
                flag = flag_of(given[0], given[0].metadata["pdx"])
                raise PdxError(f"{flag} is an option of --format {name}, not of --format {self.format}")


def run_export(req: ExportRequest, out: Path, force: bool = False, progress: Progress | None = None) -> EpisodesOutcome:
    """Write ``req.dataset`` in ``req.format``'s layout to ``out``; nothing when it is up to date."""
    req.check()
    if req.format == "dp3":
        return run_export_dp3(req.dataset, req.dp3, out, force, progress)
    return run_export_lerobot(req.dataset, req.lerobot, out, force, progress)
