"""The conformance suite: does what answers at a link URL speak docs/protocol.md?

Run ``lucy-hil conformance --link URL`` or ``pytest hil_tests/conformance --link
URL`` (repeatable; default ``emu://``). See :mod:`hil_tests.conformance.harness`
for which robot each URL gets.
"""
