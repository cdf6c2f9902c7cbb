"""Repository-wide pytest set-up.

The HIL fixtures (``bench``) and scenario collection come from the ``lucy_hil`` plugin,
registered by lucy-hil's ``pytest11`` entry point (hil_tests/pytest_plugin.py); pytest's
own ``pytester`` is for the tests of that plugin.
"""

pytest_plugins = ["pytester"]
