"""Scratch arrays without a meminfo for the compiled kernels' inner calls.

A compiled call increments and decrements the reference count of every managed (NRT) array it
is passed -- two atomic operations each. Kernels whose per-step helpers take tens of arrays
(LC, the sigma point) spent a third of their time there (perf: NRT_incref/NRT_decref). The
views made here (`nb.carray` on the block's address) carry no meminfo, so their reference
counting is a null test. The caller must keep the block alive while a view is in use (allocate
the block in the kernel and carve it there). Offsets and sizes are in elements; `pad` rounds a
size up to 8 elements (64-byte aligned views)."""

from __future__ import annotations

import numba as nb
import numpy as np
from numba.core import cgutils, types
from numba.extending import intrinsic


@intrinsic
def _voidptr(typingctx, addr):
    """The integer address `addr` as a void pointer (for `nb.carray`)."""
    if not isinstance(addr, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)
    return types.voidptr(addr), codegen


@nb.njit(cache=True)
def pad(size):
    """size rounded up to a multiple of 8 elements."""
    return (size + 7) // 8 * 8


@nb.njit(cache=True)
def unmanaged(block, offset, shape):
    """A C-contiguous view of `shape` (a tuple) on the 1-D `block` from element `offset`, with the
    block's dtype and without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + block.itemsize * offset), shape, block.dtype)
