"""When the test stand lets the robot go: one rule on the words of the reply sent, read by
``lucy-hil serve`` (:meth:`hil_tests.serve.ServedRobot._judge`, which releases its robot)
and by the host over a link (:class:`hil_tests.host_run._TapLink`, which tells the
stand's replies from the free robot's), so both date the release by the same reply."""

from __future__ import annotations

from typing import Any

from bus import messages, regmap

__all__ = ["JOINT_STATUS_WORDS", "SENSOR_HEAD_WORD", "SETPOINT_FLAG_WORDS", "TELEMETRY_SPEC",
           "run_request", "stand_lets_go"]

TELEMETRY_SPEC = messages.SPECS[messages.MsgType.TELEMETRY]
_SETPOINTS_SPEC = messages.SPECS[messages.MsgType.SETPOINTS]
#: Image indices of the joint units' TM_STATUS in a TELEMETRY reply.
JOINT_STATUS_WORDS = tuple(first + names.index("TM_STATUS") for (_head, first, _end), names
                           in zip(TELEMETRY_SPEC.image_slices[:-1],
                                  TELEMETRY_SPEC.names[:-1], strict=True))
#: Image index of the sensor unit's block head (unit, BS_* status) in a TELEMETRY reply.
SENSOR_HEAD_WORD = TELEMETRY_SPEC.image_slices[-1][0]
#: Image indices of the joint units' SP_FLAGS in a SETPOINTS request.
SETPOINT_FLAG_WORDS = tuple(first + names.index("SP_FLAGS") for (_head, first, _end), names
                            in zip(_SETPOINTS_SPEC.image_slices[:-1],
                                   _SETPOINTS_SPEC.names[:-1], strict=True))


def stand_lets_go(image: Any) -> bool:
    """Whether a TELEMETRY reply's word image, answering a request at run flags, is
    the one ``serve``'s stand lets go at (the host over a link reads the same rule):
    every joint unit running (:func:`bus.regmap.unit_up`) and the sensor unit's block
    a sound read, present and not torn (a torn block holds the last good copy: its
    tick, an older sample, would date the release too early and the stand's next
    samples would count as the free robot's)."""
    sensor = int(image[SENSOR_HEAD_WORD]) >> 8
    return (bool(sensor & messages.BS_PRESENT) and not sensor & messages.BS_TORN
            and all(regmap.unit_up(int(image[i])) for i in JOINT_STATUS_WORDS))


def run_request(image: Any) -> bool:
    """Whether a SETPOINTS request's word image leaves every joint unit's setpoint at
    run flags (:data:`bus.regmap.RUN_SETPOINT_MASK`)."""
    return all(regmap.run_setpoint(int(image[i])) for i in SETPOINT_FLAG_WORDS)
