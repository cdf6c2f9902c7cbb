"""Design tools (run as scripts: ./dev python scripts/NAME.py)."""
