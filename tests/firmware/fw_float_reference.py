"""A float reference of the local control (paper §3.4, eqs. 5-6 and 8),
written from the equations, not from the fixed-point code: gains are real
numbers (the register value / 2**n), the integrator is a real sum."""

from __future__ import annotations


def pi_float(errors: list[int], kp_q8: int, ki_q12: int, i_limit_mbar: float,
             integ0_mbar: float = 0.0) -> list[tuple[float, float]]:
    """eq. 8 over a sequence of errors (theta - theta_des, counts): per period
    the integrator Ki*sum(e)*dt (clamped to +/- i_limit, anti-windup) and
    dp_pi = Kp*e + integrator, saturated to the int16 range. Returns
    [(dp_pi, integrator), ...] in mbar."""
    kp = kp_q8 / 256.0
    ki_dt = ki_q12 / 4096.0
    integ = integ0_mbar
    out = []
    for e in errors:
        integ = min(max(integ + ki_dt * e, -i_limit_mbar), i_limit_mbar)
        out.append((min(max(kp * e + integ, -32768.0), 32767.0), integ))
    return out


def pressures_float(pm: float, dp: float, dp_pi: float, p_max: float) -> tuple[float, float]:
    """eqs. 5-6 with the PI correction, clamped to 0..p_max (gauge mbar)."""
    p1 = pm + dp + dp_pi
    p2 = pm - dp - dp_pi
    return min(max(p1, 0.0), p_max), min(max(p2, 0.0), p_max)
