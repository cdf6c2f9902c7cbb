"""python-can listeners on a run's CAN traffic, and the CAN trace through python-can's writers.

A run over ``can://`` traces every frame at the robot's connector
(:attr:`bus.medium.Medium.trace`). Any ``can.Listener`` (``can.Printer``,
``can.Logger("trace.blf")``, ``can.BufferedReader``, a user's own) can be
attached to that traffic: :func:`attach_listener`, ``Testbench.add_listener``,
``lucy-hil run/serve --listener module:factory``. It gets each frame as it passes,
in the medium's time (the bench's virtual time; serve's since it started), as
python-can's ``Notifier`` would hand it a bus's frames, but synchronously, on the
run's own thread: a listener never changes what the run does, and in the bench it
sees the frames in the same order every run. ``is_rx`` is the robot connector's
view (True: the host sent it). Its ``stop()`` is called when the run ends.

:func:`write_can_trace` writes a finished trace in any format python-can writes
(by the file's suffix, as ``can.Logger``: ``.asc``, ``.blf``, ``.log``, ``.csv``,
``.trc``, ...), atomically (``lucy-hil run --can-trace FILE``); :class:`CanTraceTap`
writes one as the frames pass (``lucy-hil serve --can-trace FILE``: serve hands its
trace to the streamed log block by block and keeps none of it), renamed into place
when it stops.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can

from bus.link_can import traced_message
from bus.medium import Medium, TraceEntry
from host_pc.port import load_factory
from lucy_hil.errors import ParameterError


class ListenerTap:
    """A :data:`bus.medium.MediumTap` handing every traced frame to a python-can
    listener (module docstring)."""

    def __init__(self, listener: can.Listener, channel: str) -> None:
        self.listener = listener
        self.channel = channel

    def __call__(self, t_ns: int, unit: can.Message, direction: str) -> None:
        self.listener.on_message_received(traced_message(t_ns, unit, direction,
                                                         self.channel))

    def stop(self) -> None:
        self.listener.stop()


def attach_listener(medium: Medium, listener: can.Listener) -> ListenerTap:
    """Hand every frame on ``medium`` to ``listener`` from now on (a traced CAN medium;
    :class:`ParameterError` on another link)."""
    if medium.trace is None or medium.kind != "can":
        raise ParameterError(f"python-can listeners take CAN frames: this run's link is "
                             f"{medium.kind}, not can://")
    if not callable(getattr(listener, "on_message_received", None)):
        raise ParameterError(f"{listener!r} is not a python-can listener (it has no "
                             f"on_message_received)")
    tap = ListenerTap(listener, medium.trace_name or "can0")
    medium.taps.append(tap)
    return tap


class CanTraceTap(ListenerTap):
    """A CAN trace written through ``can.Logger`` while the frames pass, under a
    temporary name of ``path``'s suffix; :meth:`stop` renames it onto ``path``
    (:meth:`abort` removes it). Attach with :func:`attach_listener`'s medium."""

    def __init__(self, path: str | Path, medium: Medium, fd: bool = False) -> None:
        if medium.trace is None or medium.kind != "can":
            raise ParameterError(f"--can-trace takes CAN frames: this link is {medium.kind}, "
                                 f"not can://")
        self.path = check_can_trace_path(path, fd)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.part"
                                        f"{self.path.suffix}")
        try:
            logger: Any = can.Logger(str(self._tmp))
        except (ImportError, ValueError) as exc:
            raise ParameterError(f"CAN trace {str(self.path)!r}: python-can cannot write it: "
                                 f"{exc}") from None
        super().__init__(logger, medium.trace_name or "can0")
        medium.taps.append(self)

    def stop(self) -> None:
        self.listener.stop()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self.listener.stop()
        self._tmp.unlink(missing_ok=True)


def stop_listeners(medium: Medium) -> None:
    """Stop every listener attached to ``medium`` (and detach it); once each."""
    taps = [t for t in medium.taps if isinstance(t, ListenerTap)]
    medium.taps[:] = [t for t in medium.taps if not isinstance(t, ListenerTap)]
    for tap in taps:
        tap.stop()


def load_listener(name: str) -> can.Listener:
    """The listener a ``--listener`` names: a factory called with no arguments
    (``package.module:factory``, ``path/to/file.py:factory``; ``can:Printer``)."""
    factory = load_factory(name, "listener", "a factory returning a can.Listener")
    try:
        listener = factory()
    except Exception as exc:
        raise ParameterError(f"listener {name!r}: the factory failed: "
                             f"{type(exc).__name__}: {exc}") from None
    if not callable(getattr(listener, "on_message_received", None)):
        raise ParameterError(f"listener {name!r} made a {type(listener).__name__}, not a "
                             f"python-can listener (no on_message_received)")
    return listener  # type: ignore[no-any-return]


def can_trace_suffixes() -> list[str]:
    """The file suffixes python-can writes (its ``can.Logger``)."""
    from can.io.logger import MESSAGE_WRITERS

    return sorted(MESSAGE_WRITERS)


#: python-can writers that cannot hold CAN FD frames (its TRC writer logs and drops them).
_NO_FD = frozenset({".trc"})


def check_can_trace_path(path: str | Path, fd: bool = False) -> Path:
    """``path`` if python-can writes its suffix, with CAN FD frames when ``fd``
    (:class:`ParameterError` listing the suffixes)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in can_trace_suffixes():
        raise ParameterError(f"CAN trace {str(p)!r}: python-can writes "
                             f"{', '.join(can_trace_suffixes())}, not "
                             f"{p.suffix or 'a file without a suffix'!r}")
    if fd and suffix in _NO_FD:
        raise ParameterError(f"CAN trace {str(p)!r}: python-can's {suffix} writer has no CAN "
                             f"FD frames; use .asc, .blf or .log")
    return p


def write_can_trace(path: str | Path, frames: Iterable[TraceEntry], channel: str = "can0",
                    ) -> Path:
    """Write a medium's trace through python-can's writer for ``path``'s suffix, the
    frames stamped with their medium time; under a temporary name of the same suffix,
    renamed onto ``path`` when complete (nothing is left on an error)."""
    frames = list(frames)
    p = check_can_trace_path(path, any(unit.is_fd for _, unit, _ in frames))
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.stem}.{os.getpid()}.part{p.suffix}")
    try:
        writer: Any = can.Logger(str(tmp))
        with writer:
            for t_ns, unit, direction in frames:
                writer.on_message_received(traced_message(t_ns, unit, direction, channel))
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, ImportError | ValueError):  # e.g. .mf4 without asammdf
            raise ParameterError(f"CAN trace {str(p)!r}: python-can cannot write it: "
                                 f"{exc}") from None
        raise
    os.replace(tmp, p)
    return p
