"""Lucy's physics: the hybrid pneumatic-mechanical model of paper §4.

Parameters (:mod:`plant.params`), mechanics (:mod:`plant.mechanics`), the
muscle (:mod:`plant.muscle`), antagonistic joints (:mod:`plant.joints`),
pneumatics (:mod:`plant.pneumatics`), the RK4 kernel (:mod:`plant.integrator`)
and the plant on the virtual clock (:class:`plant.plant.LucyPlant`); Lucy on the
floor with a floating base and foot contact is :class:`plant.walking.WalkingPlant`. It
imports numpy, numba and nothing of the project but the leaf ``lucy_hil``.
"""

from __future__ import annotations

import hashlib
from itertools import chain
from pathlib import Path


def _drop_stale_kernel_caches() -> None:
    """Drop the plant's numba caches when any plant source changed.

    numba checks a cached kernel against its own source file only: a kernel that
    inlines another module's kernel, or compiled in another module's constants
    (widths, offsets of the packed vectors), is not recompiled when that module
    changes, and runs the old code. So the digest of all plant sources is kept with
    the caches (``__pycache__/numba-sources.sha256``); when it differs, every plant
    cache file goes and the kernels compile afresh on first use. Nothing happens
    where the folder cannot be written (an installed, read-only copy).
    """
    here = Path(__file__).parent
    cache = here / "__pycache__"
    digest = hashlib.sha256()
    for src in sorted(here.glob("*.py")):
        digest.update(src.name.encode())
        digest.update(src.read_bytes())
    stamp = cache / "numba-sources.sha256"
    try:
        if stamp.read_text() == digest.hexdigest():
            return
    except OSError:
        pass
    try:
        for f in chain(cache.glob("*.nbi"), cache.glob("*.nbc")):
            f.unlink(missing_ok=True)
        cache.mkdir(exist_ok=True)
        stamp.write_text(digest.hexdigest())
    except OSError:
        pass


_drop_stale_kernel_caches()
