"""``lucy-hil serve``: the emulated robot behind a real link, paced by the wall clock.

The robot (:class:`hil_tests.robot.EmulatedRobot`: plant, seven units,
parallel bus) runs on its own scheduler whose virtual time follows the wall
clock: the loop runs every robot event (unit ISRs, the gateway's turn every
125 us) up to the wall time elapsed, then sleeps (or, under 150 us, spins)
until the next one. When a batch of events takes longer than real time the
virtual clock falls behind; :class:`ServeReport` records by how much (the
*lag*: wall time minus the virtual time of the event about to run).

Where the robot answers (``--link``):

=====================================  ==================================================
``serial://pty[?baud=N]``              a new pseudo-terminal pair (raw 8N1); the host
                                       opens the slave device printed at start-up
``serial:///dev/ttyX?baud=N``          that serial device (pyserial)
``tcp://:PORT``                        a TCP listener for pyserial's ``socket://`` URLs
                                       (host: ``serial://socket://127.0.0.1:PORT``), on
                                       127.0.0.1 unless ``bind`` names another address;
                                       one host connection at a time; PORT 0 picks one
``can://INTERFACE/CHANNEL?fd=1&...``   that python-can bus (``virtual`` reaches hosts in
                                       this process only)
=====================================  ==================================================

The stand releases the robot when the first setpoints that enable all six
joint units without asking for a reset reach them: the host's start-up
(:mod:`host_pc.startup`) sends SPF_RESET_FAULTS until every unit runs, so
these are its period 0, the trajectory's start (``hil_tests.host_run``).
When every joint unit has been in its safe state for :data:`RESTAND_AFTER_NS`
after a release (the host stopped or died), the robot is put back on its
stand (:meth:`EmulatedRobot.restand`: initial pose, units power-cycled), so
the next host starts it as the first one did. The scenario's robot-side
faults are scheduled relative to the first release; link faults
(``link_loss``, ``usb_corrupt``) act on the units the robot's port reads and
writes; ``host_miss`` is the host's (``lucy-hil run --link`` applies it).

Logs (``out_dir``): ``run.mcap`` with the units' and the plant's signals (no
``/host`` channel) stamped in virtual ns since serve started; ``bus.candump`` for
CAN; ``serve.json`` with :meth:`ServeReport.as_dict`. Each is written atomically
when serving stops (:mod:`hil_tests.runlog`): a Ctrl-C leaves complete files or
none. The rows are kept in memory until then (about 100 MB per minute served;
docs/testbench.md, "Serving the emulated robot").
"""

from __future__ import annotations

import gc
import json
import os
import socket
import threading
import time
import tty
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import serial

from bus import regmap
from bus.gateway import CanGateway, RobotGateway, SerialGateway
from bus.link import check_url, parse_url
from bus.link_can import CanLink, open_can_bus
from bus.link_serial import FdPort, SerialLink
from bus.parallel_bus import ParallelBus
from firmware_py.dpram import VAL
from hil_tests.recorder import FAULT_EVENT, Recorder
from hil_tests.robot import PERIOD_NS, ROBOT_FAULTS, EmulatedRobot
from hil_tests.runlog import atomic_output, write_candump, write_run_log
from hil_tests.scenario import Scenario
from hil_tests.scheduler import PRIO_FAULT, PRIO_PROBE, Scheduler
from hil_tests.testbench import (
    MediumFault,
    Testbench,
    corrupter,
    estimated_params,
    lose_all,
    plan_trajectory,
    spec_from_scenario,
    through_medium_fault,
)
from host_pc.realtime import apply_realtime, histogram_dict, latency_histogram
from host_pc.trajectory import TabulatedTrajectory
from lucy_hil.errors import LinkError, ParameterError

