"""Errors of the host stack (subclasses of the project's root exception)."""

from __future__ import annotations

from lucy_hil.errors import ParameterError


class GaitInfeasibleError(ParameterError):
    """The requested locomotion parameters need a motion Lucy cannot make.

    ``joint`` names the joint (or ``"upper_body"``) whose limit would be violated
    and ``parameter`` what to change, the one that caused it: a
    :class:`host_pc.gait.GaitParameters` field (``"step_length_m"``,
    ``"speed_m_per_s"``, ...), ``"pm_pa"`` (that joint's mean pressure, when
    another pm would do) or ``"upper_body_mass_kg"`` (the payload). The message
    states the value reached (a joint's angle, or its torque with the margin),
    the limit (its range, or the band its muscles give), when, and which way to
    change the parameter.
    """

    def __init__(self, message: str, *, joint: str, parameter: str) -> None:
        super().__init__(message)
        self.joint = joint
        self.parameter = parameter
