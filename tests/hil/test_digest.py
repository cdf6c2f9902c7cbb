"""The data digest (hil_tests.digest): what it hashes, and the documented digests.

docs/results.md ("Digests of these runs") quotes each shipped scenario's
``data_sha256`` and the environment fingerprint it was measured under, one table per
development machine; the paper scenario is run again here and its digest compared
with the table whose fingerprint is this machine's (skipped, naming the fields that
differ, when none is).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from hil_tests.digest import (
    NOT_NUMERIC_FIELDS,
    data_sha256,
    environment_fingerprint,
    fingerprint_differences,
    fingerprint_id,
)
from hil_tests.runner import run_scenario
from hil_tests.scenario import load_scenario
from lucy_hil.errors import ParameterError

RESULTS_MD = Path(__file__).parents[2] / "docs" / "results.md"
SECTION = "## Digests of these runs"


def _arrays() -> dict[str, np.ndarray]:
    return {"t_ns": np.arange(4, dtype=np.int64) * 500_000,
            "q_rad": np.array([[0.1, -0.0], [np.nan, 2.5], [1e-300, 3.0], [-1.0, np.inf]]),
            "valves": np.array([[1, -2], [0, 0], [3, 1], [-1, 0]], np.int8),
            "safe": np.array([False, True, False, False])}


def test_data_digest_hashes_numbers_not_their_encoding() -> None:
    a = _arrays()
    want = data_sha256(a)
    assert len(want) == 64 and want == data_sha256(dict(a))
    # other dtypes and byte orders of the same numbers, another key order: same digest
    b = {k: a[k] for k in reversed(list(a))}
    b["q_rad"] = a["q_rad"].astype(">f8")
    b["valves"] = a["valves"].astype(np.int64)
    b["t_ns"] = a["t_ns"].astype(">i8")
    assert data_sha256(b) == want
    # every NaN is the same NaN (a payload or a sign the arithmetic left is not data)
    c = dict(a, q_rad=a["q_rad"].copy())
    c["q_rad"].view(np.uint64)[1, 0] = np.uint64(0xFFF8_0000_0000_0001)
    assert np.isnan(c["q_rad"][1, 0]) and data_sha256(c) == want


def test_data_digest_sees_one_ulp_a_sign_a_name_and_a_shape() -> None:
    a = _arrays()
    want = data_sha256(a)
    q = a["q_rad"].copy()
    q[2, 0] = np.nextafter(q[2, 0], 1.0)
    assert data_sha256(dict(a, q_rad=q)) != want
    q = a["q_rad"].copy()
    q[0, 1] = 0.0  # -0.0 -> +0.0
    assert data_sha256(dict(a, q_rad=q)) != want
    renamed = dict(a)
    renamed["q2_rad"] = renamed.pop("q_rad")
    assert data_sha256(renamed) != want
    assert data_sha256(dict(a, q_rad=a["q_rad"].reshape(2, 4))) != want
    assert data_sha256({k: v for k, v in a.items() if k != "safe"}) != want
    with pytest.raises(ParameterError, match="'label'.*numbers and booleans"):
        data_sha256(dict(a, label=np.array(["a", "b", "c", "d"])))


def test_fingerprint_names_what_the_numbers_depend_on() -> None:
    fp = environment_fingerprint()
    for key in ("numpy", "numba", "llvmlite", "scipy", "cpu_model", "llvm_cpu",
                "llvm_features", "numpy_simd", "openblas", "libc"):
        assert fp[key] and fp[key] != "absent", key
    assert "+" in fp["llvm_features"] or "-avx" in fp["llvm_features"]
    assert fingerprint_id(fp) == fingerprint_id(dict(fp))
    # the log's encoders and the CPU's marketing name do not enter the id
    assert fingerprint_id({**fp, "foxglove-sdk": "0"}) == fingerprint_id(fp)
    assert fingerprint_id({**fp, "numba": "0"}) != fingerprint_id(fp)
    assert fingerprint_differences(fp, {**fp, "numpy": "1.0", "orjson": "0"}) == [
        f"numpy: {fp['numpy']} != 1.0"]
    assert set(NOT_NUMERIC_FIELDS) <= set(fp)


def documented_digests(text: str) -> list[tuple[dict[str, str], dict[str, str]]]:
    """Each table of docs/results.md's digest section: its data digests (scenario ->
    data_sha256) and the fingerprint that follows it."""
    if SECTION not in text:
        raise AssertionError(f"docs/results.md has no {SECTION!r} section")
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    tables = []
    for part in section.split("\n### ")[1:]:
        rows = dict(re.findall(r"^\| `(\w+)` \| `([0-9a-f]{64})` \|", part, re.M))
        block = re.search(r"```json\n(.*?)\n```", part, re.S)
        assert rows and block, f"digest table {part.splitlines()[0]!r} lacks its rows or " \
                               "its fingerprint block"
        tables.append((rows, json.loads(block.group(1))))
    assert tables, "the digest section has no table"
    return tables


def test_docs_quote_every_shipped_scenario_with_a_fingerprint() -> None:
    tables = documented_digests(RESULTS_MD.read_text())
    for rows, fp in tables:
        assert {"paper_single_support", "paper_auto_pm", "air_walk", "air_walk_auto_pm",
                "walk_ground"} <= set(rows)
        assert fp["id"] == fingerprint_id({k: v for k, v in fp.items() if k != "id"})
    assert len({fp["id"] for _, fp in tables}) == len(tables)  # one table per environment


@pytest.mark.slow
def test_paper_scenario_gives_the_documented_data_digest() -> None:
    here = environment_fingerprint()
    differ = {fp["id"]: fingerprint_differences({k: v for k, v in fp.items() if k != "id"},
                                                here)
              for _, fp in documented_digests(RESULTS_MD.read_text())}
    mine = [rows for rows, fp in documented_digests(RESULTS_MD.read_text())
            if not differ[fp["id"]]]
    if not mine:
        pytest.skip("this machine's environment is none of those docs/results.md's digests "
                    "were measured under, so the numbers may differ in their last bits: "
                    + " / ".join(f"{k}: " + "; ".join(d) for k, d in differ.items()))
    rows = mine[0]
    summary = run_scenario(load_scenario("paper_single_support"), None, plots=False).summary
    assert summary["environment"] == here
    assert summary["data_sha256"] == rows["paper_single_support"], (
        "same environment, other numbers: the code changed what the paper scenario "
        "computes; quote the new digest in docs/results.md (lucy-hil digest "
        "paper_single_support ...) and say which figures moved")


def test_compare_shows_the_data_digests_apart_from_the_figures() -> None:
    from hil_tests.compare import Output, compare_runs

    base = {"scenario": "s", "seed": 1, "criteria": [], "log_sha256": "a" * 64,
            "data_sha256": "d" * 64, "zmp_x_m": {"min": -0.01, "max": 0.01}}
    same, _ = compare_runs(Output(Path("a"), "run", base), Output(Path("b"), "run", dict(base)))
    assert "  identical numbers" in same and "other figures differ" not in "\n".join(same)
    other = dict(base, data_sha256="e" * 64, log_sha256="b" * 64)
    lines, _ = compare_runs(Output(Path("a"), "run", base), Output(Path("b"), "run", other))
    assert "  different numbers" in lines and f"                B {'e' * 64}" in lines
    assert not any(line.startswith("data_sha256") for line in lines)  # not a "figure"


def test_cli_digest_prints_the_fingerprint_and_refuses_a_bad_name(
        capsys: pytest.CaptureFixture[str]) -> None:
    from hil_tests.cli import main

    assert main(["digest"]) == 0
    fp = json.loads(capsys.readouterr().out)
    assert fp["id"] == fingerprint_id({k: v for k, v in fp.items() if k != "id"})
    assert main(["digest", "no_such_scenario"]) == 2
    assert "no shipped scenario of that name" in capsys.readouterr().err
