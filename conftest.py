"""Repository-wide pytest set-up: the HIL fixtures (``bench``) for scenario scripts."""

pytest_plugins = ["hil_tests.pytest_plugin"]
