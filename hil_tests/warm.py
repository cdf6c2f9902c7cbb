"""Compile the numba kernels ahead of a first run, and notice when they compile.

The kernels (plant, firmware, bus, host) are ``@njit(cache=True)``: compiled on
their first call and cached on disk (``__pycache__`` next to their source, or
``NUMBA_CACHE_DIR``), so only the first run after an install or an edit pays for
it (about 30 s on the 2-core development machine, docs/testbench.md). Two
helpers:

- :func:`warm_kernels` runs every shipped configuration for a few periods, in
  virtual time, writing nothing: the kernels a run calls are compiled and cached
  (one only a fault or a later phase calls would still compile when first called).
  ``lucy-hil warm`` (and ``./dev``'s install step) call it, so the first
  ``lucy-hil run`` is as fast as the second.
- :class:`CompileWatch` calls back when numba starts and ends compiling
  (numba's ``numba:compile`` event, which fires on cache misses only), so a
  progress line can say "compiling kernels" instead of turning the compile
  time into a virtual-time rate and a 29-minute ETA.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self

#: Shipped scenarios :func:`warm_kernels` runs: one per configuration (single support and
#: the suspended robot share the plant's kernels; the walk on the ground has its own).
WARM_SCENARIOS = ("paper_single_support", "walk_ground")
#: Virtual time each runs: past the host's start-up and the release, a few periods of
#: every unit's ISR, the host cycle and the plant's integrator.
WARM_DURATION_S = 0.03
#: While kernels compile, :func:`warm_kernels` reports at most this often, s (at the end
#: of a kernel's compilation: one kernel may take tens of seconds).
PROGRESS_EVERY_S = 5.0


class CompileWatch:
    """Context manager: ``on_start()`` when numba begins compiling (outermost function
    only: a kernel's callees compile inside it), ``on_end(seconds)`` when it is done;
    :attr:`seconds` totals the compile time seen."""

    def __init__(self, on_start: Callable[[], None] = lambda: None,
                 on_end: Callable[[float], None] = lambda s: None) -> None:
        self._on_start = on_start
        self._on_end = on_end
        self._depth = 0
        self._t0 = 0.0
        self.seconds = 0.0
        self._listener: Any = None

    def __enter__(self) -> Self:
        from numba.core import event

        watch = self

        class _Listener(event.Listener):  # type: ignore[misc]
            def on_start(self, ev: Any) -> None:
                watch._started()

            def on_end(self, ev: Any) -> None:
                watch._ended()

        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        from numba.core import event

        event.unregister("numba:compile", self._listener)

    def _started(self) -> None:
        self._depth += 1
        if self._depth == 1:
            self._t0 = time.perf_counter()
            self._on_start()

    def _ended(self) -> None:
        self._depth -= 1
        if self._depth == 0:
            dt = time.perf_counter() - self._t0
            self.seconds += dt
            self._on_end(dt)


def warm_kernels(report: Callable[[str], None] = lambda line: None) -> float:
    """Run each of :data:`WARM_SCENARIOS` for :data:`WARM_DURATION_S` of virtual time
    (nothing written) so that the kernels a run calls are compiled and cached;
    ``report`` gets one line per scenario. Returns the seconds spent compiling (0 when
    all were cached)."""
    from hil_tests.runner import run_scenario
    from hil_tests.scenario import load_scenario

    total = 0.0
    for name in WARM_SCENARIOS:
        start = time.perf_counter()
        said = [start, 0]  # when the last line was reported, kernels compiled so far

        def compiled(_seconds: float, name: str = name, said: list[float] = said,
                     start: float = start) -> None:
            said[1] += 1
            now = time.perf_counter()
            if now - said[0] >= PROGRESS_EVERY_S:  # a cold cache takes minutes: say so
                said[0] = now
                report(f"{name}: compiling... {said[1]:.0f} kernels so far, "
                       f"{now - start:.0f} s")

        with CompileWatch(on_end=compiled) as watch:
            run_scenario(load_scenario(name, duration_s=WARM_DURATION_S), None, plots=False)
        total += watch.seconds
        report(f"{name}: compiled in {watch.seconds:.1f} s "
               f"({time.perf_counter() - start:.1f} s in all)" if watch.seconds
               else f"{name}: every kernel cached ({time.perf_counter() - start:.1f} s)")
    return total


__all__ = ["WARM_DURATION_S", "WARM_SCENARIOS", "CompileWatch", "warm_kernels"]
