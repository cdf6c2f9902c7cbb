"""The emulated MC68HC916Y3 joint units and Lucy's sensor unit (paper §2, §3.4).

``joint_unit.JointUnit`` runs the 2 kHz ISR cycle-timed against the CPU16's
budget: 12-bit pressure ADC, TPU quadrature decoder, valve port, dual-ported
RAM (``dpram.DPRAM``), fixed-point PI (eq. 8) and multi-level bang-bang, the
safe state. ``sensor_unit.SensorUnit`` samples ground force, centre of pressure
and body angle. All numbers are in ``params``. A unit sees only its pins and its
DPRAM; the package imports nothing of the project but ``bus.regmap`` and
``lucy_hil.errors``. See docs/firmware.md.
"""
