"""Reference firmware core on a simulated-clock HAL: debounce, hold, fail-safe timing, duplicates, priorities.

The pty tests run the firmware with its real CPython HAL in real time; here the same `Unit` runs on a HAL
whose clock the test advances by hand, so millisecond timing rules are checked exactly and fast (the HAL
is the firmware's hardware boundary; the alarm state machine tests inject their clock the same way).
"""

import ast
from pathlib import Path

from firmware_bridge import framing as F
from firmware_bridge import messages as M
from firmware_bridge.unit import firmware as FW

UNIT_DIR = Path(FW.__file__).parent


class SimUart:
    def __init__(self):
        self.rx = bytearray()
        self.tx = bytearray()

    def read(self):
        data, self.rx = bytes(self.rx), bytearray()
        return data or None

    def write(self, data):
        self.tx += data


class SimPin:
    def __init__(self):
        self.level = 0

    def value(self):
        return self.level


class SimBuzzer:
    def __init__(self):
        self.played = []

    def play(self, pattern_id, name, freq, steps, volume, now):
        self.played.append((now, name, freq, tuple(steps), volume))

    def tick(self, now):
        pass


class SimHal:
    def __init__(self):
        self.now = 0
        self.uart = SimUart()
        self.buzzer = SimBuzzer()
        self.pins = {"ack": SimPin(), "mute": SimPin()}
        self.leds = {}
        self.reports = []

    def ticks_ms(self):
        return self.now

    ticks_diff = staticmethod(lambda a, b: a - b)
    ticks_add = staticmethod(lambda a, d: a + d)
    random32 = staticmethod(lambda: 0xC0FFEE)

    def button(self, name):
        return self.pins[name]

    def led(self, name, state):
        self.leds[name] = state

    def report(self, device, text):
        self.reports.append((self.now, device, text))

    def idle(self, ms):
        pass


class Bench:
    """A Unit on a SimHal, with host-side helpers."""

    def __init__(self):
        self.hal = SimHal()
        self.unit = FW.Unit(self.hal)
        self.reader = F.FrameReader()
        self.received = []
        self.host_seq = 0

    def run(self, ms, step=1):
        for _ in range(0, ms, step):
            self.unit.step()
            self.hal.now += step
        for s, t, p in self.reader.feed(bytes(self.hal.uart.tx)):
            self.received.append(M.decode(s, t, p, expect_from="unit"))
        self.hal.uart.tx.clear()
        return self

    def host(self, mtype, seq=None, **fields):
        if seq is None and mtype & M.RELIABLE:
            self.host_seq += 1
            seq = self.host_seq
        self.hal.uart.rx += b"\x00" + M.encode(M.Message(mtype, seq or 0, **fields))

    def hello(self, session=77):
        self.host(M.H_HELLO, proto_min=1, proto_max=1, session=session)
        self.run(5)

    def sent(self, name):
        return [m for m in self.received if m and m.name == name]

    @property
    def pattern(self):
        return self.hal.buzzer.played[-1][1]


def test_bouncing_press_is_one_press_and_hold_is_one_hold():
    b = Bench()
    b.hello()
    pin = b.hal.pins["ack"]
    for k in range(12):                  # 12 ms of contact bounce, then a clean 150 ms press
        pin.level = k & 1
        b.run(1)
    pin.level = 1
    b.run(150)
    for k in range(12):
        pin.level = (k + 1) & 1
        b.run(1)
    pin.level = 0
    b.run(300)
    presses = {m.seq: m for m in b.sent("BUTTON")}
    assert [(m.button, m.action) for m in presses.values()] == [(M.BUTTON_ACK, M.ACTION_PRESS)]
    b.host(M.H_ACK, seq=list(presses)[0])
    # A 2.5 s hold: one HOLD at 2 s, no PRESS on release.
    pin.level = 1
    b.run(FW.HOLD_MS - FW.DEBOUNCE_MS - 10)
    assert len({m.seq for m in b.sent("BUTTON")}) == 1
    b.run(500)
    pin.level = 0
    b.run(300)
    presses = {m.seq: m for m in b.sent("BUTTON")}
    assert [m.action for m in presses.values()] == [M.ACTION_PRESS, M.ACTION_HOLD]


def test_too_short_glitch_is_not_a_press():
    b = Bench()
    b.hello()
    b.hal.pins["mute"].level = 1
    b.run(FW.DEBOUNCE_MS - 5)
    b.hal.pins["mute"].level = 0
    b.run(200)
    assert b.sent("BUTTON") == []


def test_fail_safe_fires_at_the_configured_silence_and_clears_on_contact():
    b = Bench()
    b.hello()
    b.host(M.H_CONFIG, volume=0, failsafe_ds=25)        # 2.5 s, and volume 0
    b.run(10)
    assert b.sent("ACK") and b.pattern == "off"
    b.run(2490)                                          # 2.5 s after the last host frame (at t~5 ms)
    assert b.pattern == "off"
    b.run(30)
    assert b.pattern == "monitor-lost"
    assert b.hal.buzzer.played[-1][4] == FW.MIN_ALARM_VOLUME    # never silent, whatever CONFIG says
    assert b.hal.leds["amber"] == "blink" and b.hal.leds["green"] == "off"
    b.host(M.H_HEARTBEAT)
    b.run(5)
    assert b.pattern == "off" and b.hal.leds["green"] == "on"


