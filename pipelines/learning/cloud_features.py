"""Coarse geometry of an interaction cloud, computed from the points and their part codes (no learning).

Part codes are the dataset's ``meta/point_part``: >= 0 hand points (their link), -1 - o the points
of tracked object o (objects, then goal markers). Clouds are metres in the robot base frame.
"""

from __future__ import annotations

import torch


def part_centroids(cloud: torch.Tensor, point_part: torch.Tensor) -> torch.Tensor:
    """Centroid of each tracked part (part codes -1, -2, ...) minus the hand's centroid (codes >= 0),
    (..., O, 3) metres in the base frame, from clouds (..., N, 3); NaN where a part's points are NaN."""
    hand = cloud[..., point_part >= 0, :].mean(dim=-2)
    parts = [cloud[..., point_part == -1 - o, :].mean(dim=-2) for o in range(-int(point_part.min()))]
    return torch.stack(parts, dim=-2) - hand[..., None, :]


def cloud_geometry(cloud: torch.Tensor, point_part: torch.Tensor) -> torch.Tensor:
    """The cloud's coarse geometry (..., 3 + 3 O): the hand's centroid, then each tracked part's centroid
    relative to it (metres, base frame) — what a grasp and a carry to a goal need to the centimetre."""
    hand = cloud[..., point_part >= 0, :].mean(dim=-2)
    return torch.cat([hand, part_centroids(cloud, point_part).flatten(-2)], dim=-1)


def part_touches_hand(cloud: torch.Tensor, point_part: torch.Tensor, radius: float) -> torch.Tensor:
    """Whether each tracked part has a point within ``radius`` metres of a hand point, (..., O) bool,
    from clouds (..., N, 3); False where a part's points are NaN."""
    hand = cloud[..., point_part >= 0, :]
    near = []
    for o in range(-int(point_part.min())):
        # each part point's nearest hand point (..., N_o); NaN for a NaN point, which compares False
        nearest = torch.cdist(cloud[..., point_part == -1 - o, :], hand).amin(dim=-1)
        near.append((nearest <= radius).any(dim=-1))
    return torch.stack(near, dim=-1)


def held_geometry(
    hand: torch.Tensor, parts_base: torch.Tensor, parts_hand: torch.Tensor, touching: torch.Tensor
) -> torch.Tensor:
    """:func:`cloud_geometry` (..., 3 + 3 O) of a frame whose object points are not trusted: the hand's
    centroid (..., 3) as measured now, each part where it was last trusted — relative to the hand when it
    touched the hand then (``touching`` (..., O): it moves with the hand), else fixed in the base frame.
    ``parts_base`` and ``parts_hand`` (..., O, 3): the last trusted part centroids, in the base frame and
    minus the hand's centroid (metres)."""
    parts = torch.where(touching[..., None], parts_hand, parts_base - hand[..., None, :])
    return torch.cat([hand, parts.flatten(-2)], dim=-1)


def geometry_dim(point_part: torch.Tensor) -> int:
    """Features of :func:`cloud_geometry` for clouds of this point layout."""
    return 3 + 3 * max(0, -int(point_part.min()))
