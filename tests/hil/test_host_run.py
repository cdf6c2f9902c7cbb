"""The host over a link's own figures (hil_tests/host_run.py)."""

from __future__ import annotations

import pytest

from hil_tests.host_run import fault_missed_periods


def _rows(periods: list[int]) -> list[tuple[int, None, None, None, bool]]:
    return [(k, None, None, None, False) for k in periods]


def test_a_host_miss_counts_the_periods_the_loop_skipped_inside_it() -> None:
    skip = set(range(10, 20))
    ran = [k for k in range(40) if not 13 <= k < 16]  # a stall: periods 13-15 skipped late
    assert fault_missed_periods(_rows(ran), skip) == 10
    assert fault_missed_periods(_rows(list(range(15))), skip) == 5  # the run ended inside
    assert fault_missed_periods([], skip) == 0


def test_the_warm_up_runs_the_word_image_periods_again_just_before_the_loop(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The trial controller's word-image path runs in the warm-up and again in the function
    it returns (called just before the loop), on its own throwaway endpoints: the link's
    endpoint sends and receives nothing."""
    from types import SimpleNamespace

    from bus.cobs_framing import CobsFraming
    from bus.endpoint import Endpoint
    from hil_tests import host_run
    from hil_tests.pytest_plugin import SCENARIOS
    from hil_tests.scenario import load_scenario
    from hil_tests.spec import build_host, spec_from_scenario, stand_angles_rad

    spec = spec_from_scenario(load_scenario(SCENARIOS / "paper_single_support.toml"))
    context, _host = build_host(spec)
    periods: list[int] = []
    made = host_run.make_controller

    def counting(factory: object, ctx: object) -> object:
        trial = made(factory, ctx)  # type: ignore[arg-type]
        step_image = trial.step_image  # type: ignore[attr-defined]

        def counted(image: object, k: int, *rest: object) -> object:
            periods.append(k)
            return step_image(image, k, *rest)

        trial.step_image = counted  # type: ignore[attr-defined]
        return trial

    monkeypatch.setattr(host_run, "make_controller", counting)
    endpoint = Endpoint(CobsFraming(), "host")
    link = SimpleNamespace(endpoint=endpoint)
    angles0 = stand_angles_rad(context.trajectory, context.estimated)
    rewarm = host_run._warm_up(spec, context, angles0, link)  # type: ignore[arg-type]
    assert periods == [4, 5, 6]
    rewarm()
    rewarm()
    assert periods == list(range(4, 7 + 2 * host_run.REWARM_PERIODS))
    assert endpoint.stats.frames_sent == 0 and endpoint.stats.frames_received == 0
