"""Golden vectors: one example of every message and the exact bytes it is on each
framing. docs/protocol.md prints these bytes (generated from this file) and
the tests and the conformance suite check the encoders and decoders against
them, so the specification, the code and the tests cannot drift apart.

The hex strings are the reference: they were checked by hand against the
layouts of docs/protocol.md, and a change to an encoder that alters them is a
protocol change (bump :data:`bus.params.PROTOCOL_VERSION`).
"""

from __future__ import annotations

from typing import Any

import can
from cobs import cobs

from bus import regmap
from bus.can_framing import CanFraming
from bus.cobs_framing import CobsFraming
from bus.endpoint import Framing
from bus.messages import (
    BS_FRESH,
    BS_PRESENT,
    BS_WRITTEN,
    GW_RX_ERROR,
    Config,
    Identity,
    IdentRequest,
    JointConfig,
    JointSetpoint,
    JointTelemetry,
    Message,
    SensorSetpoint,
    SensorTelemetry,
    Setpoints,
    Telemetry,
    UnitIdentity,
)

SETPOINTS = Setpoints(tuple(
    JointSetpoint(regmap.SPF_ENABLE | regmap.SPF_PI_ENABLE, 100 * u - 250, 2000 + u,
                  -300 + 50 * u) for u in range(6)), SensorSetpoint(regmap.SPF_RESET_FAULTS))
SETPOINTS_SEQ = 0x1234

CONFIG = Config(tuple(JointConfig(kp_q=0x0180 + u, ki_q=-16 - u, enc_offset=-4000 + u)
                      for u in range(6)))
CONFIG_SEQ = 0x0002

IDENT_REQUEST = IdentRequest()
IDENT_REQUEST_SEQ = 0x0001

TELEMETRY = Telemetry(
    ack=SETPOINTS_SEQ, flags=GW_RX_ERROR,
    status=(BS_PRESENT | BS_FRESH | BS_WRITTEN,) * 6 + (BS_PRESENT | BS_FRESH,),
    joints=tuple(JointTelemetry(
        angle=100 * u - 251, p1_code=1700 + u, p2_code=1650 - u, p1_mbar=2301 + u,
        p2_mbar=1702 - u, p1_des_mbar=2300 + u, p2_des_mbar=1700 - u,
        valves=0x001 << u, status=regmap.ST_ENABLED, isr_cycles=5000 + u, stale_count=0,
        overrun_count=u, seq_echo=SETPOINTS_SEQ - 1, tick=0x8000 + u) for u in range(6)),
    sensor=SensorTelemetry(fy=2940, fx=-35, cop_x=120, body_angle=-87,
                           status=regmap.ST_ENABLED, isr_cycles=3100, overrun_count=0,
                           tick=0x8006, fy_left=1960, fy_right=980))
TELEMETRY_SEQ = 0x0F00

IDENTITY = Identity(
    ack=IDENT_REQUEST_SEQ, flags=0, status=(BS_PRESENT,) * 7,
    units=tuple(UnitIdentity(regmap.MAGIC_VALUE,
                             regmap.KIND_SENSOR if u == 6 else regmap.KIND_JOINT, u,
                             regmap.REGMAP_VERSION, 0x0001) for u in range(7)))
IDENTITY_SEQ = 0x0001

#: name -> (message, seq)
MESSAGES: dict[str, tuple[Message, int]] = {
    "SETPOINTS": (SETPOINTS, SETPOINTS_SEQ),
    "CONFIG": (CONFIG, CONFIG_SEQ),
    "IDENT_REQUEST": (IDENT_REQUEST, IDENT_REQUEST_SEQ),
    "TELEMETRY": (TELEMETRY, TELEMETRY_SEQ),
    "IDENTITY": (IDENTITY, IDENTITY_SEQ),
}


