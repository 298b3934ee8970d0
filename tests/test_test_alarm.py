"""`nocturne test-alarm` over a real Mosquitto broker and the reference firmware on a real pty pair."""

import json
import time

import pytest

from appliance import cli
from firmware_bridge.ptyrelay import PtyRelay
from firmware_bridge.unitproc import UnitProcess
from tests.helpers import wait_for
from tools.mosquitto import Subscriber, free_port

pytestmark = pytest.mark.timeout(60)


def write_config(path, state_dir, mqtt_port=None, bedside_port=None, http=False):
    lines = ["[general]", f'state_dir = "{state_dir}"', "[http]", f"enabled = {str(http).lower()}"]
    if mqtt_port:
        lines += ["[mqtt]", "enabled = true", 'host = "127.0.0.1"', f"port = {mqtt_port}",
                  'topic_prefix = "nocturne/test-room"', "reconnect_min_s = 0.1", "reconnect_max_s = 0.5"]
    if bedside_port:
        lines += ["[bedside]", "enabled = true", f'port = "{bedside_port}"']
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def unit(tmp_path):
    relay = PtyRelay(str(tmp_path / "nocturne-bedside"), seed=3).start()
    proc = UnitProcess(relay.unit_path)
    assert proc.wait_for("READY", 10)
    yield relay, proc
    proc.stop()
    relay.stop()


def run_json(capsys, *argv):
    rc = cli.main(["test-alarm", *argv, "--json"])
    out = json.loads(capsys.readouterr().out)
    return rc, {r["output"]: r for r in out["results"]}, out


def test_confirms_over_a_real_broker_and_a_pty_unit(tmp_path, broker, unit, capsys):
    relay, proc = unit
    state = tmp_path / "state"
    state.mkdir()
    cfg = write_config(tmp_path / "c.toml", state, broker.port, relay.link_path)
    sub = Subscriber(broker, ["nocturne/test-room/event"], client_id="watcher")
    time.sleep(0.3)  # the subscription is in place before the event
    mark = proc.mark()
    try:
        rc, res, out = run_json(capsys, "--config", str(cfg), "--timeout", "8")
        assert rc == 0, out
        assert out["via"] == "own connections"
        assert {n: r["status"] for n, r in res.items()} == {
            "console": "CONFIRMED", "eventlog": "CONFIRMED", "mqtt": "CONFIRMED", "bedside": "CONFIRMED"}
        assert "PUBACK" in res["mqtt"]["detail"] and "acknowledged TEST" in res["bedside"]["detail"]
        # The unit really sounded: the TEST is played with the alarm pattern.
        assert proc.wait_for("STATE", 3, since=mark, pattern="alarm")
        msgs = sub.wait_for(lambda m: any(t.endswith("/event") for t, _, _ in m), timeout=5)
        ev = json.loads(next(p for t, _, p in msgs if t.endswith("/event")))
        assert ev["event"] == "test" and ev["kind"] == "test" and ev["test"] is True
        logged = [json.loads(x) for x in (state / "events.jsonl").read_text().splitlines()]
        assert logged[-1]["event"] == "test" and logged[-1]["test"] is True and logged[-1]["seq"] == ev["seq"]
        # The daemon's sequence file advanced: seq stays monotonic for consumers that de-duplicate by it.
        assert json.loads((state / "seq.json").read_text())["seq"] == ev["seq"]
    finally:
        sub.close()


def test_broker_down_fails_clearly_and_bedside_still_confirms(tmp_path, unit, capsys):
    relay, _ = unit
    cfg = write_config(tmp_path / "c.toml", tmp_path / "state", free_port(), relay.link_path)
    t0 = time.monotonic()
    rc, res, _ = run_json(capsys, "--config", str(cfg), "--timeout", "2")
    assert rc == 1
    assert res["mqtt"]["status"] == "NOT CONFIRMED"
    assert "no PUBACK" in res["mqtt"]["detail"] and "refused" in res["mqtt"]["detail"].lower()
    assert res["bedside"]["status"] == "CONFIRMED"
    assert time.monotonic() - t0 < 8


