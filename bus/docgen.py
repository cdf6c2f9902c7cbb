"""Generated parts of docs/protocol.md, and bus/lucy.dbc.

``python -m bus.docgen`` rewrites every block between ``<!-- generated: NAME -->``
and ``<!-- /generated -->`` in docs/protocol.md, and bus/lucy.dbc, from the code
(the register map, the layouts, the golden vectors, the budgets);
``python -m bus.docgen --check`` exits 1 when either is out of date. A test
runs the check, so the specification cannot drift from the code.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from pathlib import Path

from bus import can_framing, cobs_framing, frame, fx2, golden, params, regmap
from bus.messages import SPECS, MsgType

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL_MD = ROOT / "docs" / "protocol.md"
DBC = Path(__file__).resolve().parent / "lucy.dbc"

_BLOCK = re.compile(r"(<!-- generated: (\w+) -->\n)(.*?)(<!-- /generated -->)", re.S)


def _table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def regmap_section() -> str:
    def rows(regs: tuple[regmap.Register, ...]) -> list[list[str]]:
        return [[f"0x{r.offset:02X}", f"`{r.name}`", r.writer, "int16" if r.signed else "uint16",
                 r.unit or ""] for r in regs]

    head = ["offset", "register", "written by", "type", "unit"]
    return ("Joint units 0-5 (window base `unit * 256`):\n\n" + _table(head, rows(
        regmap.JOINT_REGISTERS)) + "\nSensor unit 6 (identity, its telemetry words; its "
        "`TM_STATUS`, `TM_ISR_CYCLES`, `TM_OVERRUN_COUNT`, `TM_TICK`, `TM_SEQ_BEGIN` and "
        "`TM_SEQ` are those of the joint table):\n\n" + _table(head, rows(
            regmap.SENSOR_REGISTERS)))


def messages_section() -> str:
    rows = []
    for t, spec in SPECS.items():
        if not spec.units:
            words = "(none)"
        elif len(set(spec.names)) > 1:
            words = ("units 0-5: " + ", ".join(f"`{n}`" for n in spec.names[0])
                     + "; unit 6: " + ", ".join(f"`{n}`" for n in spec.names[6]))
        else:
            words = ", ".join(f"`{n}`" for n in spec.names[0])
        units = (f"{spec.units[0]}-{spec.units[-1]}" if spec.units else "-")
        rows.append([f"`{t.name}`", f"0x{int(t):02X}", "robot -> host" if spec.reply else
                     "host -> robot", units, str(frame.FRAME_BYTES[t]), words])
    return _table(["message", "type", "direction", "units", "frame bytes", "words per unit"],
                  rows)


def golden_section() -> str:
    out = []
    for name, hexs in golden.CORE.items():
        out.append(f"**{name}** core frame ({len(hexs) // 2} bytes; also one FX2 transfer):")
        out.append("```\n" + _hexdump(hexs) + "```")
    for name, hexs in golden.SERIAL.items():
        out.append(f"**{name}** on serial (COBS + 0x00, {len(hexs) // 2} bytes):")
        out.append("```\n" + _hexdump(hexs) + "```")
    for title, table in (("classic CAN", golden.CAN_CLASSIC), ("CAN FD", golden.CAN_FD)):
        for name, frames in table.items():
            out.append(f"**{name}** on {title} (identifier: data):")
            out.append("```\n" + "".join(f"{i:03X}: {_spaced(h)}\n" for i, h in frames) + "```")
    return "\n\n".join(out) + "\n"


def _spaced(h: str) -> str:
    return " ".join(h[i:i + 2] for i in range(0, len(h), 2))


def _hexdump(h: str) -> str:
    return "".join(f"{i // 2:04x}: {_spaced(h[i:i + 32])}\n" for i in range(0, len(h), 32))


def can_ids_section() -> str:
    rows = []
    for layout, title in ((can_framing.CLASSIC_LAYOUT, "classic"),
                          (can_framing.FD_LAYOUT, "FD")):
        for d in layout:
            rows.append([f"0x{d.can_id:03X}", f"`{d.name}`", title, str(d.length),
                         str(len(d.words))])
    return _table(["id", "frame", "format", "data bytes", "words"], rows)


def budget_section() -> str:
    rate = params.RATE_HZ
    rows = []
    from bus.link_emu import fx2_load_report

    reports = [fx2_load_report(params.Fx2Timing(), rate)]
    reports += [cobs_framing.load_report(b, rate) for b in (115_200, 3_000_000, 4_200_000,
                                                             6_000_000, 12_000_000)]
    reports += [can_framing.load_report(False, 1_000_000, 1_000_000, rate)]
    reports += [can_framing.load_report(True, 1_000_000, d, rate)
                for d in (2_000_000, 5_000_000, 8_000_000, 10_000_000)]
    for r in reports:
        verdict = ("refused" if r.load > params.LOAD_LIMIT else
                   "warns" if r.load > params.LOAD_WARN else "ok")
        rows.append([r.medium, f"{r.percent:.1f} %", verdict, f"{r.max_rate_hz} Hz", r.need,
                     r.detail])
    return _table(["link", f"load at {rate} Hz", "verdict", "highest rate",
                   f"{rate} Hz needs", "what a period costs"], rows)


def fx2_section() -> str:
    b = fx2.budget_ns()
    t = params.Fx2Timing()
    return _table(["item", "value"], [
        [f"8051 cost of the SETPOINTS frame ({frame.FRAME_BYTES[MsgType.SETPOINTS]} B)",
         f"{t.frame_cost_ns(frame.FRAME_BYTES[MsgType.SETPOINTS])} ns"],
        [f"8051 cost of the TELEMETRY frame ({frame.FRAME_BYTES[MsgType.TELEMETRY]} B)",
         f"{t.frame_cost_ns(frame.FRAME_BYTES[MsgType.TELEMETRY])} ns"],
        ["parallel-bus word cycles per period", f"{b['bus_words']} x {params.BUS_CYCLE_NS} ns"
         f" = {b['bus_ns']} ns"],
        ["FX2 turnaround (request in EP2 to reply in EP6)", f"{b['turnaround_ns']} ns"],
        ["request reaches FX2 to reply at the host (next microframe)",
         f"{b['round_trip_ns']} ns"],
        ["margin against the 500 us period (FX2 side)", f"{b['margin_ns']} ns"],
        ["parallel-bus margin (bus transactions alone)",
         f"{params.PERIOD_NS - b['bus_ns']} ns"],
    ])


SECTIONS: dict[str, Callable[[], str]] = {
    "regmap": regmap_section, "messages": messages_section, "golden": golden_section,
    "can_ids": can_ids_section, "budget": budget_section, "fx2": fx2_section,
}


def render(text: str) -> str:
    """``text`` with every generated block replaced by its current content."""
    def sub(m: re.Match[str]) -> str:
        name = m.group(2)
        if name not in SECTIONS:
            raise KeyError(f"docs/protocol.md names an unknown generated block {name!r}")
        return m.group(1) + SECTIONS[name]() + m.group(4)

    return _BLOCK.sub(sub, text)


def _read(path: Path) -> str:
    """A file's text exactly (the DBC keeps cantools' CRLF line ends)."""
    return path.read_bytes().decode()


def main(argv: list[str]) -> int:
    check = "--check" in argv
    stale = []
    md = _read(PROTOCOL_MD)
    for path, old, new in ((PROTOCOL_MD, md, render(md)),
                           (DBC, _read(DBC) if DBC.exists() else "", can_framing.dbc_string())):
        if old != new:
            stale.append(path)
            if not check:
                path.write_bytes(new.encode())
    if check and stale:
        print("out of date: " + ", ".join(str(p) for p in stale) + " (python -m bus.docgen)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
