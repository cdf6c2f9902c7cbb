"""Options and fixtures of the conformance suite.

``--link URL`` (repeatable, default ``emu://``) chooses the links under test;
``--robot auto|emulated|external`` who answers behind them (see harness.py).
Hypothesis runs derandomized with the same settings as ``tests/``.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, settings

from bus.endpoint import Framing
from bus.link import no_leaks
from hil_tests.conformance.harness import ROBOT_MODES, Robot, framing_for_url, make_robot

settings.register_profile(
    "lucy", derandomize=True, deadline=None, max_examples=100,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("lucy")

DEFAULT_LINKS = ["emu://"]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("lucy-hil conformance")
    group.addoption("--link", action="append", dest="link_urls", metavar="URL",
                    help="link URL to test (repeatable; default emu://)")
    group.addoption("--robot", dest="robot_mode", choices=ROBOT_MODES, default="auto",
                    help="auto: emulate the robot for emu://, serial://pty and "
                         "can://virtual/*, else talk to what answers; emulated; external")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "link_url" in metafunc.fixturenames:
        urls = metafunc.config.getoption("link_urls", default=None) or DEFAULT_LINKS
        metafunc.parametrize("link_url", urls, scope="module")


@pytest.fixture(scope="module")
def framing(link_url: str) -> Framing:
    """The framing a URL selects (nothing is opened)."""
    return framing_for_url(link_url)


@pytest.fixture
def robot_mode(request: pytest.FixtureRequest) -> str:
    return str(request.config.getoption("robot_mode", default="auto") or "auto")


@pytest.fixture
def robot(link_url: str, robot_mode: str) -> Iterator[Robot]:
    r = make_robot(link_url, robot_mode)
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def inside(robot: Robot) -> Robot:
    """A robot the suite can look inside (skip for external robots)."""
    if not robot.inside:
        pytest.skip(f"{robot.link.url}: needs an emulated robot (the robot is external)")
    return robot


@pytest.fixture(autouse=True)
def _no_leaks() -> Iterator[None]:
    """Fail a test that leaves a link open or a thread running."""
    with no_leaks():
        yield
