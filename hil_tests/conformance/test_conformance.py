"""Conformance of a link and the robot behind it to docs/protocol.md.

Three groups, each parametrised by ``--link URL``:

* **codec**: the framing the URL selects — golden vectors (the bytes printed in
  docs/protocol.md), round trips of random messages, every single-bit flip
  caught, truncated / oversized / wrong-version / unknown-type / unknown-unit /
  wrong-length frames each counted under its own counter, random mutations;
* **robot**: the robot answers, identifies its units, applies setpoints, drops
  bad frames without taking their content, and applies the sequence rules
  (gaps, duplicates, reordering) — black-box, so it runs against real hardware;
* **host**: bad frames, duplicates, gaps and reordering from the robot's side
  are counted and dropped by the host link and never raise; stale and torn
  telemetry is flagged (needs an emulated robot).
"""

from __future__ import annotations

import random
from collections.abc import Callable
from typing import Any

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus import golden, mutate, regmap
from bus.can_framing import CanFraming
from bus.cobs_framing import CobsFraming
from bus.endpoint import Endpoint, Framing
from bus.messages import (
    BS_FRESH,
    BS_PRESENT,
    BS_TORN,
    GW_RX_ERROR,
    REPLY_TYPES,
    REQUEST_TYPES,
    SPECS,
    Message,
    MessageSpec,
    MsgType,
    Setpoints,
    Telemetry,
    setpoints,
)
from hil_tests.conformance.harness import Robot

ALL_TYPES = frozenset(int(t) for t in MsgType)


def _framing(robot: Robot) -> Framing:
    return robot.link.endpoint.framing


def _decode_all(framing: Framing, units: list[Any], accept: frozenset[int] = ALL_TYPES,
                ) -> list[Any]:
    dec = framing.decoder(accept)
    out: list[Any] = []
    for u in units:
        out += dec.feed(u)
    return out


def _messages(results: list[Any]) -> list[tuple[int, Message]]:
    return [r for r in results if isinstance(r, tuple)]


def _core_to_units(framing: Framing, core: bytes) -> list[Any]:
    """A (possibly damaged) core frame as the framing's units."""
    return [mutate.serial_of_core(core)] if isinstance(framing, CobsFraming) else [core]


def _needs_core(framing: Framing) -> None:
    if isinstance(framing, CanFraming):
        pytest.skip("a core-frame test; the CAN layout has its own")


# --- hypothesis strategies: any message of a type ----------------------------------------
_u16 = st.integers(0, 0xFFFF)
_i16 = st.integers(-0x8000, 0x7FFF)
_u8 = st.integers(0, 0xFF)


def _message_strategy(spec: MessageSpec) -> st.SearchStrategy[Message]:
    blocks = st.tuples(*[st.tuples(*[_i16 if s else _u16 for s in sg]) for sg in spec.signed])
    statuses = st.tuples(*[_u8 for _ in spec.units])
    return st.builds(lambda ack, flags, status, b: spec.build(ack, flags, status, list(b)),
                     _u16, _u8, statuses, blocks)


_any_request = st.one_of(*[_message_strategy(SPECS[t]) for t in sorted(REQUEST_TYPES)])
_any_reply = st.one_of(*[_message_strategy(SPECS[t]) for t in sorted(REPLY_TYPES)])


# === codec =====================================================================================
def test_golden_vectors(framing: Framing) -> None:
    """Encoders produce, and decoders accept, exactly the bytes of docs/protocol.md."""
    checked = 0
    for name, (msg, seq) in golden.MESSAGES.items():
        units = golden.golden_units(framing, name)
        if units is None:
            continue
        encoded = framing.encode(msg, seq)
        assert [framing.unit_bytes(u) for u in encoded] == [framing.unit_bytes(u) for u in units]
        for got, want in zip(encoded, units, strict=True):
            if isinstance(want, can.Message):
                assert (got.arbitration_id, bytes(got.data), got.is_fd) == \
                    (want.arbitration_id, bytes(want.data), want.is_fd), name
            else:
                assert got == want, name
        assert _messages(_decode_all(framing, units)) == \
            [(seq % framing.seq_modulus, msg)], name
        checked += 1
    assert checked >= 2


