"""``lucy-hil sweep``: one scenario over a grid or a Monte Carlo sample of its keys.

A sweep is planned, validated, run and collected here (docs/sweeps.md):

- **Specs.** ``--vary KEY=SPEC`` names any scenario key by its dotted path
  (``model_errors.mass``, ``gait.speed_m_per_s``, ``faults[0].at_s``,
  ``seed``) and gives ``LO:HI`` (uniform), ``LO:HI:STEPS`` (a grid of
  ``STEPS`` evenly spaced values, both ends included) or ``A,B,C`` (a list;
  one value sets the key for every case). Without ``--samples`` the specs
  combine as a **grid** (the product of their values, the first ``--vary``
  varying slowest) and a uniform range is refused; with ``--samples N`` all
  keys are drawn together as one **Latin-hypercube** sample of N points
  (``--sampler lhs``, the default: each key's range cut in N equal strata,
  one point in each) or N independent uniform points (``--sampler random``);
  lists and grids are then sampled as equally likely levels. A range of two
  integers on a key whose value is not a float gives integers.
- **Seeds.** The sampling and every case's scenario seed come from
  ``numpy.random.SeedSequence(sweep_seed)`` (the sweep seed defaults to the
  scenario's): case *i*'s seed is ``SeedSequence(sweep_seed, spawn_key=(1, i))``,
  the sample's generator ``spawn_key=(0,)``, so the whole sweep is
  reproducible and each case's noise is its own (``--vary seed=1`` gives every
  case the same seed instead).
- **Validation.** Every spec end and every case is validated with
  :func:`hil_tests.scenario.parse_scenario` before any case runs; a bad key,
  value or range is a ScenarioError naming the ``--vary`` and the key (the
  CLI's exit 2). Two checks need the gait planned and happen when a case is
  built: a gait the planner refuses and a fault after the gait's end; such a
  case is recorded as invalid (``error`` in results.csv) and the sweep exits 2.
- **Cases and resume.** Each case's hash covers its canonical scenario content
  (the TOML dict after the changes, sorted JSON), its overrides, the outputs
  asked for and :func:`code_version`; a case folder ``DIR/cases/<id>/`` whose
  ``case.json`` has the same hash is kept, so rerunning an interrupted sweep
  runs only what is missing. A case's files are made in the worker and written
  by the client under a temporary name, then renamed into place.
- **Engines** (:data:`ENGINES`): ``local``, a process pool of ``--workers``
  processes (forkserver, the simulation imported once per worker), and
  ``dask``, a Dask distributed client for ``--dask tcp://HOST:8786`` or a
  ``LocalCluster`` on loopback for ``--dask local``. A case runs the same
  code on either, from the same task, so the results are the same bytes.
"""

from __future__ import annotations

import csv
import hashlib
import importlib.util
import io
import itertools
import json
import math
import os
import re
import shlex
import shutil
import signal
import socket
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np

from hil_tests.files import read_regular_file
from hil_tests.scenario import Scenario, find_scenario, parse_scenario, read_scenario_file
from hil_tests.verdicts import criterion_results, exact_text
from host_pc.port import factory_file
from lucy_hil import __version__
from lucy_hil.errors import LucyHilError, ParameterError, ScenarioError

#: Most cases one sweep may have.
MAX_CASES = 100_000
#: How many distinct invalid-case messages a validation error lists.
MAX_PROBLEMS_SHOWN = 8
#: The files of a sweep's output folder.
SWEEP_JSON = "sweep.json"
RESULTS_CSV = "results.csv"
RESULTS_PARQUET = "results.parquet"
CASES_DIR = "cases"
CASE_JSON = "case.json"
SUMMARY_JSON = "summary.json"
RUN_LOG = "run.mcap"
#: Headline figures of a run copied into results.csv (dotted summary paths); the
#: largest tracking error over the joints is added as ``max_tracking_error_deg``.
HEADLINE = ("sim_time_s", "single_support_time_s", "zmp_x_m.min", "zmp_x_m.max",
            "body_angle_deg.min", "body_angle_deg.max", "air_used_kg", "safe_state_entries")


# --- key paths ------------------------------------------------------------------------------
_SEGMENT_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_MISSING = object()

KeyPath = tuple[str | int, ...]


def parse_key(key: str) -> KeyPath:
    """``"faults[0].at_s"`` -> ``("faults", 0, "at_s")`` (ParameterError when malformed)."""
    path: list[str | int] = []
    for segment in key.split("."):
        m = _SEGMENT_RE.match(segment)
        if not m:
            raise ParameterError(f"{key!r} is not a key path (write e.g. model_errors.mass, "
                                 "gait.speed_m_per_s or faults[0].at_s)")
        path.append(m.group(1))
        path += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    return tuple(path)


