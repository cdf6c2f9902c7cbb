"""Repository-wide pytest set-up: the HIL fixtures (``bench``) for scenario scripts, and
pytest's own ``pytester`` (tests of the plugin)."""

pytest_plugins = ["hil_tests.pytest_plugin", "pytester"]
