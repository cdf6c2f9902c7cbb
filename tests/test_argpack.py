"""lucy_hil.argpack: arrays passed to compiled code as one structref."""

from __future__ import annotations

from typing import Any

import numba as nb
import numpy as np
from numba.experimental import structref

from lucy_hil.argpack import ArgPackType, borrowed, define


@structref.register
class _PairType(ArgPackType):
    pass


class _Pair(structref.StructRefProxy):
    pass


define(_Pair, _PairType, ("src", "dst", "scale"))


@nb.njit
def _scaled_copy(a: Any) -> float:
    src, dst = a.src, a.dst
    for i in range(src.shape[0]):
        dst[i] = a.scale * src[i]
    return float(dst.sum())


def test_a_pack_holds_the_arrays_themselves() -> None:
    src, dst = np.arange(4.0), np.zeros(4)
    pack = _Pair(src, dst, 2)  # an int literal widens to an int field (preprocess_fields)
    assert _scaled_copy(pack) == 12.0
    assert dst.tolist() == [0.0, 2.0, 4.0, 6.0]  # written where its owner sees it
    src[:] = 1.0  # and read where the owner writes
    assert _scaled_copy(pack) == 8.0 and dst.tolist() == [2.0] * 4


def test_a_rebound_array_is_not_seen_until_the_pack_is_built_again() -> None:
    src, dst = np.ones(3), np.zeros(3)
    pack = _Pair(src, dst, 1)
    dst = np.zeros(3)  # the owner rebinds: the old pack still writes the old array
    _scaled_copy(pack)
    assert dst.tolist() == [0.0] * 3
    assert _scaled_copy(_Pair(src, dst, 1)) == 3.0 and dst.tolist() == [1.0] * 3


@nb.njit(inline="always")
def _views_of(b: Any) -> float:
    total = 0.0
    for i in range(b.shape[0] - 1):
        v = b[i:i + 2]  # a view per pass, each counting a reference unless borrowed
        v[0] += 1.0
        total += v[1, 1]
    return total


@nb.njit
def _plain(a: Any) -> float:
    return _views_of(a)


@nb.njit
def _borrowing(a: Any) -> float:
    return _views_of(borrowed(a))


def _increfs(kernel: Any) -> int:
    """NRT_incref calls in ``kernel``'s compiled IR (its one signature)."""
    (ir,) = kernel.inspect_llvm().values()
    return int(ir.count("@NRT_incref("))


def test_a_borrowed_array_is_the_same_data_without_reference_counts() -> None:
    a = np.arange(12.0).reshape(4, 3)[:, ::-1]  # strided: shape and strides carried over
    want = a.copy()
    want[:-1] += 1.0
    assert _plain(a.copy()) == _borrowing(a)
    assert np.array_equal(a, want)  # written through the views
    # the reference counting of the kernel's views goes with it
    assert _increfs(_borrowing) < _increfs(_plain)


def test_borrowed_outside_compiled_code_is_the_array() -> None:
    a = np.ones(3)
    assert borrowed(a) is a