def test_unit_without_host_sounds_monitor_lost_after_boot_grace():
    b = Bench()
    b.run(FW.FAILSAFE_MS - 10)
    assert b.pattern == "off"
    b.run(20)
    assert b.pattern == "monitor-lost"
    # Reliable message or heartbeat before any HELLO: NOT_READY, not acted on.
    b.host(M.H_ALARM, level=2, kind=1, event_seq=5)
    b.run(5)
    naks = b.sent("NAK")
    assert naks and naks[-1].reason == M.NAK_NOT_READY and naks[-1].seq == 1
    assert b.unit.alarm is None


def test_duplicate_alarm_is_acked_but_applied_once_and_alarm_beats_fail_safe():
    b = Bench()
    b.hello()
    b.host(M.H_ALARM, seq=9, level=2, kind=1, event_seq=100)
    b.run(5)
    assert b.pattern == "alarm"
    b.hal.pins["ack"].level = 1
    b.run(100)
    b.hal.pins["ack"].level = 0
    b.run(100)
    assert b.pattern == "off"
    b.host(M.H_ALARM, seq=9, level=2, kind=1, event_seq=100)     # our ACK was lost: the host resends
    b.run(5)
    assert b.pattern == "off" and b.unit.counters["duplicates"] == 1
    assert [m.seq for m in b.sent("ACK")] == [9, 9, 9, 9]          # two copies per received frame
    # A new alarm, then silence: the alarm keeps sounding through the fail-safe (higher priority).
    b.host(M.H_ALARM, level=2, kind=1, event_seq=101)
    b.run(FW.FAILSAFE_MS + 100, step=10)
    assert b.unit.failsafe and b.pattern == "alarm"
    # A warning never downgrades a latched alarm.
    b.host(M.H_ALARM, level=1, kind=2, event_seq=102)
    b.run(5)
    assert b.unit.alarm == (2, 1, 101)


def test_config_pattern_and_clear_targets():
    b = Bench()
    b.hello()
    b.host(M.H_CONFIG, volume=55, failsafe_ds=40, pattern_id=FW.PATTERN_FAULT, freq_hz=900,
           pattern_steps=((300, 700),))
    b.host(M.H_FAULT, kind=1, event_seq=7)
    b.run(5)
    assert b.hal.buzzer.played[-1][1:] == ("fault", 900, ((300, 700),), 55)
    b.host(M.H_ALARM, level=1, kind=2, event_seq=8)
    b.run(5)
    assert b.pattern == "fault"                                     # fault outranks a warning
    b.host(M.H_CLEAR, target=M.TARGET_FAULT, reason=1, event_seq=9)
    b.run(5)
    assert b.pattern == "warning" and b.hal.leds["red"] == "blink"
    b.host(M.H_CLEAR, target=M.TARGET_ALARM, reason=1, event_seq=10)
    b.run(5)
    assert b.pattern == "off"
    st = b.sent("STATUS")[-1]
    assert (st.pattern, st.volume, st.event_seq) == (0, 55, 0)


def test_button_waits_for_a_host_and_is_retransmitted_until_acked():
    b = Bench()
    b.hal.pins["ack"].level = 1
    b.run(100)
    b.hal.pins["ack"].level = 0
    b.run(100)
    assert b.sent("BUTTON") == []                # no HELLO yet: the press is queued
    b.hello()
    b.run(1000)
    sends = b.sent("BUTTON")
    # Tries at 0, 100, 300, 700 ms (RTO doubling), two copies each.
    assert len(sends) == 8 and len({m.seq for m in sends}) == 1
    b.host(M.H_ACK, seq=sends[0].seq)
    b.run(3000)
    assert len(b.sent("BUTTON")) == 8           # acknowledged: no further tries
    assert b.unit.pending == []


def test_firmware_core_uses_only_micropython_features():
    """No f-strings, no CPython-only imports, no dataclasses/typing/walrus in the firmware's core files."""
    allowed = {"struct", "ustruct", "machine", "os", "time"}
    for name in ("proto.py", "firmware.py", "hal.py", "hal_machine.py"):
        tree = ast.parse((UNIT_DIR / name).read_text())
        for node in ast.walk(tree):
            assert not isinstance(node, (ast.JoinedStr, ast.NamedExpr, ast.AsyncFunctionDef, ast.Match)), \
                (name, node.lineno)
            if isinstance(node, ast.Import):
                assert {a.name for a in node.names} <= allowed, (name, node.lineno)
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                assert node.module in allowed, (name, node.module)


def test_press_during_fail_safe_is_delivered_when_the_host_returns():
    b = Bench()
    b.hello()
    b.host(M.H_ALARM, level=2, kind=1, event_seq=300)
    b.run(5)
    b.run(FW.FAILSAFE_MS + 50, step=10)
    assert b.unit.failsafe and b.pattern == "alarm"
    b.received.clear()
    b.hal.pins["ack"].level = 1
    b.run(100)
    b.hal.pins["ack"].level = 0
    b.run(500)
    assert b.pattern == "monitor-lost"          # the alarm is acknowledged locally; the fail-safe remains
    assert b.sent("BUTTON") == []                # the host is gone: the press waits
    b.host(M.H_HEARTBEAT)
    b.run(20)
    presses = b.sent("BUTTON")
    assert presses and presses[0].event_seq == 300 and b.pattern == "off"
