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
def unmanaged_f(block, offset, rows, cols):
    """(rows, cols) float64 view of the float64 block at element `offset`, without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + 8 * offset), (rows, cols), np.float64)


@nb.njit(cache=True)
def unmanaged_f1(block, offset, size):
    """(size,) float64 view of the float64 block at element `offset`, without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + 8 * offset), (size,), np.float64)


@nb.njit(cache=True)
def unmanaged_f3(block, offset, d0, d1, d2):
    """(d0, d1, d2) float64 view of the float64 block at element `offset`, without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + 8 * offset), (d0, d1, d2), np.float64)


@nb.njit(cache=True)
def unmanaged_i(block, offset, rows, cols):
    """(rows, cols) int32 view of the int32 block at element `offset`, without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + 4 * offset), (rows, cols), np.int32)


@nb.njit(cache=True)
def unmanaged_i1(block, offset, size):
    """(size,) int32 view of the int32 block at element `offset`, without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + 4 * offset), (size,), np.int32)


@nb.njit(cache=True)
def unmanaged_l1(block, offset, size):
    """(size,) int64 view of the int64 block at element `offset`, without a meminfo."""
    return nb.carray(_voidptr(block.ctypes.data + 8 * offset), (size,), np.int64)
