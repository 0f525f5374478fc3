"""Coarse geometry of an interaction cloud, computed from the points and their part codes (no learning).

Part codes are the dataset's ``meta/point_part``: >= 0 hand points (their link), -1 - o the points
of tracked object o (objects, then goal markers). Clouds are metres in the robot base frame.
"""

from __future__ import annotations

import torch


def tracked_parts(point_part: torch.Tensor) -> int:
    """How many tracked parts (objects, then goal markers) a point layout has."""
    return max(0, -int(point_part.min()))


def part_centroids(cloud: torch.Tensor, point_part: torch.Tensor) -> torch.Tensor:
    """Centroid of each tracked part (part codes -1, -2, ...) minus the hand's centroid (codes >= 0),
    (..., O, 3) metres in the base frame, from clouds (..., N, 3); NaN where a part's points are NaN."""
    hand = cloud[..., point_part >= 0, :].mean(dim=-2)
    parts = [cloud[..., point_part == -1 - o, :].mean(dim=-2) for o in range(tracked_parts(point_part))]
    return torch.stack(parts, dim=-2) - hand[..., None, :]


def part_moments(cloud: torch.Tensor, point_part: torch.Tensor) -> torch.Tensor:
    """Each tracked part's second central moments (..., O, 6): xx, xy, xz, yy, yz, zz of its points about
    their centroid (m², base frame), from clouds (..., N, 3) — an elongated part's axis up to its sign, with
    no reference mesh or pose; NaN where a part's points are NaN."""
    upper = torch.triu_indices(3, 3, device=cloud.device)
    moments = []
    for o in range(tracked_parts(point_part)):
        points = cloud[..., point_part == -1 - o, :]
        d = points - points.mean(dim=-2, keepdim=True)
        m = d.transpose(-1, -2) @ d / points.shape[-2]
        moments.append(m[..., upper[0], upper[1]])
    return torch.stack(moments, dim=-2)


def cloud_geometry(cloud: torch.Tensor, point_part: torch.Tensor, shape: bool = False) -> torch.Tensor:
    """The cloud's coarse geometry (..., G): the hand's centroid, then each tracked part's centroid
    relative to it (metres, base frame) — what a grasp and a carry to a goal need to the centimetre —
    and with ``shape`` each part's :func:`part_moments` (its orientation: what turning a pen needs)."""
    hand = cloud[..., point_part >= 0, :].mean(dim=-2)
    features = [hand, part_centroids(cloud, point_part).flatten(-2)]
    if shape:
        features.append(part_moments(cloud, point_part).flatten(-2))
    return torch.cat(features, dim=-1)


def part_touches_hand(cloud: torch.Tensor, point_part: torch.Tensor, radius: float) -> torch.Tensor:
    """Whether each tracked part has a point within ``radius`` metres of a hand point, (..., O) bool,
    from clouds (..., N, 3); False where a part's points are NaN."""
    hand = cloud[..., point_part >= 0, :]
    near = []
    for o in range(tracked_parts(point_part)):
        # each part point's nearest hand point (..., N_o); NaN for a NaN point, which compares False
        nearest = torch.cdist(cloud[..., point_part == -1 - o, :], hand).amin(dim=-1)
        near.append((nearest <= radius).any(dim=-1))
    return torch.stack(near, dim=-1)


def held_geometry(
    hand: torch.Tensor,
    parts_base: torch.Tensor,
    parts_hand: torch.Tensor,
    touching: torch.Tensor,
    moments: torch.Tensor | None = None,
) -> torch.Tensor:
    """:func:`cloud_geometry` (..., G) of a frame whose object points are not trusted: the hand's
    centroid (..., 3) as measured now, each part where it was last trusted — relative to the hand when it
    touched the hand then (``touching`` (..., O): it moves with the hand), else fixed in the base frame.
    ``parts_base`` and ``parts_hand`` (..., O, 3): the last trusted part centroids, in the base frame and
    minus the hand's centroid (metres); ``moments`` (..., O, 6): the last trusted :func:`part_moments`
    (m²), held as they were (the features carry no hand rotation to turn them with), for a ``shape``
    geometry."""
    parts = torch.where(touching[..., None], parts_hand, parts_base - hand[..., None, :])
    features = [hand, parts.flatten(-2)]
    if moments is not None:
        features.append(moments.flatten(-2))
    return torch.cat(features, dim=-1)


def geometry_dim(point_part: torch.Tensor, shape: bool = False) -> int:
    """Features of :func:`cloud_geometry` for clouds of this point layout."""
    return 3 + (9 if shape else 3) * tracked_parts(point_part)
