"""Examples of users' own code plugged into the testbench (docs/testbench.md)."""
