"""One root exception for the project, and its distinct subclasses.

A user mistake (bad scenario, bad URL, bad parameter) raises a subclass of
:class:`LucyHilError`; the CLI turns these into a clear message and exit code 2,
never a traceback.
"""


class LucyHilError(Exception):
    """Root of every error lucy-hil raises on purpose."""


class ParameterError(LucyHilError, ValueError):
    """A parameter is unknown, missing, of the wrong unit or out of range."""


class ProtocolError(LucyHilError):
    """A frame or message does not follow the wire specification."""


class FramingError(ProtocolError):
    """A frame cannot be delimited or decoded (COBS, FX2 packets, CAN)."""


class LinkError(LucyHilError):
    """A link cannot be opened, is lost, or was given a bad URL."""


class LinkLostError(LinkError):
    """The link was lost in the middle of a run; what was measured before is kept:
    ``result`` (a :class:`hil_tests.host_run.HostRunResult`, its files written)."""

    def __init__(self, message: str, result: object) -> None:
        super().__init__(message)
        self.result = result


class ScenarioError(LucyHilError):
    """A scenario file is invalid (names the file, the key and what is allowed)."""


class SimTimeoutError(LucyHilError, TimeoutError):
    """A condition did not hold within a *virtual-time* limit."""


class WallTimeoutError(LucyHilError, TimeoutError):
    """A condition did not hold within a *wall-clock* limit."""