#: The reference bytes. ``CORE``: the core frame (one FX2 transfer, and the payload
#: of a serial frame); ``SERIAL``: COBS + delimiter; ``CAN_CLASSIC`` / ``CAN_FD``:
#: ``(identifier, data)`` per CAN frame, in sending order.
CORE: dict[str, str] = {
    "SETPOINTS": (
        "20013412000007000000050006ffd007d4fe010005006affd10706ff02000500ceffd20738ff"
        "030005003200d3076aff040005009600d4079cff05000500fa00d507ceff0600020006ca"
    ),
    "CONFIG": (
        "200202000000060000008001f0ff140019003c00140060f0ac0d01008101efff140019003c00"
        "140061f0ac0d02008201eeff140019003c00140062f0ac0d03008301edff140019003c001400"
        "63f0ac0d04008401ecff140019003c00140064f0ac0d05008501ebff140019003c00140065f0"
        "ac0d3429"
    ),
    "IDENT_REQUEST": (
        "2003010000000000d774"
    ),
    "TELEMETRY": (
        "2081000f34120701001305ffa4067206fd08a606fc08a4060100010088130000000033120080"
        "011369ffa5067106fe08a506fd08a30602000100891300000100331201800213cdffa6067006"
        "ff08a406fe08a206040001008a13000002003312028003133100a7066f060009a306ff08a106"
        "080001008b13000003003312038004139500a8066e060109a2060009a006100001008c130000"
        "0400331204800513f900a9066d060209a10601099f06200001008d1300000500331205800603"
        "7c0bddff7800a9ff01001c0c00000680a807d403fe60"
    ),
    "IDENTITY": (
        "20830100010007000001554c01000000010101000101554c01000100010101000201554c0100"
        "0200010101000301554c01000300010101000401554c01000400010101000501554c01000500"
        "010101000601554c0200060001010100b0d1"
    ),
}
SERIAL: dict[str, str] = {
    "SETPOINTS": (
        "0520013412010207010102050806ffd007d4fe010205086affd10706ff02020508ceffd20738"
        "ff030205023206d3076aff040205029606d4079cff05020502fa06d507ceff0602020306ca00"
    ),
    "TELEMETRY": (
        "032081060f34120701111305ffa4067206fd08a606fc08a40601020103881301010103331213"
        "80011369ffa5067106fe08a506fd08a30602020103891301020116331201800213cdffa60670"
        "06ff08a406fe08a206040201038a13010202083312028003133105a7066f060909a306ff08a1"
        "06080201038b13010203083312038004139509a8066e060109a2060509a006100201038c1301"
        "020408331204800513f90ea9066d060209a10601099f06200201038d130102050c3312058006"
        "037c0bddff7804a9ff01031c0c01090680a807d403fe6000"
    ),
}
CAN_CLASSIC: dict[str, tuple[tuple[int, str], ...]] = {
    "SETPOINTS": (
        (0x100, "de34050006ffd007"),
        (0x101, "6c34d4fe"),
        (0x108, "cc3405006affd107"),
        (0x109, "333406ff"),
        (0x110, "8c340500ceffd207"),
        (0x111, "bc3438ff"),
        (0x118, "403405003200d307"),
        (0x119, "cb346aff"),
        (0x120, "be3405009600d407"),
        (0x121, "be349cff"),
        (0x128, "ac340500fa00d507"),
        (0x129, "c934ceff"),
        (0x130, "b0340200"),
    ),
    "IDENT_REQUEST": (
        (0x1C0, "2401"),
    ),
}
CAN_FD: dict[str, tuple[tuple[int, str], ...]] = {
    "SETPOINTS": (
        (0x400, "3f233412050006ffd007d4fe05006affd10706ff0500ceffd20738ff05003200d3076aff"
                "05009600d4079cff0500fa00d507ceff020000000000000000000000"),
    ),
    "IDENT_REQUEST": (
        (0x420, "fbc60100"),
    ),
    "TELEMETRY": (
        (0x480, "2452000f001305ffa4067206fd08a606fc08a40601000100881300000000331200800113"
                "69ffa5067106fe08a506fd08a3060200010089130000010033120180"),
        (0x481, "d6f4000f0213cdffa6067006ff08a406fe08a206040001008a1300000200331202800313"
                "3100a7066f060009a306ff08a106080001008b130000030033120380"),
        (0x482, "b350000f04139500a8066e060109a2060009a006100001008c1300000400331204800513"
                "f900a9066d060209a10601099f06200001008d130000050033120580"),
        (0x483, "6cc5000f06037c0bddff7800a9ff01001c0c00000680a807d403341201200000"),
    ),
}


def golden_units(framing: Framing, name: str) -> list[Any] | None:
    """The golden units of message ``name`` on ``framing`` (None when the spec
    gives no vector for that pair)."""
    if isinstance(framing, CanFraming):
        table = CAN_FD if framing.fd else CAN_CLASSIC
        if name not in table:
            return None
        return [can.Message(arbitration_id=i, data=bytes.fromhex(h), is_fd=framing.fd,
                            bitrate_switch=framing.fd, is_extended_id=False, check=False)
                for i, h in table[name]]
    if isinstance(framing, CobsFraming):
        if name in SERIAL:
            return [bytes.fromhex(SERIAL[name])]
        return [bytes(cobs.encode(bytes.fromhex(CORE[name]))) + b"\x00"]
    return [bytes.fromhex(CORE[name])]
