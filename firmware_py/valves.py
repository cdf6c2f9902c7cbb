"""The valve port: twelve output lines, six per muscle, and the interlock.

Layout (``bus.regmap``): bits 0-1 muscle 1 inlets, bits 2-5 muscle 1 outlets,
bits 6-7 muscle 2 inlets, bits 8-11 muscle 2 outlets (paper §3.4: two inlet
and four outlet Matrix 821 valves per muscle).

A bang-bang *action* per muscle is one of ``ALL_OUT`` (-2), ``ONE_OUT`` (-1),
``CLOSED`` (0), ``ONE_IN`` (+1), ``ALL_IN`` (+2). One valve means the first
inlet or the first outlet of the muscle.
"""

from __future__ import annotations

from bus import regmap

ALL_OUT = -2
ONE_OUT = -1
CLOSED = 0
ONE_IN = 1
ALL_IN = 2
ACTIONS = (ALL_OUT, ONE_OUT, CLOSED, ONE_IN, ALL_IN)

#: All twelve port lines.
PORT_MASK = (1 << (2 * regmap.VALVES_PER_MUSCLE)) - 1

#: The 6-bit valve group of each action, indexed by ``action + 2``.
GROUP_OF_ACTION = (
    regmap.OUTLET_MASK,  # ALL_OUT: the four outlets
    regmap.OUTLET_MASK & -regmap.OUTLET_MASK,  # ONE_OUT: the first outlet
    0,  # CLOSED
    regmap.INLET_MASK & -regmap.INLET_MASK,  # ONE_IN: the first inlet
    regmap.INLET_MASK,  # ALL_IN: both inlets
)

_M1_IN = regmap.INLET_MASK
_M1_OUT = regmap.OUTLET_MASK
_M2_IN = regmap.INLET_MASK << regmap.VALVES_PER_MUSCLE
_M2_OUT = regmap.OUTLET_MASK << regmap.VALVES_PER_MUSCLE
_M1 = _M1_IN | _M1_OUT
_M2 = _M2_IN | _M2_OUT


def port_value(action1: int, action2: int) -> int:
    """The 12-bit port value for the two muscles' actions."""
    return GROUP_OF_ACTION[action1 + 2] | (GROUP_OF_ACTION[action2 + 2] << regmap.VALVES_PER_MUSCLE)


def interlock(port: int) -> int:
    """The port value the firmware may write: bits outside the twelve lines
    cleared, and a muscle whose inlet and outlet would both open closed
    entirely (fail-safe: no air path from the supply straight to exhaust)."""
    port &= PORT_MASK
    if port & _M1_IN and port & _M1_OUT:
        port &= ~_M1
    if port & _M2_IN and port & _M2_OUT:
        port &= ~_M2
    return port


#: ``interlock(port_value(a1, a2))`` for every pair of actions, indexed
#: ``5 * (a1 + 2) + (a2 + 2)``: the ISR's port value by one lookup.
SAFE_PORT_OF_ACTIONS = tuple(interlock(port_value(a1, a2)) for a1 in ACTIONS for a2 in ACTIONS)


def violates_interlock(port: int) -> bool:
    """Whether any muscle has an inlet and an outlet open together."""
    return bool((port & _M1_IN and port & _M1_OUT) or (port & _M2_IN and port & _M2_OUT))
