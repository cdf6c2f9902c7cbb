"""Stale numba caches: a change to any kernel source drops every cache folder's kernels
(numba itself checks a kernel's own file only)."""

from __future__ import annotations

from pathlib import Path

from lucy_hil.kernel_cache import KERNEL_SOURCES, STAMP_NAME, drop_stale_caches


def _tree(root: Path) -> None:
    for entry in KERNEL_SOURCES:
        p = root / entry
        folder = p if not entry.endswith(".py") else p.parent
        (folder / "__pycache__").mkdir(parents=True, exist_ok=True)
        src = p / "k.py" if not entry.endswith(".py") else p
        src.write_text("x = 1\n")
        (folder / "__pycache__" / "k.f-1.py311.nbi").write_bytes(b"index")
        (folder / "__pycache__" / "k.f-1.py311.1.nbc").write_bytes(b"code")


def test_a_change_in_one_package_drops_the_kernels_that_may_inline_it(tmp_path: Path) -> None:
    _tree(tmp_path)
    first = drop_stale_caches(tmp_path)  # no stamps yet: everything goes once
    assert len(first) == len({e.rsplit("/", 1)[0] if e.endswith(".py") else e
                              for e in KERNEL_SOURCES})
    assert not list(tmp_path.rglob("*.nbi")) and len(list(tmp_path.rglob(STAMP_NAME))) == len(first)
    (tmp_path / "host_pc" / "__pycache__" / "d.g-2.py311.nbi").write_bytes(b"index")
    assert drop_stale_caches(tmp_path) == []  # nothing changed: the cache stays
    assert (tmp_path / "host_pc" / "__pycache__" / "d.g-2.py311.nbi").exists()
    (tmp_path / "plant" / "k.py").write_text("x = 2\n")  # the plant changed ...
    cleared = drop_stale_caches(tmp_path)
    assert tmp_path / "host_pc" / "__pycache__" in cleared  # ... host_pc's kernels go too
    assert not (tmp_path / "host_pc" / "__pycache__" / "d.g-2.py311.nbi").exists()


def test_an_unwritable_place_is_left_alone(tmp_path: Path) -> None:
    assert drop_stale_caches(tmp_path / "nothing_here") == []