#: SP_FLAGS of the trajectory's setpoints, which make the stand let go (module docstring).
_RUN_FLAGS, _RUN_MASK = regmap.SPF_ENABLE, regmap.SPF_ENABLE | regmap.SPF_RESET_FAULTS
#: ... once every joint unit runs (ST_ENABLED, neither reset nor safe).
_UP_MASK = regmap.ST_ENABLED | regmap.ST_RESET | regmap.ST_SAFE
#: All six units safe this long after a release: the robot goes back on its stand.
RESTAND_AFTER_NS = 200_000_000
#: Virtual time the warm-up run covers after its release (every first-call path), ns.
WARM_UP_NS = 20_000_000
#: Below this wait the loop spins on the clock instead of sleeping. With the timer slack
#: at 1 us a sleep ends 40 us late (p50; p99 140 us) on the development VM, which the
#: host does not notice (the gateway's poll grid is 125 us); sleeping instead of spinning
#: leaves the core to the rest of the machine (two-process test runs here without
#: SCHED_FIFO, a small sample: spinning below 150 us, 1 of 3 failed; sleeping, 3 of 3
#: passed).
SPIN_BELOW_NS = 20_000
#: The four telemetry words the log takes from each joint unit: p1, p2, p1_des, p2_des.
_TM_P_FIRST = regmap.TM_P1_MBAR
assert (regmap.TM_P2_MBAR, regmap.TM_P1_DES_MBAR, regmap.TM_P2_DES_MBAR) == tuple(
    _TM_P_FIRST + i for i in (1, 2, 3))
#: Rows per block of the recorder: a new block is allocated while serving (~0.3 ms).
RECORDER_BLOCK_ROWS = 500
#: Default listen address of ``tcp://``: loopback only.
DEFAULT_BIND = "127.0.0.1"
SERVE_SCHEMES = "serial://pty, serial:///dev/DEVICE?baud=N, tcp://:PORT, can://INTERFACE/CHANNEL"


