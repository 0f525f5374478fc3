"""What ``pdx build-dataset`` builds: the inputs and parameters of the dataset step, declared once
(:mod:`pipelines.step_params`: the CLI options, the pipeline-file keys and the recipe come from here)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipelines.errors import PdxError
from pipelines.geometry.proximity import ProximityConfig
from pipelines.step_params import INPUT, OUTPUT, param, recipe_params

Objects = tuple[tuple[str | None, Path], ...]


def objects_from_cli(values: list[str]) -> Objects:
    """``--object PATH`` (by position) or ``--object NAME=PATH`` (a path that exists is taken whole)."""
    out = []
    for v in values:
        name, sep, path = v.partition("=")
        out.append((name, Path(path)) if sep and not Path(v).exists() else (None, Path(v)))
    return tuple(out)


def objects_from_file(value: Any, resolve: Callable[[str], Path]) -> Objects:
    """A list of artifacts (by position) or a table NAME = artifact."""
    if isinstance(value, dict) and all(isinstance(v, str) for v in value.values()):
        return tuple((str(n), resolve(p)) for n, p in value.items())
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return tuple((None, resolve(p)) for p in value)
    raise TypeError("a list of paths or a table NAME = path")


@dataclass(frozen=True, kw_only=True)
class SceneOptions:
    """How the per-frame featuriser sees a scene, shared by ``pdx build-dataset`` and ``pdx stream``: the hand
    model and its samples, the calibrated objects (``objects`` pairs each tracked object name, None: by
    position, with its artifact), the regions, sigma and tau."""

    objects: Objects = param(
        help="Calibrated-object artifact per tracked object, in the episodes' order or as NAME=PATH "
        "(pipeline files: a list, or a table NAME = artifact).",
        flag="--object",
        key="objects",
        relative_to=OUTPUT,
        recipe=False,
        cli=objects_from_cli,
        cli_type=list[str],
        file=objects_from_file,
    )
    hand: Path = param(help="Hand model (URDF or MJCF).", relative_to=INPUT, recipe=False)
    regions: Path | None = param(
        None,
        help="Regions file (YAML: region -> links); default: derived from the link tree (palm + one region per link).",
        relative_to=INPUT,
        recipe=False,
    )
    sigma_m: float = param(0.01, help="Proximity kernel width sigma, metres.", flag="--sigma")
    tau_palm: float = param(0.1, help="Phase threshold on the palm proximity.", flag="--tau")
    hand_points: int = param(512, help="Surface samples on the hand.")
    object_points: int = param(512, help="Surface samples per object.")
    geometry: str = param("collision", help="Hand link geometry to sample: collision or visual.")
    package_dirs: dict[str, Path] = param(
        default_factory=dict,
        help="NAME=DIR for package://NAME/ mesh paths, repeatable (pipeline files: a table NAME = folder).",
        flag="--package-dir",
        key="package_dirs",
        relative_to=INPUT,
        recipe=False,
    )
    hand_root: str | None = param(
        None, help="Sample only links at or below this link (e.g. the hand of an arm + hand model)."
    )
    inside_test: bool = param(
        True,
        help="Clip hand points inside objects to distance 0 (needs watertight object meshes; "
        "--no-inside-test skips it).",
    )
    seed: int = param(0, help="Seed of the surface samples.")
    goals: tuple[str, ...] = param(
        (),
        help="A tracked object that is a goal marker (e.g. a target pose): its points enter the cloud, not the "
        "proximity. Repeatable (pipeline files: a list).",
        flag="--goal",
        key="goals",
    )

    def check_scene(self) -> None:
        if not 0 < self.sigma_m <= 1.0:
            raise PdxError(f"--sigma must be in (0, 1] metres, got {self.sigma_m}")
        if not 0 < self.tau_palm < 1:
            raise PdxError(f"--tau must be in (0, 1), got {self.tau_palm}")
        if self.hand_points < 1 or self.object_points < 1:
            raise PdxError("--hand-points and --object-points must be positive")
        if not self.objects:
            raise PdxError("--object: at least one calibrated object is needed")


@dataclass(frozen=True, kw_only=True)
class BuildRequest(SceneOptions):
    """What to build: the episodes and a scene."""

    episodes: Path = param(help="Episodes artifact (from pdx ingest).", flag="", relative_to=OUTPUT, recipe=False)
    workers: int = param(1, help="Episodes processed in parallel (same output).", recipe=False)
    zarr_format: int = param(3, help="3, or 2 for readers on zarr 2.")
    shard: str | None = param(
        None,
        help="I/N: build only the episodes whose index i has i mod N = I (0 <= I < N), one shard of a build "
        "spread over machines; pdx merge joins the shards into the dataset a single build makes.",
    )

    def shard_spec(self) -> tuple[int, int] | None:
        """(I, N) of ``shard``, or None for every episode."""
        if self.shard is None:
            return None
        i, sep, n = self.shard.partition("/")
        if not sep or not i.strip().isdigit() or not n.strip().isdigit():
            raise PdxError(f"--shard '{self.shard}': expected I/N, e.g. 0/4")
        index, count = int(i), int(n)
        if count < 1 or not 0 <= index < count:
            raise PdxError(f"--shard '{self.shard}': I must be in 0..N-1 (here 0..{max(count - 1, 0)})")
        return index, count

    def params(self) -> dict[str, Any]:
        """The recipe: the declared recipe fields and the proximity cut-off."""
        return {**recipe_params(self), "cutoff_sigmas": ProximityConfig().cutoff_sigmas}

    def check(self) -> None:
        self.check_scene()
        if self.workers < 1:
            raise PdxError(f"--workers must be 1 or more, got {self.workers}")
        if self.zarr_format not in (2, 3):
            raise PdxError(f"--zarr-format must be 2 or 3, got {self.zarr_format}")
        self.shard_spec()
