"""Test-wide settings: hypothesis runs derandomized (same examples every run)."""

from hypothesis import HealthCheck, settings

settings.register_profile(
    "lucy", derandomize=True, deadline=None, max_examples=100,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("lucy")