@given(msg=_any_request, seq=_u16)
def test_round_trip_requests(framing: Framing, msg: Message, seq: int) -> None:
    assert _decode_all(framing, framing.encode(msg, seq), frozenset(REQUEST_TYPES)) == \
        [(seq % framing.seq_modulus, msg)]


@given(msg=_any_reply, seq=_u16)
def test_round_trip_replies(framing: Framing, msg: Message, seq: int) -> None:
    assert _decode_all(framing, framing.encode(msg, seq), frozenset(REPLY_TYPES)) == \
        [(seq % framing.seq_modulus, msg)]


@pytest.mark.parametrize("name", ["SETPOINTS", "TELEMETRY", "IDENTITY"])
def test_every_single_bit_flip_is_caught(framing: Framing, name: str) -> None:
    """No single-bit error in any unit of a frame yields a message, and the next
    good frame still decodes (a bad frame never corrupts the decoder's state)."""
    msg, seq = golden.MESSAGES[name]
    units = framing.encode(msg, seq)
    flips = 0
    for i, unit in enumerate(units):
        for bit in range(mutate.n_bits(unit)):
            dec = framing.decoder(ALL_TYPES)
            bad = units[:i] + [mutate.flip_bit(unit, bit)] + units[i + 1:]
            results: list[Any] = []
            for u in bad:
                results += dec.feed(u)
            assert not _messages(results), f"{name}: flip of bit {bit} in unit {i} accepted"
            after: list[Any] = []
            for _ in range(2):
                after = []
                for u in units:
                    after += dec.feed(u)
            assert _messages(after) == [(seq % framing.seq_modulus, msg)]
            flips += 1
    assert flips == sum(mutate.n_bits(u) for u in units)


def _count(framing: Framing, role: str, units: list[Any]) -> tuple[Endpoint, int]:
    ep = Endpoint(framing, role)
    accepted = sum(len(ep.feed(u, 0)) for u in units)
    return ep, accepted


_CORE_CASES: dict[str, tuple[str, Callable[[bytes], bytes], str]] = {
    # name: (golden message, damage to its core frame, counter)
    "truncated": ("TELEMETRY", lambda f: f[:-7], "crc_errors"),
    "truncated-resealed": ("TELEMETRY", lambda f: mutate.reseal_core(f[:-6]), "length_errors"),
    "too-short": ("SETPOINTS", lambda f: f[:7], "length_errors"),
    "oversized": ("TELEMETRY", lambda f: mutate.reseal_core(f[:-2] * 3), "length_errors"),
    "extra-block": ("TELEMETRY", lambda f: mutate.reseal_core(f[:-2] + f[8:38]),
                    "length_errors"),
    "wrong-version": ("TELEMETRY", lambda f: mutate.reseal_core(b"\x30" + f[1:]),
                      "version_errors"),
    "unknown-type": ("TELEMETRY", lambda f: mutate.reseal_core(f[:1] + b"\x7f" + f[2:]),
                     "type_errors"),
    "wrong-direction": ("SETPOINTS", lambda f: f, "type_errors"),
    "unknown-unit": ("TELEMETRY", lambda f: mutate.reseal_core(f[:8] + b"\x09" + f[9:]),
                     "unit_errors"),
    "unit-out-of-place": ("TELEMETRY", lambda f: mutate.reseal_core(f[:8] + b"\x01" + f[9:]),
                          "unit_errors"),
    "wrong-block-count": ("TELEMETRY", lambda f: mutate.reseal_core(f[:6] + b"\x05" + f[7:]),
                          "length_errors"),
}


