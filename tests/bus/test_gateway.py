"""The gateway core: seqlock writes and reads in DPRAM, block status, bus timing."""

from __future__ import annotations

from bus import regmap
from bus.endpoint import Endpoint
from bus.fake_dpram import FakeRobot
from bus.frame import CoreFraming
from bus.gateway import GatewayCore
from bus.messages import (
    BS_BUS_ERROR,
    BS_FRESH,
    BS_PRESENT,
    BS_TORN,
    BS_WRITTEN,
    GW_BUS_ERROR,
    JOINT_TM_REGS,
    SPECS,
    Config,
    Frame,
    IdentRequest,
    JointConfig,
    MsgType,
    setpoints,
)
from bus.parallel_bus import ParallelBus
from tests.bus.test_parallel_bus import RecordingPort


def _handle(core: GatewayCore, bus: ParallelBus, msg: object, seq: int, t: int = 0):
    return core.handle(Frame(seq, msg, t), bus, t, Endpoint(CoreFraming(), "robot"))  # type: ignore[arg-type]


def test_setpoints_are_written_as_a_seqlock_writer_then_telemetry_read_as_a_reader() -> None:
    ports = {u: RecordingPort() for u in range(7)}
    bus = ParallelBus(ports)
    core = GatewayCore()
    sp = setpoints([(5, -10 * u, 2000, 3) for u in range(6)])
    rtype, image, t_end = _handle(core, bus, sp, 0x1234)
    assert rtype == MsgType.TELEMETRY
    log = ports[2].log
    writes = [(o, v) for op, o, v, _ in log if op == "w"]
    assert writes == [(regmap.SP_SEQ_BEGIN, 0x1234), (regmap.SP_FLAGS, 5),
                      (regmap.SP_THETA_DES, (-20) & 0xFFFF), (regmap.SP_PM_MBAR, 2000),
                      (regmap.SP_DP_MBAR, 3), (regmap.SP_SEQ, 0x1234)]
    reads = [o for op, o, _, _ in log if op == "r"]
    assert reads == [regmap.TM_SEQ, *JOINT_TM_REGS, regmap.TM_SEQ_BEGIN]
    assert ports[1].log[2][2] == (-10) & 0xFFFF  # signed values land as two's complement
    assert ports[0].log[2][2] == 0
    events = [e for u in range(7) for e in ports[u].log]
    assert len({e[3] for e in events}) == len(events)  # one cycle after another
    assert max(e[3] for e in events if e[0] == "w") < min(e[3] for e in events if e[0] == "r")
    words = 6 * (6 + 16) + (3 + 1 + 10 + 1)  # the sensor: SP_FLAGS written, 10 words read
    assert t_end == words * bus.timing.cycle_ns == bus.stats.last_transaction_ns
    assert image[0] == 0x1234


def test_block_status_fresh_stale_and_bus_errors() -> None:
    robot = FakeRobot(populated=(0, 1, 2, 3, 5, 6))  # window 4 unpopulated
    core = GatewayCore()
    sp = setpoints([(1, 7, 2000, 0)] * 6)
    robot.isr_all()
    _, image, _ = _handle(core, robot.bus, sp, 10)
    spec = SPECS[MsgType.TELEMETRY]
    status = [image[s] >> 8 for s, _, _ in spec.image_slices]
    assert status[0] == BS_PRESENT | BS_FRESH | BS_WRITTEN
    assert status[4] == BS_BUS_ERROR
    assert status[6] == BS_PRESENT | BS_FRESH | BS_WRITTEN
    assert image[1] & GW_BUS_ERROR
    _, image, _ = _handle(core, robot.bus, sp, 11)  # no ISR ran: nothing fresh
    status = [image[s] >> 8 for s, _, _ in spec.image_slices]
    assert status[0] == BS_PRESENT | BS_WRITTEN and status[6] == BS_PRESENT | BS_WRITTEN


def test_torn_telemetry_is_retried_then_flagged_with_the_last_good_copy() -> None:
    robot = FakeRobot()
    core = GatewayCore(seqlock_retries=1)
    sp = setpoints([(1, 7, 2000, 0)] * 6)
    robot.isr_all()
    _, good, _ = _handle(core, robot.bus, sp, 1)
    unit = robot.units[3]
    assert unit is not None
    unit.dpram.unit_write(regmap.TM_ANGLE, 0x7777)  # a half-finished write...
    unit.begin_torn_write()  # ...with SEQ_BEGIN moved and SEQ not yet
    _, torn, _ = _handle(core, robot.bus, sp, 2)
    s, a, b = SPECS[MsgType.TELEMETRY].image_slices[3]
    assert torn[s] >> 8 & BS_TORN and torn[a:b] == good[a:b]
    assert core.torn_reads == 1


def test_config_and_identity() -> None:
    robot = FakeRobot()
    core = GatewayCore()
    cfg = Config(tuple(JointConfig(kp_q=0x100 + u) for u in range(6)))
    rtype, _, _ = _handle(core, robot.bus, cfg, 77)
    assert rtype == MsgType.TELEMETRY
    d = robot.units[5].dpram  # type: ignore[union-attr]
    assert d.words[regmap.CFG_KP_Q] == 0x105
    assert d.words[regmap.CFG_SEQ_BEGIN] == d.words[regmap.CFG_SEQ] == 77
    rtype, image, _ = _handle(core, robot.bus, IdentRequest(), 78)
    assert rtype == MsgType.IDENTITY
    ident = SPECS[MsgType.IDENTITY].build_image(image)
    assert [u.unit for u in ident.units] == list(range(7))  # type: ignore[union-attr]
    assert ident.units[6].kind == regmap.KIND_SENSOR  # type: ignore[union-attr]
