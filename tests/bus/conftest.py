"""Fixtures of the bus tests: a leak check on links and threads, CAN channels."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest

from bus.link import no_leaks


@pytest.fixture(autouse=True)
def _no_leaks() -> Iterator[None]:
    """Fail a test that leaves a link open or a thread running."""
    with no_leaks():
        yield


def _vcan0_reason() -> str | None:
    """Why SocketCAN vcan0 cannot be used here (None when it can)."""
    if not os.path.exists("/sys/class/net/vcan0"):
        return ("no SocketCAN interface vcan0 (create one: modprobe vcan; ip link add dev "
                "vcan0 type vcan; ip link set vcan0 mtu 72 up)")
    try:
        with open("/sys/class/net/vcan0/operstate") as f:
            state = f.read().strip()
    except OSError as exc:
        return f"vcan0 unreadable: {exc}"
    if state not in ("up", "unknown"):
        return f"vcan0 is {state}, not up"
    return None


VCAN0_SKIP = _vcan0_reason()


@pytest.fixture(params=["virtual", "socketcan"])
def can_channel(request: pytest.FixtureRequest) -> str:
    """``INTERFACE/CHANNEL`` for CAN tests: python-can's virtual bus (a fresh
    channel per test), and SocketCAN vcan0 when this machine has it."""
    if request.param == "socketcan":
        if VCAN0_SKIP:
            pytest.skip(VCAN0_SKIP)
        return "socketcan/vcan0"
    return f"virtual/test-{uuid.uuid4().hex[:8]}"
