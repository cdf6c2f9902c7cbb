"""Tests of the bus package."""
