"""Everything between the host stack and the joint units.

Holds the DPRAM word map (:mod:`bus.regmap`, shared with the firmware), and
will hold the protocol messages, the CRC, the framings (FX2 USB, COBS serial,
CAN with its DBC), the host-side links (``emu://``, ``serial://``, ``can://``),
the robot-side gateways and the 16-bit parallel bus. It never imports
``firmware_py``.
"""
