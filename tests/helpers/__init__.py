"""Shared test helpers: hand-built or simulated scenes and independent reference implementations
(fixtures built from them live in ``tests/conftest.py``)."""
