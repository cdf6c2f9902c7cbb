"""lucy-hil: the project-wide leaf module (version and the root exception).

Every package may import this module; it imports nothing of the project.
"""

__version__ = "0.1.0"

from lucy_hil.kernel_cache import drop_stale_caches as _drop_stale_caches

_drop_stale_caches()  # numba tracks a kernel's own file only (lucy_hil.kernel_cache)
