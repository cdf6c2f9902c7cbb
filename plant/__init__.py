"""Lucy's physics: the hybrid pneumatic-mechanical model of paper §4.

Parameters (:mod:`plant.params`), mechanics (:mod:`plant.mechanics`), the
muscle (:mod:`plant.muscle`), antagonistic joints (:mod:`plant.joints`),
pneumatics (:mod:`plant.pneumatics`), the RK4 kernel (:mod:`plant.integrator`)
and the plant on the virtual clock (:class:`plant.plant.LucyPlant`); Lucy on the
floor with a floating base and foot contact is :class:`plant.walking.WalkingPlant`. It
imports numpy, numba and nothing of the project but the leaf ``lucy_hil``.
"""

from __future__ import annotations

# Stale numba caches (a kernel inlining another module's code) are dropped by
# lucy_hil.kernel_cache when lucy_hil is first imported: plant imports lucy_hil.
import lucy_hil  # noqa: F401,E402