@pytest.mark.parametrize("case", sorted(_CORE_CASES))
def test_malformed_core_frames_are_counted_and_dropped(framing: Framing, case: str) -> None:
    _needs_core(framing)
    name, damage, counter = _CORE_CASES[case]
    bad = damage(bytes.fromhex(golden.CORE[name]))
    ep, accepted = _count(framing, "host", _core_to_units(framing, bad))
    assert accepted == 0
    assert getattr(ep.stats, counter) == 1, ep.stats
    assert ep.stats.decode_errors == 1
    good = golden.golden_units(framing, "TELEMETRY")
    assert good is not None
    assert [f.msg for u in good for f in ep.feed(u, 0)] == [golden.TELEMETRY]


def _can_cases(framing: CanFraming) -> dict[str, tuple[list[can.Message], str]]:
    tm = framing.encode(golden.TELEMETRY, golden.TELEMETRY_SEQ)
    gw = tm[-1]  # the frame carrying ack and the gateway word (flags | version << 8)
    d = next(f for f in framing.frames if f.can_id == gw.arbitration_id)
    gw_index = d.header + 2 * d.words.index(1)  # image word 1: flags | version << 8
    data = bytearray(gw.data)
    data[gw_index + 1] = 0x30
    wrong_version = mutate.reseal_can(mutate.clone(gw, data=bytes(data)))
    foreign_id = 0x239 if not framing.fd else 0x484
    return {
        "truncated": ([*tm[:-1], mutate.clone(gw, data=bytes(gw.data)[:-2])], "length_errors"),
        "oversized": ([*tm[:-1], mutate.clone(gw, data=bytes(gw.data) + bytes(16))],
                      "length_errors"),
        "wrong-version": ([*tm[:-1], wrong_version], "version_errors"),
        "unknown-unit": ([mutate.clone(tm[0], arbitration_id=foreign_id)], "foreign_frames"),
        "wrong-format": ([*tm[:-1], mutate.clone(gw, is_fd=not gw.is_fd)], "framing_errors"),
        "wrong-direction": (framing.encode(golden.SETPOINTS, 1), "type_errors"),
        "bad-crc": ([*tm[:-1], mutate.flip_bit(gw, 40)], "crc_errors"),
    }


@pytest.mark.parametrize("case", ["truncated", "oversized", "wrong-version", "unknown-unit",
                                  "wrong-format", "wrong-direction", "bad-crc"])
def test_malformed_can_frames_are_counted_and_dropped(framing: Framing, case: str) -> None:
    if not isinstance(framing, CanFraming):
        pytest.skip("a CAN-layout test")
    units, counter = _can_cases(framing)[case]
    ep, accepted = _count(framing, "host", units)
    assert accepted == 0
    assert getattr(ep.stats, counter) >= 1, ep.stats
    good = framing.encode(golden.TELEMETRY, golden.TELEMETRY_SEQ + 1)
    assert [f.msg for u in good for f in ep.feed(u, 0)] == [golden.TELEMETRY]


def test_random_mutations_never_raise_and_never_pass_as_other_data(framing: Framing) -> None:
    rng = random.Random(4)
    for name in ("SETPOINTS", "TELEMETRY", "IDENTITY"):
        msg, seq = golden.MESSAGES[name]
        units = framing.encode(msg, seq)
        for _ in range(300):
            ep = Endpoint(framing, "host" if SPECS[_type(msg)].reply else "robot")
            bad = [mutate.mutate(u, rng) if rng.random() < 0.5 else u for u in units]
            frames = [f for u in bad for f in ep.feed(u, 0)]
            for f in frames:  # a mutation that left the frame intact is the frame itself
                assert f.msg == msg


def _type(msg: Message) -> MsgType:
    from bus.messages import spec_of

    return spec_of(msg).mtype


# === robot (black box) ==========================================================================
def _sp(value: int) -> Setpoints:
    return setpoints([(regmap.SPF_ENABLE, value + u, 2000 + u, 10 * u) for u in range(6)])


