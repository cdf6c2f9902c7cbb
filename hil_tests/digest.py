"""A run's data digest and the environment its bits depend on (docs/testbench.md, "Digests").

Two digests describe a run:

- ``log_sha256``: the sha256 of ``run.mcap``'s bytes. Besides the recorded
  numbers it depends on the MCAP writer and its zstd compressor (``foxglove-sdk``:
  a new release may pick other matches, other bytes, the same data; its version
  is the MCAP header's library field), the JSON encoder (``orjson``) and the
  lucy-hil version (the metadata record).
- ``data_sha256`` (:func:`data_sha256`): a sha256 over the recorded signal
  arrays themselves, in a canonical order and dtype, so it depends on the
  numbers only, not on how a library happens to encode them.

The numbers depend on the floating-point code that computes them:
:func:`environment_fingerprint` records what that code is (numpy, numba,
llvmlite, scipy versions, the CPU model and the features LLVM compiles the
numba kernels for, numpy's SIMD dispatch, the OpenBLAS kernel, glibc's libm).
Two machines with the same fingerprint (:func:`fingerprint_id`) are expected to
give the same ``data_sha256``; with different ones they may or may not
(docs/testbench.md, "Digests", says which fields moved the bits when measured).
``lucy-hil digest [SCENARIO...]`` prints the fingerprint and the scenarios' digests.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib
import json
import os
import platform
import sys
from collections.abc import Mapping
from importlib import metadata
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lucy_hil.errors import ParameterError

#: Bumped when the canonical form of :func:`data_sha256` changes (then every quoted
#: data digest changes with it).
DATA_DIGEST_VERSION = 1
_HEADER = f"lucy-hil data digest {DATA_DIGEST_VERSION}\n".encode()
#: The one NaN every NaN is hashed as (quiet NaN, no payload, positive sign).
_CANONICAL_NAN = np.float64(np.nan)

#: Distributions whose versions the fingerprint records: the numerical stack and
#: (for ``log_sha256`` only) the log's encoders.
FINGERPRINT_PACKAGES = ("numpy", "numba", "llvmlite", "scipy", "foxglove-sdk", "orjson")
#: CPU features that change the machine code LLVM may emit for the numba kernels
#: (vector width, fused multiply-add) or the libm / OpenBLAS / numpy variant chosen.
CPU_FEATURES = ("sse4.2", "avx", "avx2", "fma", "fma4", "avx512f", "avx512dq", "avx512vl",
                "avx512bw", "avx10.1")
#: Fingerprint fields the numbers do not depend on: the log digest's encoders, the
#: CPU's marketing name, and the CPU name numba compiles for (measured: the same bits
#: for generic, haswell, x86-64 and znver5, docs/testbench.md "Digests"; the features
#: stay in, as they also stand for what libm and OpenBLAS pick). Two fingerprints
#: that differ only here are expected to give the same ``data_sha256``.
NOT_NUMERIC_FIELDS = ("foxglove-sdk", "orjson", "cpu_model", "llvm_cpu")


def _canonical(name: str, column: NDArray[Any]) -> NDArray[Any]:
    """``column`` as little-endian float64 (NaNs made one NaN) or int64 (integers, bools)."""
    a = np.asarray(column)
    if a.dtype.kind == "f":
        out = a.astype("<f8")
        out[np.isnan(out)] = _CANONICAL_NAN
        return out
    if a.dtype.kind in "biu":
        return a.astype("<i8")
    raise ParameterError(f"recorded column {name!r} has dtype {a.dtype}: the data digest "
                         "takes numbers and booleans only")


def data_sha256(arrays: Mapping[str, NDArray[Any]]) -> str:
    """Hex sha256 of recorded arrays (:meth:`hil_tests.recorder.Recorder.as_arrays`).

    Columns in name order; each contributes ``name kind shape`` (kind ``f8`` or
    ``i8``) and its values, C order, as little-endian float64 (every NaN the same
    NaN) or int64 (integers and booleans). Independent of the arrays' own dtypes
    and byte order and of any file format: equal numbers, equal digest.
    """
    h = hashlib.sha256(_HEADER)
    for name in sorted(arrays):
        c = np.ascontiguousarray(_canonical(name, arrays[name]))
        h.update(f"{name} {c.dtype.str[1:]} {'x'.join(map(str, c.shape))}\n".encode())
        h.update(c.tobytes())
    return h.hexdigest()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _llvm_cpu() -> tuple[str, str]:
    """LLVM's host CPU name and the :data:`CPU_FEATURES` it has (``+avx2,-fma4,...``),
    honouring ``NUMBA_CPU_NAME`` / ``NUMBA_CPU_FEATURES`` as numba does."""
    import llvmlite.binding as ll
    import numba

    # numba's own rule (numba.core.codegen): a CPU name alone keeps the host's features
    config: Any = numba.config
    name = config.CPU_NAME or ll.get_host_cpu_name()
    if config.CPU_FEATURES is not None:
        have = {f[1:] for f in config.CPU_FEATURES.split(",") if f.startswith("+")}
    else:
        have = {k for k, v in ll.get_host_cpu_features().items() if v}
    return name, ",".join(("+" if f in have else "-") + f for f in CPU_FEATURES)


def _numpy_simd() -> str:
    """The SIMD targets numpy dispatches to on this CPU (beyond its baseline)."""
    try:
        mu: Any = importlib.import_module("numpy._core._multiarray_umath")
    except ImportError:  # pragma: no cover - numpy < 2
        return "unknown"
    found = [t for t in mu.__cpu_dispatch__ if mu.__cpu_features__.get(t)]
    return ",".join(found) or "baseline only"


def _openblas_core() -> str:
    """The OpenBLAS builds loaded and the kernel each runs (``Haswell``, ``SkylakeX``,
    ...): numpy's (its ``@`` and ``linalg``) and scipy's (numba's ``np.dot`` and
    ``np.linalg`` inside the kernels call it), ``lib kernel; lib kernel``."""
    import scipy.linalg.cython_blas  # noqa: F401  (loads scipy's OpenBLAS, as numba does)

    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower()})
    except OSError:
        return "unknown"
    found = []
    for path in paths:
        lib = ctypes.CDLL(path)
        for symbol in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                       "openblas_get_corename64_", "openblas_get_corename"):
            fn = getattr(lib, symbol, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                found.append(f"{os.path.basename(path).split('-')[0]} {fn().decode()}")
                break
    return "; ".join(found) or "unknown"


#: Environment variables that change which code computes the numbers (numba's target,
#: numpy's dispatch, OpenBLAS's kernel, glibc's libm variants): recorded when set.
NUMERIC_ENV = ("NUMBA_CPU_NAME", "NUMBA_CPU_FEATURES", "NUMBA_FASTMATH", "NUMBA_OPT",
               "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES", "OPENBLAS_CORETYPE",
               "GLIBC_TUNABLES")


def environment_fingerprint() -> dict[str, str]:
    """What a run's numbers (and its log's bytes) depend on: :func:`_fingerprint`,
    measured once per process (a copy each call)."""
    return dict(_fingerprint())


@functools.cache
def _fingerprint() -> dict[str, str]:
    """What a run's numbers (and its log's bytes) depend on, as strings (module docstring).

    Keys: ``python``, one per :data:`FINGERPRINT_PACKAGES`, ``cpu_model``
    (/proc/cpuinfo), ``llvm_cpu`` and ``llvm_features`` (what numba compiles for:
    :data:`CPU_FEATURES` present ``+`` or absent ``-``), ``numpy_simd`` (numpy's
    dispatch targets), ``openblas`` (its kernel), ``libc`` (glibc's libm serves
    numba's and Python's ``math`` calls), ``machine``, ``byteorder`` and ``env``
    (:data:`NUMERIC_ENV` variables set, ``NAME=value`` separated by spaces).
    """
    llvm_cpu, llvm_features = _llvm_cpu()
    libc = " ".join(platform.libc_ver()) or "unknown"
    return {
        "python": platform.python_version(),
        **{p: _version(p) for p in FINGERPRINT_PACKAGES},
        "machine": platform.machine(),
        "cpu_model": _cpu_model(),
        "llvm_cpu": llvm_cpu,
        "llvm_features": llvm_features,
        "numpy_simd": _numpy_simd(),
        "openblas": _openblas_core(),
        "libc": libc,
        "byteorder": sys.byteorder,
        "env": " ".join(f"{k}={os.environ[k]}" for k in NUMERIC_ENV if k in os.environ),
    }


def fingerprint_id(fingerprint: Mapping[str, str]) -> str:
    """A short id (12 hex) of a fingerprint's fields the numbers depend on (all but
    :data:`NOT_NUMERIC_FIELDS`): equal ids, equal ``data_sha256`` expected."""
    numeric = {k: v for k, v in fingerprint.items() if k not in NOT_NUMERIC_FIELDS}
    return hashlib.sha256(json.dumps(numeric, sort_keys=True).encode()).hexdigest()[:12]


def fingerprint_differences(a: Mapping[str, str], b: Mapping[str, str],
                            numeric_only: bool = True) -> list[str]:
    """``key: A != B`` for every field two fingerprints disagree on (with
    ``numeric_only``, the fields :data:`NOT_NUMERIC_FIELDS` names are left out)."""
    keys = sorted(set(a) | set(b))
    return [f"{k}: {a.get(k, '-')} != {b.get(k, '-')}" for k in keys
            if a.get(k) != b.get(k) and not (numeric_only and k in NOT_NUMERIC_FIELDS)]


__all__ = ["CPU_FEATURES", "DATA_DIGEST_VERSION", "FINGERPRINT_PACKAGES", "NOT_NUMERIC_FIELDS",
           "NUMERIC_ENV",
           "data_sha256", "environment_fingerprint", "fingerprint_differences",
           "fingerprint_id", "fingerprint_json"]


def fingerprint_json() -> str:
    """This process's fingerprint with its ``id``, as docs/results.md quotes it."""
    fp = environment_fingerprint()
    return json.dumps({**fp, "id": fingerprint_id(fp)}, indent=2)


def main() -> int:
    """``python -m hil_tests.digest``: this machine's fingerprint (JSON, with its id);
    ``lucy-hil digest SCENARIO...`` adds the scenarios' digests."""
    print(fingerprint_json())
    return 0


if __name__ == "__main__":
    sys.exit(main())
