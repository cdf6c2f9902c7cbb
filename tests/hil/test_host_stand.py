"""The host over a link tells replies measured on serve's stand from the free robot's
(hil_tests.host_run._TapLink.on_stand): their ZMP is not the robot's."""

from __future__ import annotations

from typing import Any

import numpy as np

from bus import messages, regmap
from bus.messages import ImageFrame
from hil_tests.host_run import _SENSOR_TICK_WORD, _TapLink
from hil_tests.stand import JOINT_STATUS_WORDS, SENSOR_HEAD_WORD, stand_lets_go

_TM = messages.SPECS[messages.MsgType.TELEMETRY]


def _reply(ack: int, tick: int, down: tuple[int, ...] = (), torn: bool = False) -> ImageFrame:
    """A TELEMETRY reply to request ``ack`` with the sensor's ``tick``; the joint units
    in ``down`` not running (reset), the others enabled; the sensor block read fresh,
    or ``torn`` (its words the last good copy)."""
    image = np.zeros(_TM.image_len, np.uint16)
    image[0] = ack
    image[_SENSOR_TICK_WORD] = tick
    sensor_bs = messages.BS_PRESENT | (messages.BS_TORN if torn else messages.BS_FRESH)
    image[SENSOR_HEAD_WORD] = regmap.SENSOR_UNIT_INDEX | sensor_bs << 8
    for u, i in enumerate(JOINT_STATUS_WORDS):
        image[i] = regmap.ST_RESET if u in down else regmap.ST_ENABLED
    return ImageFrame(ack, int(messages.MsgType.TELEMETRY), image, 0)


def _tap(first_seq: int, resetting: tuple[int, ...] = ()) -> _TapLink:
    """A tap that sent the requests from ``first_seq`` (period 0's) on: SETPOINTS at run
    flags, but those in ``resetting`` still asking a unit to reset its faults."""
    tap = _TapLink(link=None)  # type: ignore[arg-type]
    for seq in range(first_seq, first_seq + 8):
        tap._sent(seq, run=seq not in resetting)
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


def test_a_torn_sensor_block_does_not_date_the_release() -> None:
    # serve, behind after a stall, served requests 10 and 11 at one instant with the
    # sensor block torn: their tick (100) is the last good copy, older than the sensor's
    # samples up to the release. Serve lets go only at a sound reply (12's, tick 104,
    # read when the sensor had sampled on the stand four times more): so 12's and 13's
    # sample (104) are the stand's, and 14's (105) is the free robot's. Counting 12's as
    # free had put the stand's ZMP (-6.3 cm) into 1 run in 7 of the paper's criteria.
    tap = _tap(10)
    got = _classify(tap, [_reply(10, 100, torn=True), _reply(11, 100, torn=True),
                          _reply(12, 104), _reply(13, 104), _reply(14, 105)])
    assert got == [True, True, True, True, False]


def test_serve_and_the_host_judge_the_release_by_one_rule() -> None:
    """hil_tests.serve lets go at a reply :func:`stand_lets_go` accepts; the host finds
    its release by the same function (the test above): the two cannot disagree."""
    assert stand_lets_go(_reply(1, 7).image)
    assert not stand_lets_go(_reply(1, 7, torn=True).image)
    assert not stand_lets_go(_reply(1, 7, down=(3,)).image)
    absent = _reply(1, 7).image.copy()
    absent[SENSOR_HEAD_WORD] = regmap.SENSOR_UNIT_INDEX  # no BS_PRESENT: a bus error
    assert not stand_lets_go(absent)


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


def test_a_request_still_resetting_faults_does_not_release() -> None:
    # the units timed out before period 0 (a slow start under load) and went safe; the
    # host's requests 10 and 11 reset their faults: request 11's reply shows every unit
    # running again, but serve keeps the stand until it serves a request at run flags
    # (12), so 12's reply and 13's (the same sensor sample) are the stand's, 14's free.
    # Before, 12's reply was taken for the free robot's: a ZMP of -6.3 cm at 3 ms.
    tap = _tap(10, resetting=(10, 11))
    got = _classify(tap, [_reply(10, 100, down=(0, 1, 2, 3, 4, 5)), _reply(11, 101),
                          _reply(12, 102), _reply(13, 102), _reply(14, 103)])
    assert got == [True, True, True, True, False]


def test_a_config_request_keeps_the_last_setpoints_flags() -> None:
    tap = _TapLink(link=None)  # type: ignore[arg-type]
    tap._sent(10, run=False)  # SETPOINTS resetting a unit
    tap._sent(11)  # a CONFIG (re-homing): the setpoints in force still reset
    tap._sent(12, run=True)
    tap._sent(13)  # a CONFIG after run setpoints
    got = _classify(tap, [_reply(11, 100), _reply(13, 101), _reply(14, 101), _reply(15, 102)])
    assert got == [True, True, True, False]


class _Silent:
    """A link end on which nothing arrives."""

    def recv_all_images(self) -> list[Any]:
        return []

    def recv_all(self) -> list[Any]:
        return []


def _startup_reply() -> messages.Frame:
    joints = tuple(messages.JointTelemetry(angle=100 + k, p1_mbar=2000 + k, tick=5)
                   for k in range(regmap.N_JOINT_UNITS))
    msg = messages.Telemetry(7, 0, (0,) * regmap.N_UNITS, joints,
                             messages.SensorTelemetry(tick=5))
    return messages.Frame(7, msg, 123)


def test_period_0_gets_the_start_up_reply_as_the_image_made_before_the_loop() -> None:
    # period 0 (nothing newer arrived) is handed the start-up's last reply: its word
    # image is built when the tap is made, not in period 0's real-time budget
    first = _startup_reply()
    tap = _TapLink(_Silent(), first)  # type: ignore[arg-type]
    made = tap._first_image
    got = tap.recv_latest_image()
    assert got is made
    assert isinstance(got, ImageFrame) and got.seq == 7 and got.t_ns == 123
    assert got.mtype == int(messages.MsgType.TELEMETRY)
    assert np.array_equal(got.image, np.array(_TM.image(first.msg), np.uint16))
    assert tap.recv_latest_image() is None  # handed out once


def test_a_controller_on_messages_gets_the_start_up_reply_as_its_frame() -> None:
    first = _startup_reply()
    tap = _TapLink(_Silent(), first)  # type: ignore[arg-type]
    assert tap.recv_latest() is first
    assert tap.recv_latest() is None