def format_key(path: KeyPath) -> str:
    """The inverse of :func:`parse_key`."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def get_key(data: Any, path: KeyPath) -> Any:
    """The value at ``path`` in a TOML dict, or a sentinel when absent."""
    for p in path:
        if isinstance(p, int):
            if not isinstance(data, list) or p >= len(data):
                return _MISSING
        elif not isinstance(data, Mapping) or p not in data:
            return _MISSING
        data = data[p]
    return data


def set_key(data: Mapping[str, Any], path: KeyPath, value: Any) -> dict[str, Any]:
    """A copy of ``data`` with ``path`` set to ``value`` (the tables and arrays on the
    way copied; a missing table is created). ParameterError when a step does not fit:
    an index into a non-array or past its end, a key into a non-table."""

    def put(node: Any, i: int) -> Any:
        p = path[i]
        where = format_key(path[:i]) or "the scenario"
        if isinstance(p, int):
            if node is _MISSING:
                raise ParameterError(f"{where} is not in the scenario; {format_key(path)} "
                                     "indexes nothing")
            if not isinstance(node, list):
                raise ParameterError(f"{where} is not an array of tables; {format_key(path)} "
                                     "cannot index it")
            if p >= len(node):
                n = len(node)
                raise ParameterError(f"{where} has no entries" if not n else
                                     f"{where} has 1 entry: {where}[0]" if n == 1 else
                                     f"{where} has {n} entries: {where}[0]..{where}[{n - 1}]")
            out_list = list(node)
            out_list[p] = value if i == len(path) - 1 else put(node[p], i + 1)
            return out_list
        if node is _MISSING:
            node = {}
        if not isinstance(node, Mapping):
            raise ParameterError(f"{where} is a value, not a table; {format_key(path)} "
                                 "cannot be set in it")
        out = dict(node)
        out[p] = value if i == len(path) - 1 else put(node.get(p, _MISSING), i + 1)
        return out

    result = put(data, 0)
    assert isinstance(result, dict)
    return result


# --- values ---------------------------------------------------------------------------------
def parse_value(text: str) -> Any:
    """A TOML value (``0.05``, ``3``, ``true``, ``"x"``, ``[20, 25, 60]``), else the text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def toml_text(value: Any) -> str:
    """A value as :func:`parse_value` reads it back exactly (floats by ``repr``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return value if parse_value(value) == value and "," not in value else json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_text(v) for v in value) + "]"
    return json.dumps(value)


def split_list(text: str) -> list[str]:
    """``A,B,C`` split at the commas outside brackets and quotes."""
    items: list[str] = []
    depth, quote, start = 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:i])
            start = i + 1
    items.append(text[start:])
    return items


def apply_setting(data: Mapping[str, Any], text: str, flag: str = "--set") -> dict[str, Any]:
    """``data`` with one ``KEY=VALUE`` applied (``lucy-hil run --set``)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ParameterError(f"{flag} {text!r}: write KEY=VALUE, e.g. model_errors.mass=0.1")
    try:
        return set_key(data, parse_key(key.strip()), parse_value(value))
    except ParameterError as exc:
        raise ParameterError(f"{flag} {text}: {exc}") from None


# --- specs ----------------------------------------------------------------------------------
#: A number as TOML and Python write it: an underscore only between two digits ("1_000").
_NUMBER = r"[+-]?(?:\d(?:_?\d)*(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_RANGE_RE = re.compile(rf"^({_NUMBER}):({_NUMBER})(?::(\d+))?$")


@dataclass(frozen=True)
class Vary:
    """One ``--vary KEY=SPEC``: a uniform range (``levels`` None) or the values to take."""

    text: str
    key: str
    path: KeyPath
    lo: float | None = None
    hi: float | None = None
    integer: bool = False
    levels: tuple[Any, ...] | None = None

    @property
    def kind(self) -> str:
        return "uniform" if self.levels is None else "levels"

    def extremes(self) -> tuple[Any, ...]:
        """The values validation must accept: both ends of a range, every level."""
        return (self.lo, self.hi) if self.levels is None else self.levels

    def draw(self, u: float) -> Any:
        """The value at ``u`` in [0, 1): within the range, or the level it falls on."""
        if self.levels is not None:
            return self.levels[min(int(u * len(self.levels)), len(self.levels) - 1)]
        assert self.lo is not None and self.hi is not None
        if self.integer:
            return min(int(self.lo) + int(u * (self.hi - self.lo + 1)), int(self.hi))
        return float(self.lo + u * (self.hi - self.lo))


