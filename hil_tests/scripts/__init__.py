"""Example HIL scenario scripts (they run in the test suite)."""
