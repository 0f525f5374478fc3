"""Windows over episodes and normalisers: known answers, properties, round trips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.learning.normalizer import Normalizer, StreamingStats, fit_normalizer
from pipelines.learning.sampler import make_windows


def test_windows_known_answer() -> None:
    w = make_windows(np.array([5, 7]), horizon=4, pad_before=1, pad_after=2)
    first = w.frames[w.episode == 0]
    np.testing.assert_array_equal(first, [[0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 4], [3, 4, 4, 4]])
    np.testing.assert_array_equal(w.padded[w.episode == 0][0], [True, False, False, False])
    np.testing.assert_array_equal(w.padded[w.episode == 0][-1], [False, False, True, True])
    second = w.frames[w.episode == 1]  # episode of 2 frames: [5, 6]
    np.testing.assert_array_equal(second, [[5, 5, 6, 6], [5, 6, 6, 6]])


def test_windows_select_episodes() -> None:
    w = make_windows(np.array([3, 6, 9]), horizon=2, episodes=np.array([2]))
    np.testing.assert_array_equal(w.frames, [[6, 7], [7, 8]])
    assert not w.padded.any()


@settings(deadline=None)
@given(st.lists(st.integers(0, 30), min_size=1, max_size=6), st.integers(1, 8), st.integers(0, 4), st.integers(0, 4))
def test_windows_properties(lengths: list[int], horizon: int, before: int, after: int) -> None:
    ends = np.cumsum(lengths)
    w = make_windows(ends, horizon, before, after)
    starts = np.concatenate([[0], ends[:-1]])
    for frames, padded, e in zip(w.frames, w.padded, w.episode, strict=True):
        assert ((frames >= starts[e]) & (frames < ends[e])).all()  # never crosses an episode
        inner = frames[~padded]
        assert (np.diff(inner) == 1).all()  # real frames are consecutive
        assert (~padded).any()
    b, a = min(before, horizon - 1), min(after, horizon - 1)
    expected = sum(max(0, n - horizon + b + a + 1) for n in lengths if n > 0)
    assert len(w) == expected


def test_limits_and_gaussian_normalisers() -> None:
    x = np.array([[0.0, 10.0, 5.0], [2.0, 30.0, 5.0], [np.nan, 20.0, 5.0]])
    s = StreamingStats(3)
    s.update(x[:2])
    s.update(x[2:])
    norm = Normalizer()
    norm.fit("a", s, "limits")
    norm.fit("b", s, "gaussian")
    t = torch.tensor([[0.0, 10.0, 5.0], [2.0, 30.0, 5.0]])
    np.testing.assert_allclose(norm.normalize("a", t).numpy(), [[-1, -1, 0], [1, 1, 0]], atol=1e-6)
    g = norm.normalize("b", torch.tensor([[1.0, 20.0, 5.0]])).numpy()
    np.testing.assert_allclose(g, [[0.0, 0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(norm.unnormalize("a", norm.normalize("a", t)).numpy(), t.numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="mode"):
        norm.fit("c", s, "minmax")


@settings(deadline=None, max_examples=40)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4), st.floats(0.0, 0.5))
def test_streaming_stats_equal_the_nan_aware_statistics_of_all_chunks(seed: int, chunks: int, missing: float) -> None:
    """Chunks with and without NaN/inf (the masked and the unmasked path): count, mean, std, extremes of the
    finite values of all of them, feature by feature."""
    rng = np.random.default_rng(seed)
    parts = [rng.normal(3.0, 2.0, size=(int(rng.integers(1, 50)), 3)).astype(np.float32) for _ in range(chunks)]
    for p in parts[1:]:
        p[rng.random(p.shape) < missing] = rng.choice([np.nan, np.inf, -np.inf])
    s = StreamingStats(3)
    for p in parts:
        s.update(p)
    s.update(np.zeros((0, 3), np.float32))  # an empty chunk adds nothing
    x = np.concatenate(parts).astype(np.float64)
    x[~np.isfinite(x)] = np.nan
    np.testing.assert_array_equal(s.count, np.isfinite(x).sum(axis=0))
    np.testing.assert_allclose(s.mean, np.nanmean(x, axis=0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s.std, np.nanstd(x, axis=0), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(s.lo, np.nanmin(x, axis=0))
    np.testing.assert_array_equal(s.hi, np.nanmax(x, axis=0))


def test_normaliser_travels_in_the_state_dict() -> None:
    s = StreamingStats(2)
    s.update(np.array([[0.0, 1.0], [4.0, 3.0]]))
    a = Normalizer()
    a.fit("state", s, "limits")
    b = Normalizer()
    b.load_state_dict(a.state_dict())
    x = torch.tensor([[1.0, 2.0]])
    assert torch.equal(a.normalize("state", x), b.normalize("state", x)) and b.modes == {"state": "limits"}


def test_fit_normalizer_streams_over_selected_frames() -> None:
    data = np.arange(20, dtype=float).reshape(10, 2)
    frames = np.zeros(10, bool)
    frames[[1, 8]] = True
    norm = fit_normalizer({"x": data}, {"x": "limits"}, frames, chunk_frames=3)
    np.testing.assert_allclose(norm.x_offset.numpy(), [9.0, 10.0])
    np.testing.assert_allclose(norm.x_scale.numpy(), [7.0, 7.0])


_KEPT = """
import sys
import torch
from pipelines.allocator import keep_freed_memory
took = keep_freed_memory() if sys.argv[1] == "keep" else None
def resident_mb():
    return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
x = torch.ones(32 << 20)  # 128 MB of float32
held = resident_mb()
del x
print(took, held - resident_mb())
"""


def test_keep_freed_memory_keeps_a_freed_block_for_the_next_step() -> None:
    """glibc's default hands a freed 128 MB block back to the kernel (the next one faults its pages in
    anew); kept, the process holds on to it."""
    import platform
    import subprocess
    import sys

    if platform.libc_ver()[0] != "glibc" or not Path("/proc/self/statm").exists():
        pytest.skip("the allocator setting is glibc's")
    released = {}
    for mode in ("default", "keep"):
        out = subprocess.run([sys.executable, "-c", _KEPT, mode], capture_output=True, text=True, check=True)
        took, mb = out.stdout.split()
        released[mode] = (took, float(mb))
    assert released["keep"][0] == "True"
    assert released["default"][1] > 100, released  # given back when freed
    assert released["keep"][1] < 10, released  # kept
