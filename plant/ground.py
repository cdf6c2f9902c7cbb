"""Foot-floor contact: compliant normal force and regularised Coulomb friction.

One contact point (a heel or a toe, :data:`plant.floating.CONTACT_POINTS`)
against the flat floor at y = 0, with penetration ``d = -y``, slip speed
``v = dx/dt`` and the sole's tangential deflection ``z`` at the point (a state)
(:class:`plant.params.GroundParams`):

* normal force (Hunt-Crossley with exponent 1, unilateral), d > 0:
  ``F_n = max(0, k d (1 + c dd/dt))``. It grows from zero at touch-down (no
  jump, unlike a spring-damper) and never pulls; ``k d`` stores ``k d^2 / 2``,
  the damping term dissipates.
* friction: Coulomb's law ``|F_t| <= mu F_n``, sliding at ``|F_t| = mu F_n``,
  with the stick state regularised by the sole's tangential compliance - a
  spring ``k_t`` and damper ``c_t`` in series with a Coulomb slider. With the
  stick force ``S = k_t z + c_t v``:

  - stick, ``|S| <= mu F_n``: ``F_t = -S``, ``dz/dt = v`` (the sole shears);
  - slip: ``F_t = -sign(S) mu F_n``, ``dz/dt = (sign(S) mu F_n - k_t z) / c_t``
    (the slider moves; the spring-damper carries exactly the Coulomb force).

  Both branches agree at ``|S| = mu F_n``: force and dz/dt are continuous, no
  event is needed. Without contact ``mu F_n = 0`` and z relaxes with the time
  constant ``c_t / k_t``. A foot sticks without creeping under any tangential
  load below mu F_n, and the law's stiffness (k_t, c_t) does not grow with the
  load (a velocity-regularised law's slope ``mu F_n / v_s`` does, which at
  50 us RK4 steps would force v_s to several cm/s: docs/model.md).

The power the floor takes out of the robot, ``-F_t v + (F_n - k d) dd/dt -
k_t z dz/dt >= 0`` (what the robot loses minus what the two springs store), is
returned too: the walking plant integrates it
(:data:`plant.walking_integrator.WX_DISSIPATED`), so that the energy balance is
checked, not assumed.
"""

from __future__ import annotations

import numba as nb


@nb.njit(cache=True, inline="always")
def contact_force(depth_m: float, depth_rate_m_s: float, slip_m_s: float, shear_m: float,
                  k: float, c: float, mu: float, k_t: float, c_t: float,
                  ) -> tuple[float, float, float, float]:
    """(F_n N, F_t N along +x, dz/dt m/s, dissipated power W) of one point.

    ``depth_m`` = d, ``depth_rate_m_s`` = dd/dt, ``slip_m_s`` = v, ``shear_m`` = z.
    """
    fn = 0.0
    p_normal = 0.0
    if depth_m > 0.0:
        spring = k * depth_m
        fn = spring * (1.0 + c * depth_rate_m_s)
        if fn < 0.0:
            fn = 0.0
        p_normal = (fn - spring) * depth_rate_m_s
    limit = mu * fn
    stick = k_t * shear_m + c_t * slip_m_s
    if stick <= limit and stick >= -limit:
        ft = -stick
        dz = slip_m_s
    else:
        side = limit if stick > 0.0 else -limit
        ft = -side
        dz = (side - k_t * shear_m) / c_t
    return fn, ft, dz, -ft * slip_m_s + p_normal - k_t * shear_m * dz


@nb.njit(cache=True, inline="always")
def elastic_energy(depth_m: float, shear_m: float, k: float, k_t: float) -> float:
    """Energy stored in one point's normal and tangential springs (J)."""
    normal = 0.5 * k * depth_m * depth_m if depth_m > 0.0 else 0.0
    return normal + 0.5 * k_t * shear_m * shear_m
