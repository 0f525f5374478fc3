"""How the process's C allocator treats the large short-lived blocks of a training or evaluation step.

A training step allocates and frees the same large activations every step (a stage-1 batch of clouds is
tens of MB a layer). glibc's malloc serves blocks above its mmap threshold with fresh pages from the
kernel and gives them back when they are freed, so every step pays its page faults anew: measured on a
stage-1 encoder step (1536 points, batch 256, one thread), half the step. :func:`keep_freed_memory` makes
malloc serve every block from its heap and keep what is freed, so the next step reuses warm pages; the
process's resident memory then stays at its peak. Elsewhere than glibc (musl, macOS) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
M_MMAP_MAX = -4
KEEP_BYTES = 2**31 - 1  # trim threshold (mallopt takes an int): keep up to 2 GiB of free heap top


def keep_freed_memory() -> bool:
    """Serve large blocks from the heap (no mmap) and keep freed memory for reuse; True where it took effect
    (glibc), False elsewhere."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
    except (OSError, TypeError):
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # glibc alone has it (and mallopt's parameters as above)
        return False
    libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, KEEP_BYTES))
