"""The host over a link tells replies measured on serve's stand from the free robot's
(hil_tests.host_run._TapLink.on_stand): their ZMP is not the robot's."""

from __future__ import annotations

from typing import Any

import numpy as np

from bus import messages, regmap
from bus.messages import ImageFrame
from hil_tests.host_run import _JOINT_STATUS_WORDS, _SENSOR_TICK_WORD, _TapLink

_TM = messages.SPECS[messages.MsgType.TELEMETRY]


def _reply(ack: int, tick: int, down: tuple[int, ...] = ()) -> ImageFrame:
    """A TELEMETRY reply to request ``ack`` with the sensor's ``tick``; the joint units
    in ``down`` not running (reset), the others enabled."""
    image = np.zeros(_TM.image_len, np.uint16)
    image[0] = ack
    image[_SENSOR_TICK_WORD] = tick
    for u, i in enumerate(_JOINT_STATUS_WORDS):
        image[i] = regmap.ST_RESET if u in down else regmap.ST_ENABLED
    return ImageFrame(ack, int(messages.MsgType.TELEMETRY), image, 0)


def _tap(first_seq: int) -> _TapLink:
    tap = _TapLink(link=None)  # type: ignore[arg-type]
    tap._sent(first_seq)  # period 0's request
    return tap


def _classify(tap: _TapLink, replies: list[Any]) -> list[bool]:
    out = []
    for r in replies:
        tap._took([r])
        out.append(tap.on_stand(r))
    return out


def test_a_unit_that_enables_late_moves_the_release_to_a_later_request() -> None:
    # period 0's reply (request 10) shows unit 2 still in reset: serve keeps the stand;
    # request 11's reply shows every unit running: serve lets go after serving it, so
    # that reply (a new sensor sample, taken on the stand) is the stand's too, and so is
    # request 12's while the sensor has not sampled again; request 13's is free.
    tap = _tap(10)
    got = _classify(tap, [_reply(10, 100, down=(2,)), _reply(11, 101), _reply(12, 101),
                          _reply(13, 102), _reply(14, 103)])
    assert got == [True, True, True, False, False]


def test_every_unit_running_at_period_0_releases_there() -> None:
    tap = _tap(10)
    assert _classify(tap, [_reply(10, 100), _reply(11, 100), _reply(12, 101)]) == [
        True, True, False]


def test_replies_to_the_start_up_never_release_and_a_later_reset_changes_nothing() -> None:
    tap = _tap(10)
    # a start-up reply (request 9) with every unit up does not count: its setpoints did
    # not carry the run flags
    got = _classify(tap, [_reply(9, 99), _reply(10, 100, down=(0,)), _reply(11, 101),
                          _reply(12, 102), _reply(13, 103, down=(4,))])
    assert got == [True, True, True, False, False]
