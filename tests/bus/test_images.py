"""The word-image paths (decode_image, feed_images, recv_latest_image, send_image)
against the message paths they shortcut: the same words, checks and counters."""

from __future__ import annotations

import random
from collections import deque
from typing import Any

import numpy as np
import pytest

from bus import frame, golden, mutate
from bus.can_framing import CanFraming
from bus.cobs_framing import CobsFraming
from bus.endpoint import Endpoint, Framing
from bus.errors import BusProtocolError
from bus.link import Link, LinkUrl
from bus.load import LoadReport
from bus.messages import BS_PRESENT, SPECS, MsgType, spec_of

FRAMINGS = {"fx2": frame.CoreFraming, "serial": CobsFraming,
            "can-fd": lambda: CanFraming(True), "can-classic": lambda: CanFraming(False)}
ALL_TYPES = frozenset(int(t) for t in MsgType)


def _image(msg: Any) -> np.ndarray:
    return np.array(spec_of(msg).image(msg), np.uint16)


@pytest.mark.parametrize("name", sorted(golden.CORE))
def test_decode_image_is_the_image_of_decode(name: str) -> None:
    msg, seq = golden.MESSAGES[name]
    data = bytes.fromhex(golden.CORE[name])
    got_seq, mtype, image = frame.decode_image(data)
    assert (got_seq, mtype) == (seq, spec_of(msg).mtype)
    assert image.dtype == np.uint16 and np.array_equal(image, _image(msg))
    # and back: the image encodes to the golden bytes, as an array or as ints
    assert frame.encode_image(spec_of(msg).mtype, seq, image) == data
    assert frame.encode_image(spec_of(msg).mtype, seq, image.tolist()) == data


def test_encode_image_refuses_an_array_of_another_shape_or_type() -> None:
    image = _image(golden.SETPOINTS)
    with pytest.raises(ValueError, match="uint16"):
        frame.encode_image(MsgType.SETPOINTS, 1, image.astype(np.int64))
    with pytest.raises(ValueError, match="uint16"):
        frame.encode_image(MsgType.SETPOINTS, 1, image[:-1])


def test_decode_image_checks_as_decode_does() -> None:
    """Random damage (CRC kept and resealed): the same verdict, the same error."""
    rng = random.Random(11)
    base = [bytes.fromhex(h) for h in golden.CORE.values()]
    for i in range(3000):
        unit = rng.choice(base)
        bad = mutate.mutate(unit, rng) if i % 2 else mutate.mutate_resealed(unit, rng)
        try:
            seq, msg = frame.decode(bad)
        except BusProtocolError as exc:
            with pytest.raises(type(exc)) as got:
                frame.decode_image(bad)
            assert str(got.value) == str(exc)
            continue
        got_seq, mtype, image = frame.decode_image(bad)
        assert (got_seq, mtype) == (seq, spec_of(msg).mtype)
        assert np.array_equal(image, _image(msg))


def _stream(framing: Framing, rng: random.Random, n: int) -> list[Any]:
    """Reply units: every golden reply renumbered, some damaged, lost, repeated."""
    out: list[Any] = []
    seq = 100
    # a TELEMETRY reply whose first block is present but not fresh (a stale block)
    stale = golden.TELEMETRY._replace(status=(BS_PRESENT, *golden.TELEMETRY.status[1:]))
    for _ in range(n):
        msg = rng.choice((golden.TELEMETRY, golden.TELEMETRY, stale, golden.IDENTITY))
        r = rng.random()
        seq += 1 if r > 0.05 else rng.choice((0, 2, -1, 3000))
        units = framing.encode(msg, seq & 0xFFFF)
        r = rng.random()
        if r < 0.08:  # one unit damaged
            k = rng.randrange(len(units))
            units[k] = mutate.mutate(units[k], rng)
        elif r < 0.11:  # one lost
            del units[rng.randrange(len(units))]
        out += units
    return out


@pytest.mark.parametrize("name", sorted(FRAMINGS))
def test_feed_images_accepts_and_counts_as_feed_does(name: str) -> None:
    units = _stream(FRAMINGS[name](), random.Random(5), 400)
    by_msg, by_image = Endpoint(FRAMINGS[name](), "host"), Endpoint(FRAMINGS[name](), "host")
    by_msg.last_request_seq = by_image.last_request_seq = 0  # some replies are stale
    n = 0
    for t, u in enumerate(units):
        frames = by_msg.feed(u, t)
        images = by_image.feed_images(u, t)
        assert [(f.seq, int(spec_of(f.msg).mtype), f.t_ns) for f in frames] == \
            [(f.seq, f.mtype, f.t_ns) for f in images]
        for f, g in zip(frames, images, strict=True):
            assert np.array_equal(_image(f.msg), g.image)
        n += len(frames)
    assert n > 250
    assert by_msg.stats.as_dict() == by_image.stats.as_dict()
    assert by_msg.stats.stale_replies > 0 and by_msg.stats.stale_blocks > 0


