"""Shared fixtures of the test suite (the reference loop beside it is on pytest's pythonpath)."""
