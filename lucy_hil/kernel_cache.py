"""Stale numba caches dropped: one digest over every source a kernel may compile in.

numba checks a cached kernel against its own source file only. A kernel that
inlines another module's kernel (``inline="always"``: the host's delta-p unit
inlines the plant's muscle, the recording the plant's mass matrix, the design
script the joints' contractions) or compiles in another module's constants
(the packed vectors' widths and offsets, ``firmware_py.params``) is not
recompiled when that module changes, and silently runs the old code: after a
``git pull`` the results would be those of the previous version. So the digest
of all those sources (:data:`KERNEL_SOURCES`) is kept beside each cache folder
(``__pycache__/numba-sources.sha256``); when it differs, that folder's cached
kernels go and compile afresh on first use. :func:`drop_stale_caches` runs once
per process, when :mod:`lucy_hil` is first imported (every room imports it).

Nothing happens where a folder cannot be written (an installed, read-only copy),
and caches under ``NUMBA_CACHE_DIR`` are left alone (point it at a new folder
after changing the code).
"""

from __future__ import annotations

import hashlib
from itertools import chain
from pathlib import Path

#: Project folders (relative to the repository) whose ``*.py`` files a kernel may
#: compile in, and the single files of other folders that hold kernels.
KERNEL_SOURCES = ("lucy_hil", "plant", "firmware_py", "bus", "host_pc",
                  "hil_tests/core.py", "hil_tests/recording.py",
                  "scripts/design_joint_geometry.py")
#: The stamp beside the cached kernels.
STAMP_NAME = "numba-sources.sha256"


def sources_digest(root: Path) -> str:
    """sha256 over the kernel sources under ``root`` (names and bytes, sorted)."""
    h = hashlib.sha256()
    for entry in KERNEL_SOURCES:
        p = root / entry
        files = sorted(p.glob("*.py")) if p.is_dir() else [p] if p.is_file() else []
        for f in files:
            h.update(f"{entry}/{f.name}".encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def drop_stale_caches(root: Path | None = None) -> list[Path]:
    """Remove the cached kernels of every cache folder whose stamp is not the current
    sources' digest, and stamp it; the folders cleared."""
    root = Path(__file__).resolve().parents[1] if root is None else root
    digest = sources_digest(root)
    folders = {(root / e if (root / e).is_dir() else (root / e).parent) / "__pycache__"
               for e in KERNEL_SOURCES}
    cleared = []
    for cache in sorted(folders):
        stamp = cache / STAMP_NAME
        try:
            if stamp.read_text() == digest:
                continue
        except OSError:
            pass
        try:
            for f in chain(cache.glob("*.nbi"), cache.glob("*.nbc")):
                f.unlink(missing_ok=True)
            cache.mkdir(exist_ok=True)
            stamp.write_text(digest)
            cleared.append(cache)
        except OSError:
            pass
    return cleared
