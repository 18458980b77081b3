"""Helpers the tests of several subpackages share (``test/`` is on the path: its conftest)."""
