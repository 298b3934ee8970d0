"""Power cuts at every point of the durable-record path: the state a power cut leaves (only fsync'd data, a
name only after its directory's fsync) is rebuilt after each file operation and the daemon's own recovery
runs on it (tests/crashsim.py). SIGKILL tests cannot show this: the page cache survives them."""

import logging

import pytest

from tests import crashsim


@pytest.fixture(autouse=True)
def _quiet():
    logging.disable(logging.ERROR)   # each torn image logs its findings; thousands of them
    yield
    logging.disable(logging.NOTSET)


def test_recovery_holds_at_every_power_cut_point(tmp_path):
    fs = crashsim.run_workload(tmp_path / "run", 30)
    failed, n = crashsim.sweep(fs, tmp_path / "img")
    assert n > 500
    assert failed == {}, {k: v for k, v in list(failed.items())[:5]}


# Each fsync the durable path relies on, removed: the sweep must notice (else it could not fail).
@pytest.mark.parametrize("what, drop", [
    ("outbox entry fsync", lambda op, p: op == "fsync" and "mqtt-outbox" in p),
    ("outbox directory fsync", lambda op, p: op == "fsync_dir" and p.endswith("mqtt-outbox")),
    ("event log fsync", lambda op, p: op == "fsync" and p.endswith("events.jsonl")),
    ("latch fsync", lambda op, p: op == "fsync" and "alarm-latch" in p),
    ("state directory fsync", lambda op, p: op == "fsync_dir" and p.endswith("state")),
])
def test_the_sweep_notices_any_missing_fsync(tmp_path, what, drop):
    fs = crashsim.run_workload(tmp_path / "run", 10, drop=drop)
    failed, _ = crashsim.sweep(fs, tmp_path / "img")
    assert failed, f"removing the {what} went unnoticed"
