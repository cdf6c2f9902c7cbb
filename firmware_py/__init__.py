"""The emulated MC68HC916Y3 joint unit (and Lucy's sensor unit).

Will hold: the CPU cycle budget, the peripherals (12-bit pressure ADC,
quadrature decoder, valve port), the dual-ported RAM, the fixed-point PI and
multi-level bang-bang controllers, the 2 kHz ISR and the safe state. It sees
only its pins and its DPRAM; it imports nothing of the project but
``bus.regmap`` (paper §2, §3.4).
"""