def _echo_after(robot: Robot, msg: Setpoints) -> Telemetry:
    """Send ``msg`` until the telemetry shows every joint unit running it: the
    units echo the sequence of the previous send of the same values (a reply is
    read right after its own setpoint is written, before any unit took it)."""
    modulus = _framing(robot).seq_modulus
    prev = robot.exchange(msg).msg.ack  # type: ignore[union-attr]
    for _ in range(20):
        robot.settle()
        tm = robot.exchange(msg).msg
        assert isinstance(tm, Telemetry)
        if all((j.seq_echo - prev) % modulus == 0 for j in tm.joints):
            return tm
        prev = tm.ack
    raise AssertionError("units never echoed the setpoint sequence")


def test_robot_identifies_all_units(robot: Robot) -> None:
    ident = robot.link.identify(robot.reply_timeout_s)
    assert [u.unit for u in ident.units] == list(range(regmap.N_UNITS))
    assert ident.units[regmap.SENSOR_UNIT_INDEX].kind == regmap.KIND_SENSOR


def test_setpoints_reach_the_units(robot: Robot) -> None:
    tm = _echo_after(robot, _sp(100))
    assert all(s & BS_PRESENT for s in tm.status)
    if robot.fake is not None:  # the fake units track theta_des exactly
        assert [j.angle for j in tm.joints] == [100 + u for u in range(6)]
        assert [j.p1_des_mbar for j in tm.joints] == [2000 + u + 10 * u for u in range(6)]


def _sent_then_good(robot: Robot, bad_units: list[Any]) -> Telemetry:
    _echo_after(robot, _sp(200))
    for u in bad_units:
        robot.link.send_raw(u)
    robot.settle()
    tm = robot.exchange(_sp(300)).msg
    assert isinstance(tm, Telemetry)
    return tm


def test_robot_drops_bad_frames_and_keeps_the_last_good_setpoint(robot: Robot) -> None:
    """Damaged setpoint frames (carrying other values) are counted and dropped:
    the robot flags it in its next reply and the units never see their values."""
    framing = _framing(robot)
    ep = robot.link.endpoint
    bad: list[Any] = []
    evil = _sp(-7000)
    n_damaged = 0
    for bit in (3, 40, 100, 300):
        units = framing.encode(evil, ep.take_seq())
        bad += [mutate.flip_bit(units[0], bit % mutate.n_bits(units[0])), *units[1:]]
        n_damaged += 1
    if not isinstance(framing, CanFraming):
        core = framing.encode(evil, ep.take_seq())[0]
        core = mutate.core_of_serial(core) if isinstance(framing, CobsFraming) else core
        bad += _core_to_units(framing, mutate.reseal_core(b"\x30" + core[1:]))  # version 3
        bad += _core_to_units(framing, core[:-9])  # truncated
        n_damaged += 2
    tm = _sent_then_good(robot, bad)
    assert tm.flags & GW_RX_ERROR
    tm = _echo_after(robot, _sp(300))
    if robot.fake is not None:
        assert [j.angle for j in tm.joints] == [300 + u for u in range(6)]
    for _ in range(3):
        assert robot.exchange(_sp(300)).msg.flags & GW_RX_ERROR == 0  # type: ignore[union-attr]
    gw = robot.gateway_endpoint
    if gw is not None:
        # an identifier bit flipped makes a frame another node's (foreign) traffic
        assert gw.stats.decode_errors + gw.stats.foreign_frames >= n_damaged


