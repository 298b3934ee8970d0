"""Bedside unit reference firmware (MicroPython-compatible core; CPython HAL for tests on a pty)."""
