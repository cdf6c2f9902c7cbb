"""A small run of bench/fuzz_decoders.py: no decoder raises anything unexpected."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "fuzz_decoders.py"


def test_fuzz_decoders_small_run() -> None:
    spec = importlib.util.spec_from_file_location("fuzz_decoders", SCRIPT)
    assert spec is not None and spec.loader is not None
    fuzz = importlib.util.module_from_spec(spec)
    sys.modules["fuzz_decoders"] = fuzz  # its dataclasses look their module up
    spec.loader.exec_module(fuzz)
    outcomes = fuzz.run(count=1500, seed=7)
    assert len(outcomes) == 9
    for o in outcomes:
        assert o.inputs >= 1500, o.name
        assert not o.unexpected, o.unexpected[0]
        assert sum(o.rejected.values()) > 0.5 * o.inputs, o.name  # most inputs are bad