def test_robot_sequence_rules(robot: Robot) -> None:
    """Duplicates and late (reordered) setpoints are dropped; a gap is accepted.
    Seen from outside: the units' sequence echo never goes back."""
    framing = _framing(robot)
    ep = robot.link.endpoint
    _echo_after(robot, _sp(10))
    a, b, c, d = (ep.take_seq() for _ in range(4))
    gw = robot.gateway_endpoint
    before = gw.stats.as_dict() if gw is not None else None
    for seq, value in ((a, 20), (a, 666), (d, 30), (b, 777), (c, 888)):
        for u in framing.encode(_sp(value), seq):
            robot.link.send_raw(u)
        robot.settle(2)
    ep.last_request_seq = d
    robot.link.recv_all()
    tm = _echo_after(robot, _sp(40))
    m = framing.seq_modulus
    assert all((j.seq_echo - d) % m <= m // 2 for j in tm.joints)
    if robot.fake is not None:
        assert [j.angle for j in tm.joints] == [40 + u for u in range(6)]
    if gw is not None and before is not None:
        after = gw.stats.as_dict()
        assert after["duplicates"] - before["duplicates"] == 1
        assert after["late_frames"] - before["late_frames"] == 2
        assert after["sequence_gaps"] - before["sequence_gaps"] >= 2


def _send_at(robot: Robot, msg: Message, seq: int) -> None:
    for u in _framing(robot).encode(msg, seq):
        robot.link.send_raw(u)
    robot.settle(2)


def test_robot_never_applies_late_setpoints_however_many(robot: Robot) -> None:
    """docs/protocol.md §7: a setpoint frame older than the newest accepted one (within
    the reorder window) is never applied, however many come in a row (the rule once
    took the third late frame in a row as a restarted host)."""
    m = _framing(robot).seq_modulus
    ep = robot.link.endpoint
    _echo_after(robot, _sp(70))
    newest = ep.take_seq()
    _send_at(robot, _sp(80), newest)
    gw = robot.gateway_endpoint
    before = gw.stats.as_dict() if gw is not None else None
    late = [(newest - k) % m for k in (3, 6, 9, 12, 15)]
    for i, seq in enumerate(late):
        _send_at(robot, _sp(900 + i), seq)
    robot.link.recv_all()
    # the next request continues after the newest: in order, no gap
    ep._next_seq = (newest + 1) % m
    tm = robot.exchange(_sp(80)).msg
    assert isinstance(tm, Telemetry)
    assert all((j.seq_echo - newest) % m <= m // 2 for j in tm.joints), \
        [j.seq_echo for j in tm.joints]
    if robot.fake is not None:  # the units still hold the newest values, not a late one
        assert [j.angle for j in tm.joints] == [80 + u for u in range(6)]
    if gw is not None and before is not None:
        after = gw.stats.as_dict()
        assert after["late_frames"] - before["late_frames"] == len(late)
        assert after["resyncs"] == before["resyncs"]


def test_a_restarted_host_resyncs_through_identify(robot: Robot) -> None:
    """A host that starts again numbers its frames just behind the old newest; its
    IDENT_REQUEST is always accepted and restarts the tracking, so its setpoints
    apply at once (docs/protocol.md §7)."""
    m = _framing(robot).seq_modulus
    ep = robot.link.endpoint
    _echo_after(robot, _sp(110))
    newest = ep.take_seq()
    _send_at(robot, _sp(120), newest)
    robot.link.recv_all()
    ep._next_seq = (newest - 10) % m  # the new session's numbers: behind the old ones
    ident = robot.link.identify(robot.reply_timeout_s)
    assert len(ident.units) == regmap.N_UNITS
    tm = _echo_after(robot, _sp(130))
    assert all((j.seq_echo - newest) % m > m // 2 for j in tm.joints)  # behind: the new ones
    if robot.fake is not None:
        assert [j.angle for j in tm.joints] == [130 + u for u in range(6)]


def test_robot_survives_garbage(robot: Robot) -> None:
    framing = _framing(robot)
    rng = random.Random(9)
    units = framing.encode(_sp(5), robot.link.endpoint.take_seq())
    for _ in range(120):
        robot.link.send_raw(mutate.mutate(rng.choice(units), rng))
        robot.settle(1)  # a pty moves bytes in the kernel's own time: let the robot drain
    robot.settle()
    if isinstance(framing, CobsFraming):
        robot.link.send_raw(b"\x00")  # end any frame the garbage left open
    robot.link.identify(robot.reply_timeout_s)
    _echo_after(robot, _sp(50))


# === host side ===================================================================================
def _reply_units(robot: Robot, tm: Telemetry, seq: int) -> list[Any]:
    return _framing(robot).encode(tm, seq)


def test_host_counts_and_drops_bad_frames_never_raises(inside: Robot) -> None:
    robot = inside
    framing = _framing(robot)
    link = robot.link
    _echo_after(robot, _sp(1))
    link.recv_all()
    st0 = link.stats.as_dict()
    rng = random.Random(3)
    good = _reply_units(robot, golden.TELEMETRY, 0x7000)
    frames = []
    for _ in range(100):
        for u in good:
            robot.inject_to_host(mutate.mutate(u, rng))
        frames += link.recv_all()  # the host keeps reading, as it does every period
    for bit in range(0, mutate.n_bits(good[0]), 97):
        robot.inject_to_host(mutate.flip_bit(good[0], bit))
        for u in good[1:]:
            robot.inject_to_host(u)
        frames += link.recv_all()
    if isinstance(framing, CobsFraming):
        robot.inject_to_host(b"\x00")
    frames += link.recv_all()
    for f in frames:
        assert f.msg == golden.TELEMETRY
    st1 = link.stats.as_dict()
    assert sum(st1[k] - st0[k] for k in ("crc_errors", "length_errors", "framing_errors",
                                          "version_errors", "type_errors", "unit_errors",
                                          "incomplete", "foreign_frames")) > 0
    tm = _echo_after(robot, _sp(2))
    assert all(s & BS_PRESENT for s in tm.status)


def test_host_sequence_rules(inside: Robot) -> None:
    robot = inside
    link = robot.link
    _echo_after(robot, _sp(1))
    link.recv_all()
    newest = link.endpoint._rx.newest
    assert newest is not None
    m = _framing(robot).seq_modulus
    r = (newest + 100) % m
    st0 = link.stats.as_dict()
    order = [r, r, (r + 3) % m, (r + 1) % m, (r + 4) % m]
    for seq in order:
        for u in _reply_units(robot, golden.TELEMETRY, seq):
            robot.inject_to_host(u)
    got = [f.seq for f in link.recv_all()]
    assert got == [r, (r + 3) % m, (r + 4) % m]
    st1 = link.stats.as_dict()
    assert st1["duplicates"] - st0["duplicates"] == 1
    assert st1["late_frames"] - st0["late_frames"] == 1
    assert st1["sequence_gaps"] - st0["sequence_gaps"] == 99 + 2
    assert st1["stale_replies"] - st0["stale_replies"] == 3


def test_stale_and_torn_telemetry_is_flagged_with_the_last_good_copy(inside: Robot) -> None:
    robot = inside
    assert robot.fake is not None
    tm0 = _echo_after(robot, _sp(60))
    unit = robot.fake.units[2]
    assert unit is not None
    unit.frozen = True
    robot.exchange(_sp(61))
    stale0 = robot.link.stats.stale_blocks
    tm = robot.exchange(_sp(62)).msg
    assert isinstance(tm, Telemetry)
    assert tm.status[2] & BS_PRESENT and not tm.status[2] & BS_FRESH
    assert tm.status[3] & BS_FRESH
    assert tm.joints[2].tick == robot.exchange(_sp(62)).msg.joints[2].tick  # type: ignore
    assert robot.link.stats.stale_blocks > stale0
    unit.frozen = False
    unit.begin_torn_write()
    unit.frozen = True
    tm = robot.exchange(_sp(63)).msg
    assert isinstance(tm, Telemetry)
    assert tm.status[2] & BS_TORN
    assert tm.joints[2].angle == tm0.joints[2].angle  # the last good copy, not a torn one
    unit.frozen = False
    tm = _echo_after(robot, _sp(64))
    assert tm.status[2] & BS_FRESH and not tm.status[2] & BS_TORN