def test_unit_absent_fails_clearly(tmp_path, broker, capsys):
    missing = tmp_path / "no-such-unit"
    cfg = write_config(tmp_path / "c.toml", tmp_path / "state", broker.port, missing)
    rc, res, _ = run_json(capsys, "--config", str(cfg), "--timeout", "2")
    assert rc == 1
    assert res["bedside"]["status"] == "NOT CONFIRMED" and "does not exist" in res["bedside"]["detail"]
    assert res["mqtt"]["status"] == "CONFIRMED"


def test_port_held_by_another_process_points_at_the_daemon(tmp_path, unit, capsys):
    from firmware_bridge.link import HostLink

    relay, _ = unit
    holder = HostLink(relay.link_path)  # plays the running daemon: holds the port exclusively
    holder.start()
    try:
        assert wait_for(lambda: holder.status().up, 5)
        cfg = write_config(tmp_path / "c.toml", tmp_path / "state", None, relay.link_path)
        rc, res, _ = run_json(capsys, "--config", str(cfg), "--timeout", "1.5")
    finally:
        holder.stop()
    assert rc == 1
    assert res["bedside"]["status"] == "NOT CONFIRMED"
    assert "busy" in res["bedside"]["detail"] and "daemon" in res["bedside"]["detail"]
    assert res["mqtt"]["status"] == "SKIPPED"


def test_unit_that_never_answers_is_not_confirmed(tmp_path, capsys):
    relay = PtyRelay(str(tmp_path / "silent"), seed=1).start()  # a port with no firmware behind it
    try:
        cfg = write_config(tmp_path / "c.toml", tmp_path / "state", None, relay.link_path)
        rc, res, _ = run_json(capsys, "--config", str(cfg), "--timeout", "1")
    finally:
        relay.stop()
    assert rc == 1
    assert res["bedside"]["status"] == "NOT CONFIRMED" and "no handshake" in res["bedside"]["detail"]


def test_running_daemon_is_asked_over_mqtt(tmp_path, broker, unit, capsys):
    from appliance import config
    from appliance.capture import sim_source
    from appliance.daemon import Pipeline

    relay, proc = unit
    state = tmp_path / "state"
    cfg = write_config(tmp_path / "c.toml", state, broker.port, relay.link_path)
    s = config.load(cfg)
    p = Pipeline(s, source=sim_source(s, scenario="quiet", seed=0), speed=1.0)
    p.start()
    try:
        assert wait_for(lambda: (state / "status.json").exists() and
                     all(h["ok"] for h in json.loads((state / "status.json").read_text())["outputs"]), 15)
        mark = proc.mark()
        rc, res, out = run_json(capsys, "--config", str(cfg), "--timeout", "8")
        assert out["via"] == "daemon", out
        assert rc == 0, out
        assert {n: r["status"] for n, r in res.items()} == {
            "mqtt": "CONFIRMED", "bedside": "CONFIRMED", "eventlog": "CONFIRMED"}
        assert proc.wait_for("STATE", 3, since=mark, pattern="alarm")  # the daemon's TEST reached the unit
        assert "unit sounding" in res["bedside"]["detail"]
        logged = [json.loads(x) for x in (state / "events.jsonl").read_text().splitlines()]
        assert any(e["event"] == "test" and e.get("source") == "mqtt" for e in logged)
    finally:
        p.stop()


def test_running_daemon_without_mqtt_cannot_be_asked(tmp_path, capsys):
    state = tmp_path / "state"
    state.mkdir()
    from appliance.outputs.base import wall_clock_iso
    (state / "status.json").write_text(json.dumps({"updated": wall_clock_iso(), "pid": 4242, "seq": 3}))
    cfg = write_config(tmp_path / "c.toml", state, None, tmp_path / "unit")
    rc, res, _ = run_json(capsys, "--config", str(cfg), "--timeout", "1")
    assert rc == 1
    assert res["bedside"]["status"] == "NOT CONFIRMED"
    assert "systemctl stop nocturne" in res["bedside"]["detail"] and "4242" in res["bedside"]["detail"]


def test_bad_timeout_is_a_usage_error(tmp_path, capsys):
    cfg = write_config(tmp_path / "c.toml", tmp_path / "state")
    assert cli.main(["test-alarm", "--config", str(cfg), "--timeout", "0"]) == 64
    assert "--timeout" in capsys.readouterr().err

