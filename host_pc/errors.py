"""Errors of the host stack (subclasses of the project's root exception)."""

from __future__ import annotations

from lucy_hil.errors import ParameterError


class GaitInfeasibleError(ParameterError):
    """The requested locomotion parameters need a motion Lucy cannot make.

    ``joint`` names the joint (or ``"zmp"``) whose limit would be violated and
    ``parameter`` the objective locomotion parameter to change; the message
    states the value reached, the limit and when.
    """

    def __init__(self, message: str, *, joint: str, parameter: str) -> None:
        super().__init__(message)
        self.joint = joint
        self.parameter = parameter
