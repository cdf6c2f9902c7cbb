"""The local control in fixed point: PI on joint angle and multi-level bang-bang.

Paper §3.4. All arguments and results are the integers the firmware holds
(formats in :mod:`firmware_py.params`); these functions are what the ISR
calls, and what the float reference in the tests checks.
"""

from __future__ import annotations

import numba as nb

from firmware_py.fixed import INT16_MAX, INT16_MIN
from firmware_py.valves import ALL_IN, CLOSED, ONE_IN

#: Fractional bits of the PI sum (the integrator's Q20.12).
PI_FRAC_BITS = 12
_PI_HALF = 1 << (PI_FRAC_BITS - 1)
_KP_TO_Q12 = PI_FRAC_BITS - 8  # kp is Q8.8


def pi_step(err_counts: int, integ_q12: int, kp_q8: int, ki_q12: int,
            i_limit_q12: int) -> tuple[int, int]:
    """One period of the local PI, eq. 8:
    ``dp_pi = Kp (theta - theta_des) + Ki sum (theta - theta_des) dt_local``.

    ``err_counts`` is ``theta - theta_des`` (int16 counts), ``integ_q12`` the
    integrator ``Ki sum(e) dt`` in Q20.12 mbar, ``kp_q8`` Q8.8 mbar/count,
    ``ki_q12`` = Ki*dt in Q4.12 mbar/count. The integrator first takes this
    period's error and is clamped to ``+/- i_limit_q12`` (anti-windup by
    clamping); then ``Kp*e`` (aligned to Q12) and the integrator are summed
    in the 36-bit MAC accumulator, rounded half up to whole mbar and
    saturated to int16. Returns ``(dp_pi_mbar, new_integ_q12)``.
    """
    integ = integ_q12 + ki_q12 * err_counts
    if integ > i_limit_q12:
        integ = i_limit_q12
    elif integ < -i_limit_q12:
        integ = -i_limit_q12
    dp = ((kp_q8 * err_counts << _KP_TO_Q12) + integ + _PI_HALF) >> PI_FRAC_BITS
    if dp > INT16_MAX:
        dp = INT16_MAX
    elif dp < INT16_MIN:
        dp = INT16_MIN
    return dp, integ


def desired_pressures(pm_mbar: int, dp_mbar: int, dp_pi_mbar: int,
                      p_max_mbar: int) -> tuple[int, int, bool]:
    """Eqs. 5-6 with the PI correction of §3.4:
    ``p1_des = pm + dp + dp_pi``, ``p2_des = pm - dp - dp_pi``, each clamped to
    ``0 .. p_max_mbar`` gauge (the sums of three int16 fit the 32-bit
    intermediate, and the clamp is inside int16). Returns ``(p1_des, p2_des,
    clamped)``."""
    delta = dp_mbar + dp_pi_mbar
    p1 = pm_mbar + delta
    p2 = pm_mbar - delta
    clamped = False
    if p1 > p_max_mbar:
        p1 = p_max_mbar
        clamped = True
    elif p1 < 0:
        p1 = 0
        clamped = True
    if p2 > p_max_mbar:
        p2 = p_max_mbar
        clamped = True
    elif p2 < 0:
        p2 = 0
        clamped = True
    return p1, p2, clamped


def bang_bang(err_mbar: int, last_action: int, close_mbar: int, one_mbar: int,
              all_mbar: int) -> int:
    """The multi-level bang-bang of §3.4 on ``err_mbar = p_des - p`` (Fig. 6).

    ``|e| > all``: both inlets (e > 0) or all four outlets (e < 0);
    ``one < |e| <= all``: one inlet or one outlet; ``|e| <= close``: closed;
    ``close < |e| <= one``: the hysteresis band, where the last action holds
    if it acts in the direction of the error (else the muscle closes: a
    sign change of the error never keeps a valve open the wrong way).
    Returns the action (:mod:`firmware_py.valves`).
    """
    mag = err_mbar if err_mbar >= 0 else -err_mbar
    if mag > all_mbar:
        level = ALL_IN
    elif mag > one_mbar:
        level = ONE_IN
    elif mag <= close_mbar:
        return CLOSED
    elif (last_action > 0 and err_mbar > 0) or (last_action < 0 and err_mbar < 0):
        return last_action
    else:
        return CLOSED
    return level if err_mbar > 0 else -level


# The same functions compiled (numba) from the same source, for the joint unit's
# compiled ISR (firmware_py.joint_unit).
pi_step_jit = nb.njit(cache=True)(pi_step)
desired_pressures_jit = nb.njit(cache=True)(desired_pressures)
bang_bang_jit = nb.njit(cache=True)(bang_bang)