def parse_vary(text: str, base: Mapping[str, Any]) -> Vary:
    """Read one ``KEY=SPEC`` (ParameterError naming it when malformed)."""
    key, sep, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key or not spec:
        raise ParameterError(f"--vary {text!r}: write KEY=SPEC with SPEC LO:HI (uniform), "
                             "LO:HI:STEPS (grid) or A,B,C (list)")
    try:
        path = parse_key(key)
    except ParameterError as exc:
        raise ParameterError(f"--vary {text}: {exc}") from None
    m = _RANGE_RE.match(spec)
    if m is None:
        items = split_list(spec)
        if any(not i.strip() for i in items):
            raise ParameterError(f"--vary {text}: an empty value in the list")
        return Vary(text, key, path, levels=tuple(parse_value(i) for i in items))
    lo_s, hi_s, steps_s = m.groups()
    lo, hi = float(lo_s.replace("_", "")), float(hi_s.replace("_", ""))
    current = get_key(base, path)
    integer = (not any(c in s for s in (lo_s, hi_s) for c in ".eE")
               and not isinstance(current, float))
    if not lo < hi:
        raise ParameterError(f"--vary {text}: LO must be below HI")
    if steps_s is None:
        return Vary(text, key, path, lo=lo, hi=hi, integer=integer)
    steps = int(steps_s)
    if steps < 2:
        raise ParameterError(f"--vary {text}: STEPS must be 2 or more (for one value write "
                             f"{key}=VALUE)")
    if steps > MAX_CASES:  # refused before its values are made (1e9 of them would not fit)
        raise ParameterError(f"--vary {text}: {steps} steps make more than {MAX_CASES} "
                             "cases")
    if integer:
        span = int(hi) - int(lo)
        if span % (steps - 1):
            raise ParameterError(f"--vary {text}: {steps} steps from {int(lo)} to {int(hi)} "
                                 "are not whole numbers; write LO and HI as decimals "
                                 "(1.0:2.0:3) for a real range")
        levels: tuple[Any, ...] = tuple(int(lo) + k * span // (steps - 1) for k in range(steps))
    else:
        levels = tuple(float(x) for x in np.linspace(lo, hi, steps))
    return Vary(text, key, path, lo=lo, hi=hi, integer=integer, levels=levels)


def _lhs(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    """A Latin hypercube: in each column one point in each of the n strata."""
    u = np.empty((n, d))
    for j in range(d):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


def _random(n: int, d: int, rng: np.random.Generator) -> np.ndarray:
    return rng.random((n, d))


#: ``--sampler`` name -> (n points, d keys, generator) -> points in [0, 1)^d.
SAMPLERS: dict[str, Callable[[int, int, np.random.Generator], np.ndarray]] = {
    "lhs": _lhs, "random": _random}


def case_seed(sweep_seed: int, index: int) -> int:
    """Case ``index``'s scenario seed, from the sweep seed (0 .. 2**63 - 1)."""
    ss = np.random.SeedSequence(sweep_seed, spawn_key=(1, index))
    return int(ss.generate_state(1, np.uint64)[0]) >> 1


# --- the code a case runs -------------------------------------------------------------------
#: Packages whose source makes a run's results.
CODE_PACKAGES = ("lucy_hil", "plant", "firmware_py", "bus", "host_pc", "hil_tests")
#: hil_tests files and folders that only read results (changing them keeps finished cases).
NOT_RESULTS = ("hil_tests/cli.py", "hil_tests/compare.py", "hil_tests/junit.py",
               "hil_tests/report.py", "hil_tests/pytest_plugin.py", "hil_tests/verdicts.py",
               "hil_tests/conformance/", "hil_tests/scripts/", "hil_tests/scenarios/")


@lru_cache(maxsize=1)
def code_version() -> str:
    """``<version>+<sha256 prefix>`` of the source that makes a run (:data:`CODE_PACKAGES`,
    ``*.py`` and ``*.dbc``, less :data:`NOT_RESULTS`): part of every case's hash."""
    h = hashlib.sha256()
    for package in CODE_PACKAGES:
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            continue
        root = Path(next(iter(spec.submodule_search_locations)))
        for f in sorted(root.rglob("*")):
            rel = f"{package}/{f.relative_to(root).as_posix()}"
            if (f.suffix not in (".py", ".dbc") or "__pycache__" in f.parts
                    or rel.startswith(NOT_RESULTS)):
                continue
            h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    return f"{__version__}+{h.hexdigest()[:12]}"


def controller_source(name: str | None) -> str | None:
    """sha256 of the file a scenario's ``[host] controller`` names when it lies outside
    :data:`CODE_PACKAGES` (a user's own controller, ``path/to/file.py:factory`` or a
    module of the user's: editing it reruns the cases; the modules it imports in turn
    are not followed); None for the project's own and for a name that does not load
    (the scenario's check says so)."""
    if not name:
        return None
    module = name.rpartition(":")[0]
    if module.split(".")[0] in CODE_PACKAGES:
        return None  # in code_version()
    path = factory_file(name)
    try:
        return None if path is None else hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


# --- the plan -------------------------------------------------------------------------------
@dataclass(frozen=True)
class CaseTask:
    """What a worker needs to run one case (picklable; no paths of the client's)."""

    id: str
    hash: str
    data: dict[str, Any]
    source: str
    duration_s: float | None
    link: str | None
    plots: bool
    logs: bool


@dataclass(frozen=True)
class Case:
    """One case: its id, the varied keys' values and its scenario seed."""

    index: int
    values: dict[str, Any]
    seed: int
    task: CaseTask

    @property
    def id(self) -> str:
        return self.task.id


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep: the scenario, the specs and every case."""

    scenario_path: str
    name: str
    varies: tuple[Vary, ...]
    samples: int | None
    sampler: str
    seed: int
    duration_s: float | None
    link: str | None
    plots: bool
    logs: bool
    cases: tuple[Case, ...]
    code_version: str

    @property
    def keys(self) -> list[str]:
        return [v.key for v in self.varies]

    def command(self, out: str | Path) -> str:
        """The ``lucy-hil sweep`` command line of this plan."""
        args = ["lucy-hil", "sweep", self.scenario_path]
        for v in self.varies:
            args += ["--vary", v.text]
        if self.samples is not None:
            args += ["--samples", str(self.samples)]
            if self.sampler != "lhs":
                args += ["--sampler", self.sampler]
        args += ["--seed", str(self.seed)]
        args += _override_args(self.duration_s, self.link)
        if self.plots:
            args.append("--plots")
        if self.logs:
            args.append("--logs")
        args += ["--out", str(out)]
        return shlex.join(args)

    def case_command(self, case: Case) -> str:
        """The one ``lucy-hil run`` command that reproduces ``case`` (from the same folder)."""
        args = ["lucy-hil", "run", self.scenario_path]
        for key, value in case.values.items():
            if key != "seed":
                args += ["--set", f"{key}={toml_text(value)}"]
        args += ["--seed", str(case.seed)]
        args += _override_args(self.duration_s, self.link)
        args += ["--out", f"out/{self.name}-case-{case.id}"]
        return shlex.join(args)


def _override_args(duration_s: float | None, link: str | None) -> list[str]:
    return ([] if duration_s is None else ["--duration", repr(duration_s)]) + (
        [] if link is None else ["--link", link])


def canonical_json(x: Any) -> str:
    """Sorted, compact JSON (TOML dates as strings): what a case's hash covers."""
    return json.dumps(x, sort_keys=True, separators=(",", ":"), default=str, allow_nan=False)


def plan_sweep(scenario_path: str | Path, vary: Sequence[str] = (), *,
               samples: int | None = None, sampler: str = "lhs", seed: int | None = None,
               duration_s: float | None = None, link: str | None = None,
               plots: bool = False, logs: bool = False,
               progress: Callable[[int, int], None] | None = None) -> SweepPlan:
    """Plan and validate a sweep; every problem raises a LucyHilError (exit 2).
    ``progress(done, total)`` after each case is checked (a case with ``pm_bar = "auto"``
    runs the gait planner: about a second each that differs in what the plan sees)."""
    source = str(find_scenario(scenario_path))  # a path, or a shipped scenario's name
    base = read_scenario_file(source)
    scenario = parse_scenario(base, source, duration_s=duration_s, link=link)
    if sampler not in SAMPLERS:
        raise ParameterError(f"--sampler {sampler!r}: choose {', '.join(SAMPLERS)}")
    if samples is not None and not 1 <= samples <= MAX_CASES:
        raise ParameterError(f"--samples {samples}: must be within 1..{MAX_CASES}")
    if seed is not None and not 0 <= seed <= 2**63 - 1:
        raise ParameterError(f"--seed {seed}: must be within 0..2**63-1")
    sweep_seed = scenario.seed if seed is None else seed
    varies = tuple(parse_vary(v, base) for v in vary)
    keys = [v.key for v in varies]
    for i, a in enumerate(varies):  # by the parsed path: faults[00] is faults[0]
        for b in varies[i + 1:]:
            shorter = min(len(a.path), len(b.path))
            if tuple(a.path[:shorter]) == tuple(b.path[:shorter]):
                what = ("more than once" if len(a.path) == len(b.path)
                        else "and a key inside it")
                raise ParameterError(f"--vary names {a.key} {what} ({b.text}): which value "
                                     "would a case take?")
    if samples is None:
        uniform = [v.text for v in varies if v.levels is None]
        if uniform:
            raise ParameterError(f"--vary {uniform[0]}: a uniform range needs --samples N "
                                 "(a Monte Carlo sample); for a grid write LO:HI:STEPS")
        n = math.prod(len(v.levels or ()) for v in varies)
        if n > MAX_CASES:
            raise ParameterError(f"the grid has {n} cases, more than {MAX_CASES}")
    _check_extremes(varies, base, source, duration_s, link)

    if samples is None:
        rows = [dict(zip(keys, combo, strict=True))
                for combo in itertools.product(*(v.levels or () for v in varies))]
    else:
        rng = np.random.default_rng(np.random.SeedSequence(sweep_seed, spawn_key=(0,)))
        u = SAMPLERS[sampler](samples, len(varies), rng)
        rows = [{v.key: v.draw(float(u[i, j])) for j, v in enumerate(varies)}
                for i in range(samples)]
    version = code_version()
    width = max(4, len(str(len(rows) - 1)))
    cases: list[Case] = []
    problems: dict[str, list[str]] = {}
    for i, values in enumerate(rows):
        data: dict[str, Any] = dict(base)
        for v in varies:
            data = set_key(data, v.path, values[v.key])
        case_seed_v = values["seed"] if "seed" in values else case_seed(sweep_seed, i)
        data["seed"] = case_seed_v
        case_id = f"{i:0{width}d}"
        try:
            _check_emulated(parse_scenario(data, source, duration_s=duration_s, link=link))
        except ScenarioError as exc:
            label = ", ".join(f"{k}={toml_text(x)}" for k, x in values.items())
            problems.setdefault(str(exc), []).append(f"case {case_id} ({label})")
        else:
            host = data.get("host")
            controller = controller_source(host.get("controller") if isinstance(host, dict)
                                           else None)
            digest = hashlib.sha256(canonical_json({
                "scenario": data, "duration_s": duration_s, "link": link,
                "outputs": {"plots": plots, "logs": logs}, "code": version,
                **({"controller_source": controller} if controller else {}),
            }).encode()).hexdigest()
            task = CaseTask(case_id, digest, data, source, duration_s, link, plots, logs)
            cases.append(Case(i, values, int(case_seed_v), task))
        if progress is not None:
            progress(i + 1, len(rows))
    if problems:
        lines = [f"{len(rows) - len(cases)} of {len(rows)} cases are invalid:"]
        for msg, where in list(problems.items())[:MAX_PROBLEMS_SHOWN]:
            more = f" and {len(where) - 1} more" if len(where) > 1 else ""
            lines.append(f"  {where[0]}{more}: {msg}")
        raise ScenarioError("\n".join(lines))
    return SweepPlan(source, scenario.name, varies, samples, sampler, sweep_seed, duration_s,
                     link, plots, logs, tuple(cases), version)


def _check_emulated(scenario: Scenario) -> None:
    """A sweep's cases run on the emulated robot in virtual time (not over a real link)."""
    from hil_tests.host_run import needs_external_robot

    if needs_external_robot(scenario.link):
        raise ScenarioError(f"{scenario.source}: link: {scenario.link} needs a robot on its "
                            "other end; a sweep runs emulated cases (emu://, serial://pty, "
                            "can://virtual/...)")


def _check_extremes(varies: Sequence[Vary], base: Mapping[str, Any], source: str,
                    duration_s: float | None, link: str | None) -> None:
    """Each spec's ends and levels, one key at a time on the base scenario."""
    problems: list[str] = []
    for v in varies:
        for x in v.extremes():
            value = int(x) if v.integer and v.levels is None else x
            try:
                data = set_key(base, v.path, value)
            except ParameterError as exc:
                problems.append(f"--vary {v.text}: {exc}")
                break
            try:
                parse_scenario(data, source, duration_s=duration_s, link=link)
            except ScenarioError as exc:
                problems.append(f"--vary {v.text}: {exc}")
                break
    if problems:
        raise ScenarioError("\n".join(problems))


# --- a case, run in a worker ----------------------------------------------------------------
@dataclass
class CaseOutcome:
    """What a worker hands back: the case's files, or why it could not run."""

    id: str
    hash: str
    code_version: str
    files: dict[str, bytes] = field(default_factory=dict)
    error: str | None = None
    wall_s: float = 0.0
    cpu_s: float = 0.0  #: the worker process's CPU time for the case


def run_case(task: CaseTask) -> CaseOutcome:
    """Run one case in a scratch folder and return its files (summary.json, and the figures
    or the run log when asked). A LucyHilError found while building it (a gait the planner
    refuses, a fault after the gait's end) is returned as the case's error."""
    from hil_tests.runner import run_scenario

    start, cpu = time.perf_counter(), time.process_time()
    outcome = CaseOutcome(task.id, task.hash, code_version())
    with tempfile.TemporaryDirectory(prefix="lucy-hil-case-") as tmp:
        try:
            scenario = parse_scenario(task.data, task.source, duration_s=task.duration_s,
                                      link=task.link)
            run_scenario(scenario, tmp, None, plots=task.plots)
        except LucyHilError as exc:
            outcome.error = str(exc)
        else:
            for f in sorted(Path(tmp).iterdir()):
                if f.name != RUN_LOG or task.logs:
                    outcome.files[f.name] = f.read_bytes()
    outcome.wall_s = time.perf_counter() - start
    outcome.cpu_s = time.process_time() - cpu
    return outcome


# --- engines --------------------------------------------------------------------------------
class Engine(Protocol):
    """Runs cases somewhere and yields their outcomes as they finish."""

    #: How many cases run at once.
    workers: int

    def run(self, tasks: Sequence[CaseTask]) -> Iterator[CaseOutcome]: ...

    def close(self, cancel: bool = False) -> None: ...


def _worker_start(client_pid: int) -> None:
    """A pool worker leaves Ctrl-C to the client, which stops it; and ends when the
    client is gone (killed outright: SIGKILL leaves it no time to stop its workers,
    which would otherwise finish their case and wait on a queue nobody reads, for
    ever). Its parent is the forkserver, not the client: a thread looks for the client
    every :data:`CLIENT_CHECK_S`."""
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while True:
            time.sleep(CLIENT_CHECK_S)
            try:
                os.kill(client_pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except PermissionError:  # pragma: no cover - a pid reused by another user
                os._exit(1)

    threading.Thread(target=watch, name="lucy-hil client watch", daemon=True).start()


#: How often a pool worker looks whether its client still lives, s.
CLIENT_CHECK_S = 1.0


#: ``--workers`` beyond this many per core is refused (each is a process holding the
#: simulation: 100 000 of them were accepted and would have been started).
MAX_WORKERS_PER_CORE = 4


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class LocalPool:
    """``workers`` processes on this machine (forkserver with the simulation preloaded)."""

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.workers = workers or default_workers()
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(["hil_tests.sweep", "hil_tests.runner"])
        self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx,
                                         initializer=_worker_start, initargs=(os.getpid(),))

    def run(self, tasks: Sequence[CaseTask]) -> Iterator[CaseOutcome]:
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        try:
            for f in as_completed([self._pool.submit(run_case, t) for t in tasks]):
                yield f.result()
        except BrokenProcessPool:
            raise ParameterError("a worker process died (killed, or out of memory?); the "
                                 "cases that finished are kept: run the same command again "
                                 "to resume") from None

    def close(self, cancel: bool = False) -> None:
        if cancel:  # Ctrl-C: the cases in flight are dropped (rerun resumes)
            for p in list(getattr(self._pool, "_processes", {}).values()):
                p.terminate()
        self._pool.shutdown(wait=True, cancel_futures=cancel)


#: How long :func:`check_dask_address` waits for a scheduler's port to take a connection, s.
DASK_CONNECT_TIMEOUT_S = 2.0


def check_dask_address(address: str) -> None:
    """``--dask`` names a scheduler: ``tcp://HOST:PORT`` (or tls://, ucx://, inproc://),
    a port in 1..65535, and a TCP one that takes a connection within
    :data:`DASK_CONNECT_TIMEOUT_S` (refused at once is one line, not a 10 s timeout)."""
    m = re.match(r"^(tcp|tls|ucx|inproc)://(.*)$", address)
    if m is None:
        raise ParameterError(f"--dask {address!r}: give the scheduler's address, "
                             "tcp://HOST:8786, or local")
    if m.group(1) != "tcp":
        return
    host, sep, port_text = m.group(2).rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ParameterError(f"--dask {address!r}: write tcp://HOST:PORT, PORT 1..65535")
    try:
        socket.create_connection((host, int(port_text)), timeout=DASK_CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ParameterError(f"--dask {address}: cannot reach the Dask scheduler "
                             f"({exc.strerror or exc})") from None


class DaskEngine:
    """A Dask distributed client: ``address`` ``tcp://HOST:PORT`` (a running scheduler)
    or ``local`` (a LocalCluster of ``workers`` processes on 127.0.0.1, one thread each)."""

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        import logging

        try:
            import distributed
        except ImportError:
            raise ParameterError("--dask needs the Dask 'distributed' package: pip install "
                                 "'lucy-hil[dask]'") from None
        self._distributed = distributed
        self._cluster: Any = None
        address = address or "local"
        if address == "local":
            self._cluster = distributed.LocalCluster(
                n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
                host="127.0.0.1", dashboard_address=None, silence_logs=logging.ERROR)
            self._client = distributed.Client(self._cluster)
        else:
            if workers is not None:
                raise ParameterError("--workers applies to the local pool and --dask local; "
                                     "a Dask cluster has the workers it has")
            check_dask_address(address)
            try:
                self._client = distributed.Client(address, timeout=10)
            except (OSError, TimeoutError) as exc:
                raise ParameterError(f"--dask {address}: cannot reach the Dask scheduler "
                                     f"({exc})") from None
            except Exception as exc:  # noqa: BLE001 - something answered, not a scheduler
                raise ParameterError(f"--dask {address}: what answers there is not a Dask "
                                     f"scheduler ({type(exc).__name__}: {exc})") from None
        self.workers = max(1, sum(w.get("nthreads", 1) for w in
                                  self._client.scheduler_info()["workers"].values()))
        self._futures: list[Any] = []

    def run(self, tasks: Sequence[CaseTask]) -> Iterator[CaseOutcome]:
        self._futures = self._client.map(run_case, list(tasks), pure=False)
        for f in self._distributed.as_completed(self._futures):
            yield f.result()

    def close(self, cancel: bool = False) -> None:
        if cancel and self._futures:
            self._client.cancel(self._futures)
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


#: Engine name -> class; ``--dask`` selects ``dask``, else ``local``.
ENGINES: dict[str, Callable[[int | None, str | None], Engine]] = {
    "local": LocalPool, "dask": DaskEngine}


# --- records and the output folder ----------------------------------------------------------
@dataclass(frozen=True)
class CaseRecord:
    """A finished case as the output folder holds it."""

    id: str
    values: dict[str, Any]
    seed: int
    hash: str
    command: str
    summary: dict[str, Any] | None
    error: str | None

    @property
    def passed(self) -> bool | None:
        """None for an invalid case."""
        return None if self.summary is None else bool(self.summary["passed"])


def _case_json(plan: SweepPlan, case: Case, outcome: CaseOutcome) -> dict[str, Any]:
    return {"id": case.id, "hash": case.task.hash, "values": case.values, "seed": case.seed,
            "command": plan.case_command(case), "code_version": outcome.code_version,
            "error": outcome.error, "wall_time_s": outcome.wall_s, "cpu_time_s": outcome.cpu_s,
            "scenario": case.task.data}


def write_case(out: Path, plan: SweepPlan, case: Case, outcome: CaseOutcome) -> None:
    """The case's folder, made under a temporary name and renamed into place (case.json,
    written last, marks it finished)."""
    cases = out / CASES_DIR
    cases.mkdir(parents=True, exist_ok=True)
    final = cases / case.id
    tmp = Path(tempfile.mkdtemp(prefix=f".{case.id}.", dir=cases))
    for name, data in outcome.files.items():
        (tmp / name).write_bytes(data)
    (tmp / CASE_JSON).write_text(json.dumps(_case_json(plan, case, outcome), indent=2,
                                            default=str) + "\n")
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)


def read_case(folder: Path) -> CaseRecord | None:
    """A finished case folder's record (None when unfinished or unreadable)."""
    try:  # regular files only: a FIFO in a case's place never blocks a resume
        meta = json.loads(read_regular_file(folder / CASE_JSON))
        summary = (None if meta["error"]
                   else json.loads(read_regular_file(folder / SUMMARY_JSON)))
    except (ParameterError, ValueError, KeyError, TypeError, RecursionError):
        return None
    shapes = ((meta.get("id"), str), (meta.get("values"), dict), (meta.get("seed"), int),
              (meta.get("hash"), str), (meta.get("command"), str))
    if (not all(isinstance(v, t) for v, t in shapes)
            or not isinstance(meta.get("error"), str | None)
            or (summary is not None and not (isinstance(summary, dict)
                                             and isinstance(summary.get("passed"), bool)
                                             and isinstance(summary.get("criteria"), list)))):
        return None  # not what a case writes (edited, corrupted): run again
    return CaseRecord(meta["id"], meta["values"], meta["seed"], meta["hash"], meta["command"],
                      summary, meta["error"])


#: The lock a sweep holds on its folder while it runs (``flock``: released when the
#: process ends, however it ends).
SWEEP_LOCK = ".lucy-hil-sweep.lock"


def lock_sweep_folder(out: str | Path) -> IO[str]:
    """Hold ``out`` for this sweep: a second sweep into it while this one runs is refused
    (ParameterError) instead of both overwriting each other's cases. Keep the returned
    file open while the sweep runs; closing it (or the process ending) lets go."""
    import fcntl

    f = open(Path(out) / SWEEP_LOCK, "a+")  # noqa: SIM115 - held open by the caller
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        who = f.read().strip() or "a live process"
        f.close()
        raise ParameterError(f"--out {out}: another lucy-hil sweep ({who}) is running into "
                             "this folder; give another --out") from None
    f.truncate(0)
    f.write(f"pid {os.getpid()}")
    f.flush()
    return f


def check_sweep_folder(plan: SweepPlan, out: str | Path) -> None:
    """``out`` may take ``plan``: not a folder of other cases than a sweep's (a ``cases``
    folder without ``sweep.json``), and no finished case of another plan there that this
    one would delete or replace (an id it has not, or the same id with other values): a
    finished case is never lost silently. The same cases of an earlier code version
    are run again (their hash differs, their values not)."""
    p = Path(out)
    folder = p / CASES_DIR
    if not folder.is_dir():
        return
    if not (p / SWEEP_JSON).exists():
        raise ParameterError(f"--out {out}: holds a {CASES_DIR}/ folder but no {SWEEP_JSON}: "
                             "not a sweep's folder; give another --out")
    by_id = {c.id: c for c in plan.cases}
    other: list[str] = []
    for d in sorted(folder.iterdir()):
        rec = read_case(d) if d.is_dir() and not d.name.startswith(".") else None
        if rec is None:
            continue
        case = by_id.get(rec.id)
        if (case is None or canonical_json(case.values) != canonical_json(rec.values)
                or case.seed != rec.seed):
            other.append(rec.id)
    if other:
        raise ParameterError(
            f"--out {out}: holds {len(other)} finished case(s) of another plan (first: "
            f"{other[0]}) that this sweep would delete or replace; give another --out, or "
            f"remove {folder} to start afresh")


def plan_json(plan: SweepPlan, out: str | Path) -> dict[str, Any]:
    """``sweep.json``: the sweep's definition and its cases."""
    return {"scenario": plan.scenario_path, "name": plan.name,
            "vary": [v.text for v in plan.varies], "keys": plan.keys,
            "samples": plan.samples, "sampler": plan.sampler if plan.samples else "grid",
            "seed": plan.seed, "duration_s": plan.duration_s, "link": plan.link,
            "plots": plan.plots, "logs": plan.logs, "code_version": plan.code_version,
            "command": plan.command(out),
            "cases": [{"id": c.id, "values": c.values, "seed": c.seed, "hash": c.task.hash}
                      for c in plan.cases]}


def _write_text(path: Path, text: str) -> None:
    from hil_tests.runlog import atomic_output

    with atomic_output(path) as f:
        f.write(text.encode())


# --- results.csv ----------------------------------------------------------------------------
def _get(summary: Mapping[str, Any], dotted: str) -> Any:
    x: Any = summary
    for p in dotted.split("."):
        x = x.get(p) if isinstance(x, Mapping) else None
    return x


def case_row(record: CaseRecord, keys: Sequence[str]) -> dict[str, Any]:
    """One results.csv row: id, varied values, seed, passed, error, headline figures, the
    log's sha256, and per criterion its verdict, worst value, margin and signal."""
    row: dict[str, Any] = {"id": record.id}
    for k in keys:
        row[k] = record.values.get(k)
    if "seed" not in keys:
        row["seed"] = record.seed
    row["passed"] = record.passed
    row["error"] = record.error or ""
    s = record.summary
    if s is None:
        return row
    for h in HEADLINE:
        row[h] = _get(s, h)
    errors = [j.get("max_abs_tracking_error_deg") for j in s.get("joints", {}).values()]
    finite = [e for e in errors if isinstance(e, int | float)]
    row["max_tracking_error_deg"] = max(finite) if finite else None
    row["log_sha256"] = s.get("log_sha256", "")
    for r in criterion_results(s.get("criteria", [])):
        row[f"{r.name}.passed"] = r.passed
        row[f"{r.name}.value"] = r.value
        row[f"{r.name}.margin"] = r.margin
        row[f"{r.name}.signal"] = r.signal
    return row


def results_table(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[Any]]]:
    """The columns (in first-seen order) and the rows' values under them."""
    columns: list[str] = []
    for r in rows:
        columns += [c for c in r if c not in columns]
    return columns, [[r.get(c) for c in columns] for r in rows]


def results_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """results.csv's text (floats by ``repr``: the same results give the same bytes)."""
    columns, values = results_table(rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in values:
        w.writerow([exact_text(x, null="") for x in r])
    return buf.getvalue()


def write_parquet(path: Path, rows: Sequence[Mapping[str, Any]]) -> bool:
    """results.parquet when pyarrow is importable (False when it is not). A column of
    numbers is float64 (int64 when all are integers), of booleans bool, else string."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    columns, values = results_table(rows)
    arrays = {}
    for j, name in enumerate(columns):
        col = [r[j] for r in values]
        present = [x for x in col if x is not None]
        if present and all(isinstance(x, bool) for x in present):
            arrays[name] = pa.array(col, pa.bool_())
        elif present and all(isinstance(x, int) and not isinstance(x, bool) for x in present):
            arrays[name] = pa.array(col, pa.int64())
        elif present and all(isinstance(x, int | float) and not isinstance(x, bool)
                             for x in present):
            arrays[name] = pa.array([None if x is None else float(x) for x in col], pa.float64())
        else:
            arrays[name] = pa.array([None if x is None else exact_text(x) for x in col],
                                    pa.string())
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(pa.table(arrays), tmp)
    tmp.replace(path)
    return True


# --- running --------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """A finished sweep: its records in case order and how the run went."""

    plan: SweepPlan
    out: Path
    records: list[CaseRecord]
    kept: int  #: cases found finished in the folder
    ran: int  #: cases run now
    engine_start_s: float = 0.0  #: starting the engine (pool or cluster), wall s
    run_s: float = 0.0  #: running the cases, wall s
    files: list[Path] = field(default_factory=list)

    @property
    def failed(self) -> list[CaseRecord]:
        return [r for r in self.records if r.passed is False]

    @property
    def invalid(self) -> list[CaseRecord]:
        return [r for r in self.records if r.error is not None]

    @property
    def passed(self) -> list[CaseRecord]:
        return [r for r in self.records if r.passed]


#: ``(record, cases done, cases failed or invalid, cases in all)`` after each case.
Progress = Callable[[CaseRecord, int, int, int], None]


def finished_cases(plan: SweepPlan, out: Path) -> dict[str, CaseRecord]:
    """The plan's cases already finished in ``out`` (same id and hash)."""
    done: dict[str, CaseRecord] = {}
    for case in plan.cases:
        rec = read_case(out / CASES_DIR / case.id)
        if rec is not None and rec.hash == case.task.hash:
            done[case.id] = rec
    return done


def run_sweep(plan: SweepPlan, out: str | Path, engine: str = "local", *,
              workers: int | None = None, address: str | None = None,
              progress: Progress | None = None,
              on_start: Callable[[int, int, int], None] | None = None) -> SweepResult:
    """Run the plan's unfinished cases on ``engine`` (:data:`ENGINES`), then write
    results.csv (+ results.parquet) and report.html. ``on_start(kept, to_run, workers)`` is
    called once the engine has started (workers 0 when nothing is left to run). A
    KeyboardInterrupt stops the engine (finished cases stay; rerunning resumes) and
    propagates."""
    out = Path(out)
    done = finished_cases(plan, out)
    todo = [c for c in plan.cases if c.id not in done]
    by_id = {c.id: c for c in plan.cases}
    bad = sum(1 for r in done.values() if r.passed is not True)
    result = SweepResult(plan, out, [], kept=len(done), ran=0)
    t0 = time.perf_counter()
    eng = ENGINES[engine](workers, address) if todo else None  # a bad address: nothing written
    t1 = time.perf_counter()
    result.engine_start_s = t1 - t0
    cancel = True
    try:
        out.mkdir(parents=True, exist_ok=True)
        _write_text(out / SWEEP_JSON, json.dumps(plan_json(plan, out), indent=2, default=str)
                    + "\n")
        _remove_stale(plan, out)
        if on_start is not None:
            on_start(len(done), len(todo), eng.workers if eng is not None else 0)
        for outcome in eng.run([c.task for c in todo]) if eng is not None else ():
            case = by_id[outcome.id]
            if outcome.code_version != plan.code_version:
                raise ParameterError(
                    f"the {engine} workers run lucy-hil {outcome.code_version}, this client "
                    f"{plan.code_version}: install the same code on both")
            write_case(out, plan, case, outcome)
            rec = read_case(out / CASES_DIR / case.id)
            assert rec is not None
            done[case.id] = rec
            result.ran += 1
            bad += rec.passed is not True
            if progress is not None:
                progress(rec, len(done), bad, len(plan.cases))
        cancel = False
    finally:
        if eng is not None:
            eng.close(cancel=cancel)
        result.run_s = time.perf_counter() - t1
    result.records = [done[c.id] for c in plan.cases]
    result.files = write_results(result)
    return result


def _remove_stale(plan: SweepPlan, out: Path) -> None:
    """Case folders of an earlier sweep into the same folder that this plan has not."""
    ids = {c.id for c in plan.cases}
    folder = out / CASES_DIR
    if not folder.is_dir():
        return
    for d in folder.iterdir():
        if d.is_dir() and d.name not in ids and (d.name.startswith(".") or
                                                 (d / CASE_JSON).exists()):
            shutil.rmtree(d)


def write_results(result: SweepResult) -> list[Path]:
    """results.csv, results.parquet (when pyarrow is importable) and report.html."""
    from hil_tests.report import write_report

    out = result.out
    rows = [case_row(r, result.plan.keys) for r in result.records]
    files = [out / RESULTS_CSV]
    _write_text(out / RESULTS_CSV, results_csv(rows))
    if write_parquet(out / RESULTS_PARQUET, rows):
        files.append(out / RESULTS_PARQUET)
    files += write_report(out, plan_json(result.plan, out), result.records)
    return files


def load_sweep(folder: str | Path) -> tuple[dict[str, Any], list[CaseRecord]]:
    """A sweep's output folder read back: sweep.json and its finished cases, in order."""
    folder = Path(folder)
    if not os.path.lexists(folder / SWEEP_JSON):
        raise ParameterError(f"{folder}: no {SWEEP_JSON}; not a sweep's output folder")
    data = read_regular_file(folder / SWEEP_JSON)  # a FIFO there never blocks
    try:
        meta = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise ParameterError(f"{folder / SWEEP_JSON}: not valid JSON: {exc}") from None
    cases = meta.get("cases", []) if isinstance(meta, dict) else None
    if not (isinstance(cases, list) and all(
            isinstance(c, dict) and isinstance(c.get("id"), str)
            and isinstance(c.get("hash"), str) for c in cases)):
        raise ParameterError(f"{folder / SWEEP_JSON}: not a sweep's {SWEEP_JSON} (its cases "
                             "are not a list of id and hash)")
    records = []
    for c in cases:
        rec = read_case(folder / CASES_DIR / c["id"])
        if rec is not None and rec.hash == c["hash"]:
            records.append(rec)
    return meta, records
