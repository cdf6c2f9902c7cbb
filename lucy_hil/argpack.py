"""Arrays into compiled code cheaply: many as one argument (a numba structref of named
fields), and views without reference counting (:func:`borrowed`).

numba's dispatcher types and unboxes every argument of every call: some 75 ns an
array on this project's machines, so a kernel called thousands of times a
simulated second with thirty arrays spends microseconds on its arguments alone
(the robot core's span: :mod:`hil_tests.core`). A structref holds references to
the arrays themselves (no copy: what the kernel writes, the owners see) and
crosses into compiled code as one object, some 0.6-1.2 us whatever it holds
(``bench/bench_robot_side.py``'s breakdown shows the span's share).

Packs. Subclass :class:`ArgPackType` (registered with ``structref.register``) and
:class:`structref.StructRefProxy`, bind them with :func:`define`, build the proxy
with the values in field order, and read the fields by name in compiled code. A
field holds the object it was built with: an owner that rebinds an array (a
queue grown) builds the pack again. numba compiles a proxy's constructor afresh in
every process (half a second each on this project's machines, at every first run):
give the proxy a ``__new__`` that calls a cached kernel building it
(``@nb.njit(cache=True) def _new(*values): return Proxy(*values)``), as
:class:`hil_tests.core.SpanArgs` does.

Borrowed arrays (:func:`borrowed`): numba counts references to an array for every
view a kernel takes of it and every call it is passed to; in a large kernel LLVM's
pruning leaves many of those atomic operations in place (some 30 in each of the
plant's RK4 calls, ~15 % of a step when the plant steps once a call). A kernel that
borrows its arguments at its start takes its views and makes its calls without them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from numba.core import cgutils, types
from numba.experimental import structref
from numba.extending import intrinsic, overload


class ArgPackType(types.StructRef):
    """The numba type of a pack: its fields' types as the values' (literals widened)."""

    def preprocess_fields(self, fields: Sequence[tuple[str, Any]]) -> tuple[tuple[str, Any], ...]:
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


def define(proxy: type[structref.StructRefProxy], typ: type[ArgPackType],
           fields: Sequence[str]) -> None:
    """Bind ``proxy`` (built as ``proxy(*values)``) to the registered ``typ`` with
    ``fields``, readable by name in compiled code."""
    structref.define_proxy(proxy, typ, list(fields))


def borrowed(arr: Any) -> Any:
    """``arr`` without its reference count: the same data, shape and strides, no
    meminfo, so the views a kernel takes of it and the calls it passes it to count no
    references. numba increments and decrements an array's count for every view and
    every call (an atomic operation each, which LLVM's pruning leaves in a large
    kernel: ~30 of them in each RK4 call, some 15 % of a step when the plant steps once
    a call). For use inside a kernel on an array its caller holds for the whole call
    (an argument, a field of an :class:`ArgPackType` pack): the result must not be
    returned or stored. Outside compiled code (``NUMBA_DISABLE_JIT``) it is ``arr``."""
    return arr


@intrinsic
def _borrowed(typingctx: Any, arr: Any) -> Any:
    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        src = context.make_array(sig.args[0])(context, builder, value=args[0])
        dst = context.make_array(sig.return_type)(context, builder)
        for name in ("nitems", "itemsize", "data", "shape", "strides"):
            setattr(dst, name, getattr(src, name))
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        return dst._getvalue()

    return arr(arr), codegen


# A plain (not inline="always") overload: inlined into the walking RK4, which rebinds its
# arguments to their borrowed forms, it gave wrong states (tests/plant/test_walking_contact.py
# caught it); called, it costs nothing LLVM does not inline away.
@overload(borrowed)
def _borrowed_impl(arr: Any) -> Any:
    if not isinstance(arr, types.Array):
        return None

    def impl(arr: Any) -> Any:  # the signature of borrowed, as numba requires
        return _borrowed(arr)  # type: ignore[call-arg]  # typingctx is numba's

    return impl