class QueueLink(Link):
    """A link whose medium is a queue: ``inbox`` is what arrives, ``sent`` what left."""

    scheme = "queue"

    def __init__(self, framing: Framing) -> None:
        super().__init__("queue://", framing)
        self.inbox: deque[Any] = deque()
        self.sent: list[Any] = []
        self.units_read = 0

    @classmethod
    def from_url(cls, u: LinkUrl) -> Link:
        raise NotImplementedError

    @classmethod
    def check(cls, u: LinkUrl) -> LoadReport:
        raise NotImplementedError

    def _write_unit(self, unit: Any) -> None:
        self.sent.append(unit)

    def _read_unit(self, timeout_ns: int) -> Any | None:
        if not self.inbox:
            return None
        self.units_read += 1
        return self.inbox.popleft()

    def _unit_t_ns(self) -> int:  # arrival "times" that two links share
        return self.units_read


@pytest.mark.parametrize("name", sorted(FRAMINGS))
def test_recv_latest_image_is_recv_latest_as_an_image(name: str) -> None:
    units = _stream(FRAMINGS[name](), random.Random(8), 300)
    a, b = QueueLink(FRAMINGS[name]()), QueueLink(FRAMINGS[name]())
    rng = random.Random(1)
    i = 0
    while i < len(units):
        take = rng.randrange(0, 12)
        a.inbox.extend(units[i:i + take])
        b.inbox.extend(units[i:i + take])
        i += take
        if rng.random() < 0.2:  # a reply decoded by recv() and not taken yet
            f, g = a.recv(), b.recv()
            assert (f is None) == (g is None)
            if f is not None and g is not None:
                a._ready.appendleft(f)
                b._ready.appendleft(g)
        frame_ = a.recv_latest()
        got = b.recv_latest_image()
        assert (frame_ is None) == (got is None)
        if frame_ is not None and got is not None:
            assert (got.seq, got.mtype, got.t_ns) == (frame_.seq, int(spec_of(frame_.msg).mtype),
                                                    frame_.t_ns)
            assert np.array_equal(got.image, _image(frame_.msg))
    assert a.stats.as_dict() == b.stats.as_dict()
    a.close()
    b.close()


@pytest.mark.parametrize("name", sorted(FRAMINGS))
def test_recv_all_images_is_recv_all_as_images(name: str) -> None:
    """Every reply, in order, with the same words, sequence numbers, times and counters
    as recv_all's messages (a reply already decoded by recv() included)."""
    units = _stream(FRAMINGS[name](), random.Random(9), 300)
    a, b = QueueLink(FRAMINGS[name]()), QueueLink(FRAMINGS[name]())
    rng = random.Random(2)
    i = taken = 0
    while i < len(units):
        take = rng.randrange(0, 12)
        a.inbox.extend(units[i:i + take])
        b.inbox.extend(units[i:i + take])
        i += take
        if rng.random() < 0.2:
            f, g = a.recv(), b.recv()
            if f is not None and g is not None:
                a._ready.appendleft(f)
                b._ready.appendleft(g)
        frames, images = a.recv_all(), b.recv_all_images()
        assert [(f.seq, int(spec_of(f.msg).mtype), f.t_ns) for f in frames] == [
            (g.seq, g.mtype, g.t_ns) for g in images]
        for received, image in zip(frames, images, strict=True):
            assert np.array_equal(image.image, _image(received.msg))
        taken += len(frames)
    assert taken > 50 and a.stats.as_dict() == b.stats.as_dict()
    a.close()
    b.close()


@pytest.mark.parametrize("name", sorted(golden.MESSAGES))
def test_message_of_words_inverts_the_image(name: str) -> None:
    """A received word image (signed registers in two's complement) made a message again:
    the message it came from; and random words (negative registers among them) survive
    image -> message -> image."""
    msg, _ = golden.MESSAGES[name]
    spec = spec_of(msg)
    assert spec.message_of_words(_image(msg)) == msg
    rng = np.random.default_rng(5)  # random words: image -> message -> image is exact
    for _ in range(50):
        words = rng.integers(0, 1 << 16, spec.image_len, dtype=np.uint64).astype(np.uint16)
        words[0], words[1] = (words[0], words[1]) if spec.reply else (0, 0)
        for s_, _a, _b in spec.image_slices:  # block heads name their unit
            unit = spec.units[[sl[0] for sl in spec.image_slices].index(s_)]
            words[s_] = unit | (int(words[s_]) & (0xFF00 if spec.reply else 0))
        again = spec.message_of_words(words)
        assert np.array_equal(_image(again), words)


@pytest.mark.parametrize("name", sorted(FRAMINGS))
def test_send_image_sends_what_send_does(name: str) -> None:
    a, b = QueueLink(FRAMINGS[name]()), QueueLink(FRAMINGS[name]())
    for msg in (golden.SETPOINTS, golden.CONFIG, golden.IDENT_REQUEST, golden.SETPOINTS):
        mtype = spec_of(msg).mtype
        assert a.send(msg) == b.send_image(mtype, _image(msg))
    unit_bytes = a.endpoint.framing.unit_bytes
    assert [unit_bytes(u) for u in a.sent] == [unit_bytes(u) for u in b.sent]
    assert [bytes(getattr(u, "data", u)) for u in a.sent] == \
        [bytes(getattr(u, "data", u)) for u in b.sent]
    assert a.stats.as_dict() == b.stats.as_dict()
    with pytest.raises(TypeError, match="requests"):
        b.send_image(MsgType.TELEMETRY, _image(golden.TELEMETRY))
    a.close()
    b.close()
    assert SPECS[MsgType.SETPOINTS].image_len == len(_image(golden.SETPOINTS))
