"""The testbench: one virtual clock wiring plant, units, bus and host.

Holds the ``lucy-hil`` command line; will hold the scheduler, scenarios
(TOML), fault injection, the runner, logs, plots, reports and the
conformance suite.
"""