# --- where the robot answers ------------------------------------------------------------
class TcpServerPort:
    """A listening TCP socket with pyserial's ``read``/``write``/``in_waiting`` for a
    :class:`SerialGateway`: accepts one host at a time (``socket://`` URLs); while
    none is connected nothing arrives and replies are dropped."""

    def __init__(self, bind: str, port: int) -> None:
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((bind, port))
            self.listener.listen(1)
        except OSError:
            self.listener.close()
            raise
        self.listener.setblocking(False)
        self.address: tuple[str, int] = self.listener.getsockname()[:2]
        self.conn: socket.socket | None = None
        self.connections = 0
        self._buf = bytearray()

    def _accept(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(0.05)  # sends; receives never block (MSG_DONTWAIT)
        self.conn = conn
        self.connections += 1

    def _drop(self) -> None:
        if self.conn is not None:
            self.conn.close()
            self.conn = None

    @property
    def in_waiting(self) -> int:
        if self.conn is None:
            self._accept()
        if self.conn is not None:
            try:
                data = self.conn.recv(65536, socket.MSG_DONTWAIT)
                if data:
                    self._buf += data
                else:
                    self._drop()  # the host hung up
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop()
        return len(self._buf)

    def read(self, n: int) -> bytes:
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out

    def write(self, data: bytes) -> int:
        if self.conn is None:
            return 0
        try:
            self.conn.sendall(data)
        except OSError:
            self._drop()
            return 0
        return len(data)

    def close(self) -> None:
        self._drop()
        self.listener.close()


class _FaultyStream:
    """A byte port whose reads (``"out"``: host -> robot) and writes (``"in"``) pass a
    :data:`MediumFault` hook first (units: the chunks the gateway reads and writes)."""

    def __init__(self, port: Any, served: ServedPort) -> None:
        self.port = port
        self.served = served

    @property
    def in_waiting(self) -> int:
        return int(self.port.in_waiting)

    def read(self, n: int) -> bytes:
        data = self.port.read(n)
        return (self.served.pass_unit("out", data) or b"") if data else data

    def write(self, data: bytes) -> int:
        data = self.served.pass_unit("in", data)
        return self.port.write(data) if data else 0

    def close(self) -> None:
        self.port.close()


class _CanTap:
    """A python-can bus as the served robot sees it: frames pass the fault hook and
    are traced with the robot's virtual time."""

    def __init__(self, bus: Any, served: ServedPort) -> None:
        self.bus = bus
        self.served = served

    def send(self, msg: Any, timeout: float | None = None) -> None:
        msg = self.served.pass_unit("in", msg)
        if msg is not None:
            self.served.trace.append((self.served.clock(), msg))
            self.bus.send(msg)

    def recv(self, timeout: float | None = None) -> Any:
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return None
            self.served.trace.append((self.served.clock(), msg))
            msg = self.served.pass_unit("out", msg)
            if msg is not None:
                return msg

    def shutdown(self) -> None:
        self.bus.shutdown()


@dataclass
class ServedPort:
    """The robot's end of a link: its gateway and the port or bus it answers on."""

    kind: str  #: "serial", "tcp" or "can"
    description: str  #: what it is, for the start-up lines
    host_url: str  #: the URL a host opens to reach it
    clock: Callable[[], int]
    gateway: RobotGateway | None = None
    fault: MediumFault | None = None
    lost_units: int = 0
    corrupted_units: int = 0
    trace: list[tuple[int, Any]] = field(default_factory=list)
    candump_interface: str = "can0"
    notes: list[str] = field(default_factory=list)
    _close: Callable[[], None] = lambda: None

    def pass_unit(self, direction: str, unit: Any) -> Any:
        return through_medium_fault(self, direction, unit)

    def close(self) -> None:
        self._close()
        self._close = lambda: None


def open_served_port(url: str, clock: Callable[[], int], bind: str | None = None) -> ServedPort:
    """The robot's end of ``url`` (see the module docstring; :class:`LinkError` when wrong)."""
    if url.startswith("tcp://"):
        return _open_tcp(url, clock, bind)
    if bind is not None:
        raise LinkError(f"--bind applies to tcp:// only, not {url!r}")
    u = parse_url(url)
    if u.scheme == "serial":
        check_url(url)  # baud and bus load
        baud, _rate = SerialLink._parse(u)
        if u.target == "pty":
            return _open_pty(url, clock, baud, "baud" in u.params)
        if "://" in u.target:
            raise LinkError(f"{url!r}: serve answers on a device (serial:///dev/ttyX), a pty "
                            f"(serial://pty) or a TCP port (tcp://:PORT), not on the pyserial "
                            f"URL {u.target!r}")
        try:
            port = serial.serial_for_url(u.target, baudrate=baud, timeout=0, write_timeout=0.5)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise LinkError(f"{url!r}: cannot open {u.target!r}: {exc}") from None
        served = ServedPort("serial", f"serial device {u.target} at {baud} baud",
                            f"serial://{u.target}?baud={baud}", clock, _close=port.close)
        served.gateway = SerialGateway(_FaultyStream(port, served))
        return served
    if u.scheme == "can":
        check_url(url)
        interface, channel, fd, bitrate, data_bitrate, _rate = CanLink.parse(u)
        bus = open_can_bus(interface, channel, fd, bitrate, data_bitrate, url)
        served = ServedPort("can", f"CAN bus {interface}/{channel}{' (FD)' if fd else ''}",
                            url, clock, _close=bus.shutdown)
        served.candump_interface = channel if channel.isidentifier() else "can0"
        served.gateway = CanGateway(_CanTap(bus, served), fd)  # type: ignore[arg-type]
        if interface == "virtual":
            served.notes.append("python-can's virtual bus reaches hosts in this process only")
        return served
    raise LinkError(f"{url!r}: serve answers on {SERVE_SCHEMES}")


def _open_pty(url: str, clock: Callable[[], int], baud: int, baud_given: bool) -> ServedPort:
    master, slave = os.openpty()
    try:
        tty.setraw(slave)  # 8 bits, no echo, no line editing, before any host opens it
        path = os.ttyname(slave)
    except OSError as exc:
        os.close(master)
        os.close(slave)
        raise LinkError(f"{url!r}: cannot set up a pty pair: {exc}") from None
    port = FdPort(master)

    def close() -> None:
        port.close()
        os.close(slave)  # held open so the pty survives a host that comes and goes

    host_url = f"serial://{path}" + (f"?baud={baud}" if baud_given else "")
    served = ServedPort("serial", f"pty {path} (raw 8N1)", host_url, clock, _close=close)
    served.gateway = SerialGateway(_FaultyStream(port, served))
    return served


def _open_tcp(url: str, clock: Callable[[], int], bind: str | None) -> ServedPort:
    rest = url[len("tcp://"):]
    hostpart, sep, port_text = rest.rpartition(":")
    if not sep or "?" in rest or "/" in rest:
        raise LinkError(f"{url!r}: the TCP endpoint is tcp://:PORT (the address comes from "
                        f"--bind, default {DEFAULT_BIND})")
    if hostpart:
        raise LinkError(f"{url!r}: give the listen address with --bind ADDR, not in the URL "
                        f"(tcp://:PORT; default {DEFAULT_BIND}, loopback only)")
    try:
        port_no = int(port_text)
        if not 0 <= port_no <= 65535:
            raise ValueError
    except ValueError:
        raise LinkError(f"{url!r}: PORT must be 0..65535 (0: any free port)") from None
    address = bind or DEFAULT_BIND
    try:
        port = TcpServerPort(address, port_no)
    except OSError as exc:
        raise LinkError(f"{url!r}: cannot listen on {address}:{port_no}: {exc}") from None
    host, number = port.address
    scope = ("loopback only; --bind ADDR to listen elsewhere" if bind is None
             else f"--bind {bind}: reachable from other machines" if address not in
             ("127.0.0.1", "localhost", "::1") else f"--bind {bind}")
    served = ServedPort("tcp", f"TCP {host}:{number} ({scope})",
                        f"serial://socket://{'127.0.0.1' if host == '0.0.0.0' else host}:"
                        f"{number}", clock, _close=port.close)
    served.gateway = SerialGateway(_FaultyStream(port, served))
    return served


# --- the served robot -------------------------------------------------------------------
@dataclass
class SafeEntry:
    """A unit entering its safe state while served."""

    unit: str
    t_ns: int  #: virtual time since serve started
    since_last_request_ns: int | None  #: since the gateway last served a request

    def as_dict(self) -> dict[str, Any]:
        return {"unit": self.unit, "t_s": self.t_ns * 1e-9,
                "since_last_request_ms": None if self.since_last_request_ns is None
                else self.since_last_request_ns / 1e6}


@dataclass
class ServeReport:
    """What a serve session did (times in ns unless named otherwise)."""

    link: str
    host_url: str
    virtual_ns: int = 0
    wall_ns: int = 0
    batches: int = 0
    lag_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    #: Virtual time of each lag's batch.
    lag_t_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    requests_served: int = 0
    frames_received: int = 0
    frames_sent: int = 0
    crc_errors: int = 0
    decode_errors: int = 0
    sequence_gaps: int = 0
    lost_units: int = 0
    t_release_ns: int | None = None
    releases_ns: list[int] = field(default_factory=list)
    restands_ns: list[int] = field(default_factory=list)
    safe_entries: list[SafeEntry] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    stopped_by: str = ""

    def lag_us(self, percent: float) -> float:
        return float(np.percentile(self.lag_ns, percent)) / 1e3 if self.lag_ns.size else 0.0

    @property
    def max_lag_us(self) -> float:
        return float(self.lag_ns.max()) / 1e3 if self.lag_ns.size else 0.0

    @property
    def real_time_factor(self) -> float | None:
        """Virtual time over wall time (1.0: kept up; below: fell behind)."""
        return self.virtual_ns / self.wall_ns if self.wall_ns else None

    def sessions(self) -> list[dict[str, Any]]:
        """Per host session (a release to the next restand, or the end): its times and
        the lag while it ran (p50/p99/max, us; batches more than a period late)."""
        out = []
        for t0 in self.releases_ns:
            restand = next((t for t in self.restands_ns if t > t0), None)
            t1 = self.virtual_ns if restand is None else restand
            lag = self.lag_ns[(self.lag_t_ns >= t0) & (self.lag_t_ns < t1)]
            out.append({
                "release_s": t0 * 1e-9, "end_s": t1 * 1e-9,
                "ended_by": "stop" if restand is None else "restand",
                "lag_us": {"p50": float(np.percentile(lag, 50)) / 1e3 if lag.size else 0.0,
                           "p99": float(np.percentile(lag, 99)) / 1e3 if lag.size else 0.0,
                           "max": float(lag.max()) / 1e3 if lag.size else 0.0,
                           "batches_later_than_period": int((lag > PERIOD_NS).sum())}})
        return out

    def as_dict(self) -> dict[str, Any]:
        late = int((self.lag_ns > PERIOD_NS).sum()) if self.lag_ns.size else 0
        return {
            "link": self.link, "host_url": self.host_url, "stopped_by": self.stopped_by,
            "virtual_time_s": self.virtual_ns * 1e-9, "wall_time_s": self.wall_ns * 1e-9,
            "real_time_factor": self.real_time_factor,
            "periods": self.virtual_ns // PERIOD_NS,
            "lag_us": {"p50": self.lag_us(50), "p99": self.lag_us(99), "max": self.max_lag_us,
                       "batches": self.batches, "batches_later_than_period": late,
                       "histogram": histogram_dict(latency_histogram(self.lag_ns))},
            "requests_served": self.requests_served,
            "frames": {"received": self.frames_received, "sent": self.frames_sent,
                       "crc_errors": self.crc_errors, "decode_errors": self.decode_errors,
                       "sequence_gaps": self.sequence_gaps, "lost_units": self.lost_units},
            "release_s": None if self.t_release_ns is None else self.t_release_ns * 1e-9,
            "releases_s": [t * 1e-9 for t in self.releases_ns],
            "restands_s": [t * 1e-9 for t in self.restands_ns],
            "sessions": self.sessions(),
            "safe_state_entries": [e.as_dict() for e in self.safe_entries],
            "faults": self.faults, "notes": self.notes,
        }

    def format(self) -> str:
        d = self.as_dict()
        lines = [
            f"served {d['virtual_time_s']:.3f} s of robot time in {d['wall_time_s']:.3f} s "
            f"of wall time ({d['periods']} periods, real-time factor "
            f"{(self.real_time_factor or 0):.3f}); stopped by {self.stopped_by}",
            f"lag behind real time: p50 {d['lag_us']['p50']:.0f} us, p99 "
            f"{d['lag_us']['p99']:.0f} us, max {d['lag_us']['max']:.0f} us; "
            f"{d['lag_us']['batches_later_than_period']} of {self.batches} batches more than "
            f"one period late",
            f"requests served {self.requests_served}; frames received {self.frames_received}, "
            f"sent {self.frames_sent}; CRC errors {self.crc_errors}, decode errors "
            f"{self.decode_errors}, sequence gaps {self.sequence_gaps}, lost {self.lost_units}",
            "released at " + (", ".join(f"{t:.4f} s" for t in d["releases_s"]) or "-")
            + ("; back on the stand at " + ", ".join(f"{t:.4f} s" for t in d["restands_s"])
               if self.restands_ns else ""),
        ]
        for i, ses in enumerate(d["sessions"], 1):
            lag = ses["lag_us"]
            lines.append(f"host session {i}: {ses['release_s']:.4f}..{ses['end_s']:.4f} s "
                         f"(ended by {ses['ended_by']}), lag p50 {lag['p50']:.0f} us, p99 "
                         f"{lag['p99']:.0f} us, max {lag['max']:.0f} us, "
                         f"{lag['batches_later_than_period']} batches more than a period late")
        if self.safe_entries:
            lines.append("safe-state entries: " + "; ".join(
                f"{e.unit} at {e.t_ns * 1e-9:.4f} s"
                + ("" if e.since_last_request_ns is None
                   else f" ({e.since_last_request_ns / 1e6:.1f} ms after the last request)")
                for e in self.safe_entries))
        else:
            lines.append("safe-state entries: none")
        lines += [f"fault: {f}" for f in self.faults] + [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


class ServedRobot:
    """An :class:`EmulatedRobot` answering on a real link, paced by the wall clock.

    Build it, print :attr:`port` ``.host_url``, then :meth:`serve`; it closes the
    port and writes its logs when serving stops.
    """

    def __init__(self, scenario: Scenario, url: str, bind: str | None = None) -> None:
        self.scenario = scenario
        self.url = url
        spec = spec_from_scenario(scenario)
        self.spec = spec
        self.sched = Scheduler()
        sched = self.sched
        initial = TabulatedTrajectory(plan_trajectory(spec, estimated_params(spec)),
                                      PERIOD_NS).sample(0)
        self.port = open_served_port(url, lambda: sched.now_ns, bind)
        try:
            self.robot = EmulatedRobot(spec, sched, initial, self._poll)
            self.report = ServeReport(url, self.port.host_url, notes=list(self.port.notes))
            self._apply_faults()
        except BaseException:
            self.port.close()
            raise
        self._warm_up()
        self.recorder = Recorder(scenario.joint_names, capacity=RECORDER_BLOCK_ROWS)
        self._names = [*self.robot.plant.mechanics.joint_names, "sensor"]
        self._safe = np.zeros(regmap.N_UNITS, bool)
        self._all_units = self.robot.all_units
        self._mems = [u.dpram.mem for u in self.robot.units]
        self._words = np.empty((regmap.N_JOINT_UNITS, 4), np.int64)
        self._single = self.spec.configuration == "single_support"
        self._last_request_ns: int | None = None
        self._all_safe_since: int | None = None
        self._nan6 = np.full(6, np.nan)
        sched.every(0, PERIOD_NS, self._probe, PRIO_PROBE)

    def _warm_up(self) -> None:
        """Run the same robot in process, behind the same kind of gateway, through a
        host's start-up and :data:`WARM_UP_NS` after the release, and throw it away.

        Every first call (numba kernels loaded from their cache, lazy imports and
        set-up) then happens here and not while a host is served: a first CONFIG or
        SETPOINTS would otherwise stall the wall-clock loop for tens of ms, long
        enough for the units' 10 ms safe timeout to run out in virtual time.
        """
        if self.port.kind == "can":
            query = self.url.partition("?")[2]
            url = f"can://virtual/lucy-hil-warm-up-{os.getpid()}-{id(self)}" + (
                f"?{query}" if query else "")
        else:
            url = "serial://pty"  # the serial gateway, as for tcp:// and devices
        with Testbench(replace(self.spec, link_url=url, duration_s=None)) as bench:
            bench.run_until(WARM_UP_NS)

    def _apply_faults(self) -> None:
        for fault in self.scenario.timed_faults():
            if fault.kind in ROBOT_FAULTS:
                self.robot.apply(fault)
            elif fault.kind in ("link_loss", "usb_corrupt"):
                self._medium_fault(fault)
            else:
                self.report.notes.append(f"{fault.kind} is a host fault: not applied by serve "
                                         f"(lucy-hil run --link applies it)")

    def _medium_fault(self, fault: Any) -> None:
        hook: MediumFault
        if fault.kind == "link_loss":
            hook, text = lose_all, f"link lost for {fault.duration_ns / 1e6:g} ms"
        else:
            def count() -> None:
                self.port.corrupted_units += 1
            hook = corrupter(self.spec.seed, fault.fraction, count)
            text = f"{fault.fraction:.1%} of the served {self.port.kind} units corrupted"

        def start(t: int) -> None:
            self.port.fault = hook
            self.robot.events.append((t, text))

        def stop(t: int) -> None:
            self.port.fault = None
            self.robot.events.append((t, text + ": over"))
        self.robot.at(fault.at_ns, start)
        self.robot.at(fault.at_ns + fault.duration_ns, stop)

    # --- events on the robot's clock -------------------------------------------------------
    def _poll(self, t: int, bus: ParallelBus) -> None:
        gw = self.port.gateway
        assert gw is not None
        if gw.poll(t, bus):
            self._last_request_ns = t
            robot = self.robot
            if robot.t_release_ns is None and all(
                    u.dpram.peek(regmap.SP_FLAGS) & _RUN_MASK == _RUN_FLAGS
                    and u.status & _UP_MASK == regmap.ST_ENABLED for u in robot.units):
                robot.t_release_ns = t
                self.report.releases_ns.append(t)
                self.sched.at(t, robot.release, PRIO_FAULT)

    def _probe(self, t: int) -> None:
        """Once per period: safe-state entries, the stand, one row of the log (the
        units' pressure words read straight from their DPRAM arrays: this runs 2000
        times a second on the wall clock)."""
        robot = self.robot
        plant = robot.plant
        plant.advance_to(t)
        status = np.array([u.status for u in self._all_units], np.int64)
        safe = (status & regmap.ST_SAFE) != 0
        if (safe != self._safe).any():
            for u in np.flatnonzero(safe & ~self._safe):
                since = None if self._last_request_ns is None else t - self._last_request_ns
                self.report.safe_entries.append(SafeEntry(self._names[u], t, since))
            self._safe = safe
        if robot.released and safe[:regmap.N_JOINT_UNITS].all():
            if self._all_safe_since is None:
                self._all_safe_since = t
            elif t - self._all_safe_since >= RESTAND_AFTER_NS:
                robot.restand(t)
                self.report.restands_ns.append(t)
                self._all_safe_since = None
        else:
            self._all_safe_since = None
        words = self._words
        for i, m in enumerate(self._mems):
            words[i] = m[VAL, _TM_P_FIRST:_TM_P_FIRST + 4]
        mbar = ((words + 0x8000) & 0xFFFF) - 0x8000  # int16 two's complement
        mech = plant.mechanics
        dx, tau = plant.derivatives()
        q, w = plant.x[0:6], plant.x[6:12]
        zmp = mech.ground_reaction_fast(q, w, dx[6:12])[2] if self._single else np.nan
        n_in, n_out = plant.valve_counts_open()
        nan6 = self._nan6
        self.recorder.record(
            t, q_des_rad=nan6, qd_des_rad_s=nan6, q_meas_rad=nan6, tau_ff_nm=nan6,
            p_des_pa=mbar[:, 2:].ravel() * regmap.PA_PER_MBAR,
            p_meas_pa=mbar[:, :2].ravel() * regmap.PA_PER_MBAR,
            unit_status=status, safe=safe,
            q_rad=mech.rel_matrix @ q + mech.rel_offset, qd_rad_s=mech.rel_matrix @ w,
            tau_nm=tau, p_pa=plant.x[12:24], valves=n_in - n_out, zmp_x_m=zmp,
            body_angle_rad=plant.sensor_body_angle(), air_drawn_kg=plant.air_drawn_kg)

    # --- serving -------------------------------------------------------------------------------
    def serve(self, duration_s: float | None = None, stop: threading.Event | None = None,
              out_dir: str | Path | None = None,
              clock_ns: Callable[[], int] = time.monotonic_ns, *, cpu: int | None = None,
              rt_priority: int | None = None) -> ServeReport:
        """Serve until ``stop`` is set, ``duration_s`` of wall time passed, or Ctrl-C;
        then close the port, write the logs and return the report.

        ``cpu``, ``rt_priority``: pin the loop and run it SCHED_FIFO, when permitted
        (:func:`host_pc.realtime.apply_realtime`; what was applied is in the notes).
        """
        if duration_s is not None and duration_s <= 0:
            raise ParameterError(f"duration must be > 0 s, got {duration_s}")
        end_ns = None if duration_s is None else int(duration_s * 1e9)
        sched = self.sched
        lags = array("q")
        lag_at = array("q")  # virtual time of each batch's first event
        report = self.report
        # Long-lived set-up objects leave the collector's generations: a full collection
        # then walks only what serving allocates (milliseconds, not tens).
        gc.collect()
        gc.freeze()
        setup, restore_setup = apply_realtime(cpu, rt_priority)
        report.notes.append(f"affinity: {setup.affinity}; scheduler: {setup.scheduler}; "
                            f"{setup.timer_slack}")
        t0 = clock_ns()
        try:
            while stop is None or not stop.is_set():
                now = clock_ns() - t0
                if end_ns is not None and now >= end_ns:
                    now = end_ns
                nxt = sched.next_event_ns()
                if nxt is not None and nxt <= now:
                    lags.append(now - nxt)
                    lag_at.append(nxt)
                    sched.run_until(now)
                if end_ns is not None and now >= end_ns:
                    break
                nxt = sched.next_event_ns()
                if nxt is None:
                    break
                wait = nxt - (clock_ns() - t0)
                if wait > SPIN_BELOW_NS:
                    time.sleep((wait - SPIN_BELOW_NS // 2) * 1e-9)
            if not report.stopped_by:  # a signal handler may have named itself
                report.stopped_by = ("stop request" if stop is not None and stop.is_set()
                                     else "duration")
        except KeyboardInterrupt:
            report.stopped_by = "Ctrl-C"
        finally:
            report.wall_ns = clock_ns() - t0
            report.virtual_ns = sched.now_ns
            report.lag_ns = np.array(lags, np.int64)
            report.lag_t_ns = np.array(lag_at, np.int64)
            report.batches = len(lags)
            gc.unfreeze()
            restore_setup()
            self._finish(out_dir)
        return report

    def _finish(self, out_dir: str | Path | None) -> None:
        self.port.close()
        r = self.report
        gw = self.port.gateway
        assert gw is not None
        st = gw.stats
        r.requests_served = gw.requests_served
        r.frames_received, r.frames_sent = st.frames_received, st.frames_sent
        r.crc_errors, r.decode_errors = st.crc_errors, st.decode_errors
        r.sequence_gaps, r.lost_units = st.sequence_gaps, self.port.lost_units
        r.releases_ns = [t for t in r.releases_ns if t <= r.virtual_ns]
        r.t_release_ns = r.releases_ns[0] if r.releases_ns else None
        t_rel = r.t_release_ns or 0  # the scenario's faults belong to the first run
        for t_ev, text in self.robot.events:
            if text != "release":
                r.faults.append(f"{(t_ev + t_rel) * 1e-9:.4f} s: {text}")
                self.recorder.event(t_ev + t_rel, FAULT_EVENT, "serve", text=text)
        for t in r.releases_ns:
            self.recorder.event(t, "release", "stand")
        for t in r.restands_ns:
            self.recorder.event(t, "restand", "stand")
        if out_dir is None:
            return
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        log = out / "run.mcap"
        write_run_log(log, self.recorder.as_arrays(), self.scenario.joint_names,
                      events=self.recorder.events, groups=("units", "plant"),
                      metadata={"scenario": self.scenario.name, "seed": str(self.scenario.seed),
                                "side": "robot (lucy-hil serve)", "link": self.url})
        r.files.append(log)
        if self.port.kind == "can":
            trace = out / "bus.candump"
            write_candump(trace, self.port.trace, self.port.candump_interface)
            r.files.append(trace)
        stats = out / "serve.json"
        with atomic_output(stats) as f:
            f.write(json.dumps(r.as_dict(), indent=2).encode())
        r.files.append(stats)
