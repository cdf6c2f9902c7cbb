"""Everything between the host stack and the joint units (docs/protocol.md).

Host side::

    from bus.link import open_link
    with open_link("emu://") as link:        # or serial://PATH?baudrate=N, can://IF/CH?fd=1
        link.identify()                       # a session starts with identify
        seq = link.send(bus.messages.setpoints([...]))
        frame = link.recv()                   # a bus.messages.Frame (Telemetry) or None

Robot side: :class:`bus.fx2.Fx2Gateway` (``link.gateway`` on ``emu://``, called
by the testbench every 125 us microframe with a :class:`bus.parallel_bus.ParallelBus`),
:class:`bus.gateway.SerialGateway` and :class:`bus.gateway.CanGateway`
(``poll(t_ns, bus)``); all three hand requests to :class:`bus.gateway.GatewayCore`,
which drives the units' DPRAMs through the word ports of the parallel bus.

Modules: :mod:`bus.regmap` (the DPRAM word map, shared with the firmware),
:mod:`bus.messages` (logical messages), :mod:`bus.frame` (the core frame),
:mod:`bus.crc`, :mod:`bus.cobs_framing`, :mod:`bus.can_framing` (and
``bus/lucy.dbc``), :mod:`bus.fx2`, :mod:`bus.parallel_bus`, :mod:`bus.endpoint`
(sequencing, counters), :mod:`bus.link` and its back-ends, :mod:`bus.load`
(bus-load budgets), :mod:`bus.golden` (the golden vectors), :mod:`bus.fake_dpram`
(stand-in units for tests), :mod:`bus.mutate` (frame damage for tests and fuzzing),
:mod:`bus.docgen` (the generated parts of docs/protocol.md).

This package never imports ``firmware_py``, and importing it (as the firmware
does for :mod:`bus.regmap`) imports nothing else.
"""
