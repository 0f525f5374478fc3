"""Hand regions S_k: which hand sample belongs to which physical region (palm, finger segments, patches).

A regions file (YAML) maps region names to links, optionally split into spatial patches::

    palm: [hand_base_link]
    index: [index_proximal, index_intermediate]
    thumb: {links: [thumb_proximal, thumb_distal], patches: 3}   # -> thumb.0, thumb.1, thumb.2

Without a file, regions are derived from the link tree: ``palm`` is the lowest common ancestor of
all sampled links (it must carry geometry), and every other sampled link is a region of its own,
named after the link. A region named ``palm`` (or patches ``palm.i``) is required: the phase label
uses it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipelines.errors import PdxError, input_error
from pipelines.parsing import parse_yaml

PALM = "palm"


@dataclass(frozen=True)
class Regions:
    """Region index per hand point (-1: none), the region names, and their point counts."""

    index: np.ndarray
    names: list[str]

    @property
    def sizes(self) -> np.ndarray:
        return np.bincount(self.index[self.index >= 0], minlength=len(self.names))

    @property
    def palm(self) -> np.ndarray:
        """Indices of the palm region(s)."""
        return np.array([k for k, n in enumerate(self.names) if n == PALM or n.startswith(PALM + ".")])


def kmeans_patches(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Split points (M, 3) into ``n`` spatial patches (k-means, farthest-point start; deterministic)."""
    if n <= 1 or len(points) <= n:
        return np.zeros(len(points), np.int64) if n <= 1 else np.arange(len(points)) % n
    rng = np.random.default_rng(seed)
    centres = [points[rng.integers(len(points))]]
    for _ in range(n - 1):
        d = np.min(np.linalg.norm(points[:, None] - np.array(centres)[None], axis=2), axis=1)
        centres.append(points[int(np.argmax(d))])
    c = np.array(centres)
    for _ in range(30):
        label = np.argmin(np.linalg.norm(points[:, None] - c[None], axis=2), axis=1)
        new = np.array([points[label == k].mean(axis=0) if np.any(label == k) else c[k] for k in range(n)])
        if np.allclose(new, c):
            break
        c = new
    return np.argmin(np.linalg.norm(points[:, None] - c[None], axis=2), axis=1)


def regions_from_file(
    path: Path, point_link: np.ndarray, link_names: list[str], rest_points: np.ndarray, seed: int
) -> Regions:
    """Regions from a YAML file; ``rest_points`` are the samples at the zero joint configuration (root frame)."""
    if not path.is_file():
        raise input_error(path, "no such regions file")
    spec = parse_yaml(path)
    if not isinstance(spec, dict) or not spec:
        raise input_error(path, "regions file must map region names to lists of links")
    sampled = {link_names[i] for i in np.unique(point_link)}
    index = np.full(len(point_link), -1, np.int64)
    names: list[str] = []
    for region, entry in spec.items():
        links, patches = (
            (entry, 1)
            if isinstance(entry, list)
            else (entry.get("links"), int(entry.get("patches", 1)))
            if isinstance(entry, dict)
            else (None, 1)
        )
        if not isinstance(links, list) or not links or patches < 1:
            raise input_error(path, f"region '{region}': expected a list of links or {{links: [...], patches: n}}")
        unknown = [x for x in links if x not in link_names]
        if unknown:
            raise input_error(
                path,
                f"region '{region}' names unknown links {', '.join(map(str, unknown))} "
                f"(links: {', '.join(link_names)})",
            )
        bare = [x for x in links if x not in sampled]
        if bare:
            raise input_error(
                path,
                f"region '{region}': links {', '.join(bare)} have no sampled surface "
                "(no geometry, or outside --hand-root)",
            )
        member = np.flatnonzero(np.isin(point_link, [link_names.index(x) for x in links]))
        if np.any(index[member] >= 0):
            raise input_error(path, f"region '{region}' shares links with an earlier region")
        if patches == 1:
            index[member] = len(names)
            names.append(str(region))
        else:
            label = kmeans_patches(rest_points[member], patches, seed)
            for k in range(patches):
                index[member[label == k]] = len(names)
                names.append(f"{region}.{k}")
    regions = Regions(index=index, names=names)
    if len(regions.palm) == 0:
        raise input_error(path, f"no region named '{PALM}' (the phase label needs it)")
    return regions


def derived_regions(point_link: np.ndarray, link_names: list[str], parent: dict[str, str]) -> Regions:
    """Palm = lowest common ancestor of the sampled links; every other sampled link its own region."""
    sampled = [link_names[i] for i in np.unique(point_link)]

    def chain(link: str) -> list[str]:
        out = [link]
        while out[-1] in parent:
            out.append(parent[out[-1]])
        return out[::-1]

    chains = [chain(x) for x in sampled]
    lca = None
    for level in zip(*chains, strict=False):
        if len(set(level)) != 1:
            break
        lca = level[0]
    if lca is None or lca not in sampled:
        raise PdxError(
            f"cannot derive hand regions: the common ancestor of the hand links ({lca}) has no geometry "
            "to be the palm; give --regions FILE or --hand-root"
        )
    others = [x for x in sampled if x != lca]
    names = [PALM] + [x if x != PALM else f"{PALM}_link" for x in others]  # a link named palm below the root
    index = np.array([0 if link_names[i] == lca else 1 + others.index(link_names[i]) for i in point_link], np.int64)
    return Regions(index=index, names=names)
