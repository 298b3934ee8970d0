"""The health faults end to end: disk really full, frame-rate collapse, CPU overload clearing, camera moved and
bed empty end to end, and `nocturne status` (file, HTTP fallback, daemon gone) against a real `nocturne run`."""

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import ClassVar

import pytest

from appliance import config
from appliance.capture import SimulationSource
from appliance.daemon import Pipeline
from tests.helpers import wait_for
from tests.helpers.pipeline import (
    BedScene,
    FaultySource,
    ListOutput,
    MotionAnalyzer,
    settings_for,
    write_config,
)

ROOT = Path(__file__).resolve().parents[1]
DISK_MB = 8



def _new(out, start, event, kind):
    """The first event after index `start` of `out` matching (event, kind), or None."""
    with out.lock:
        return next((e for e in out.events[start:] if e["event"] == event and e["kind"] == kind), None)


def _wait_new(out, start, event, kind, timeout):
    return wait_for(lambda: _new(out, start, event, kind), timeout)


# ------------------------------------------------------------------------------------------- disk full


@pytest.fixture
def small_disk(tmp_path):
    """A real filesystem of DISK_MB megabytes (tmpfs) for the state directory: 'full' then means ENOSPC."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("a small dedicated filesystem needs mount (root): `mount -t tmpfs -o size=8m`")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m,mode=0755", "tmpfs", str(mnt)],
                       check=False, capture_output=True, text=True, timeout=10)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], check=False, capture_output=True, timeout=10).returncode:
            subprocess.run(["umount", "-l", str(mnt)], check=False, capture_output=True, timeout=10)


class Ballast:
    """A file that takes the free space of its filesystem (written, not sparse: tmpfs allocates the pages)."""

    def __init__(self, directory):
        self.path = Path(directory) / "ballast.bin"

    def fill(self, leave_bytes=0):
        """Grow until only `leave_bytes` are free (0: until the filesystem refuses with ENOSPC)."""
        chunk = b"\xa5" * 65536
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            while True:
                room = shutil.disk_usage(self.path.parent).free - leave_bytes
                if leave_bytes and room <= 0:
                    return
                try:
                    os.write(fd, chunk[:max(1, min(len(chunk), room))] if leave_bytes else chunk)
                except OSError as exc:
                    if exc.errno != errno.ENOSPC:
                        raise
                    return
        finally:
            os.close(fd)

    def free(self):
        self.path.unlink(missing_ok=True)


class _LatchingAnalyzer(MotionAnalyzer):
    """The stand-in with the real Analyzer's `latched()`, so the daemon persists a standing alarm."""

    def latched(self):
        st = self.st
        if st.alarm_kind is None:
            return None
        return {"kind": st.alarm_kind, "confidence": st.alarm_confidence, "since": st.alarm_since}


def _disk_pipeline(tmp_path, small_disk, speed=4.0):
    """The daemon's own output set (event log in the state dir) plus a list output, state dir on the small disk."""
    s = settings_for(tmp_path, general={"state_dir": str(small_disk / "state"), "min_free_mb": 1.0})
    scene = BedScene(seizure=None)
    src = FaultySource(scene, fps=10.0, speed=speed)
    out = ListOutput()
    p = Pipeline(s, source=src, analyzer_factory=_LatchingAnalyzer, console=out, speed=speed)
    return p, scene, out


def test_free_space_below_min_free_mb_raises_disk_full_and_it_clears_when_space_returns(tmp_path, small_disk):
    p, _scene, out = _disk_pipeline(tmp_path, small_disk)
    ballast = Ballast(small_disk)
    p.start()
    try:
        time.sleep(1.0)
        assert out.events == [], out.events
        n = len(out.events)
        ballast.fill(leave_bytes=500_000)     # 0.5 MB free: below min_free_mb = 1 MB, writes still succeed
        t0 = time.monotonic()
        ev = _wait_new(out, n, "fault", "disk-full", 3.0)   # the disk is checked every 2 s
        assert ev is not None and ev["state"] == "FAULT", (out.events, shutil.disk_usage(small_disk))
        assert time.monotonic() - t0 <= 3.0
        assert "MB free" in p.health.faults.active["disk-full"]
        ballast.free()
        t1 = time.monotonic()
        ev = _wait_new(out, n, "fault_clear", "disk-full", 3.0)
        assert ev is not None and ev["state"] == "OK", out.events
        assert time.monotonic() - t1 <= 3.0
        assert not any(e["event"] == "fault" and e["kind"] != "disk-full" for e in out.events), out.events
    finally:
        p.stop()
        ballast.free()


def test_really_full_disk_keeps_alarms_going_out_and_everything_recovers_by_itself(tmp_path, small_disk):
    """ENOSPC everywhere in the state dir (clips, event log, seq, latch, status): the alarm still reaches the
    outputs; once space returns the event log catches up, the standing alarm is persisted and disk-full clears.
    Every recovery check is collected so one run reports every one that fails."""
    p, scene, out = _disk_pipeline(tmp_path, small_disk)
    state = small_disk / "state"
    ballast = Ballast(small_disk)
    p.start()
    problems = []
    try:
        time.sleep(1.0)
        ballast.fill()                                   # to the last byte
        assert _wait_new(out, 0, "fault", "disk-full", 3.0), (out.events, shutil.disk_usage(small_disk))
        scene.seizure = (0.0, 1e9)                       # the child starts convulsing while the disk is full
        ballast.fill()                                   # whatever the daemon freed meanwhile
        alarm = _wait_new(out, 0, "alarm", "tonic-clonic", 6.0)
        assert alarm is not None, out.events           # the alarm reached the outputs regardless
        assert alarm["state"] == "ALARM" and alarm["wall"].endswith("Z")
        seqs = [e["seq"] for e in out.events]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        ballast.fill()
        time.sleep(0.5)
        assert p.clip_writer.errors >= 1 and p.clip_writer.disk_full, "the clip write did not hit ENOSPC"
        assert shutil.disk_usage(small_disk).free < 64 * 1024, shutil.disk_usage(small_disk)

        n = len(out.events)
        ballast.free()
        t_free = time.monotonic()

        def logged_all():
            from appliance.outputs.eventlog import read_events
            got = {e["seq"] for e in read_events(state / "events.jsonl")}
            with out.lock:
                want = {e["seq"] for e in out.events}
            return want <= got
        if not wait_for(logged_all, 5.0, step=0.2):
            problems.append("event log did not catch up with the events published while the disk was full")
        ev = _wait_new(out, n, "fault_clear", "disk-full", 4.0)
        if ev is None:
            problems.append(f"disk-full not cleared within 4 s of freeing the disk ({shutil.disk_usage(small_disk)}"
                            f" free; clip_writer.disk_full={p.clip_writer.disk_full}); active faults "
                            f"{sorted(p.active_faults)}")
        else:
            print(f"disk-full cleared {time.monotonic() - t_free:.1f} s after space returned")

        def latched():
            try:
                return json.loads((state / "alarm-latch.json").read_text()).get("kind")
            except (OSError, ValueError):
                return None
        if wait_for(latched, 2.0) != "tonic-clonic":
            problems.append("the standing alarm was not persisted to alarm-latch.json once space returned "
                            "(a restart now would forget an unacknowledged alarm)")

        def status_fresh():
            try:
                st = json.loads((state / "status.json").read_text())
            except (OSError, ValueError):
                return False
            return st["seq"] >= max(e["seq"] for e in out.events) and st["state"] == p.state
        if not wait_for(status_fresh, 3.0, step=0.2):
            problems.append("status.json was not rewritten after space returned")
        if json.loads((state / "seq.json").read_text())["seq"] < max(e["seq"] for e in out.events):
            problems.append("seq.json is behind the published sequence numbers after space returned")
    finally:
        p.stop()
        ballast.free()
    assert not problems, "\n".join(problems)


def test_sequence_numbers_stay_monotonic_across_a_restart_while_the_disk_is_full(tmp_path, small_disk):
    """seq.json cannot be rewritten on a full disk; a daemon restarted then (watchdog, crash) must still not
    reuse numbers consumers have already seen (the contract: monotonic across restarts)."""
    seen = []
    ballast = Ballast(small_disk)
    try:
        for run in range(2):
            p, _scene, out = _disk_pipeline(tmp_path, small_disk)
            p.start()
            try:
                if run == 0:
                    p.command({"cmd": "test", "source": "cli"})
                    assert _wait_new(out, 0, "test", "test", 3.0)
                    ballast.fill()
                    assert _wait_new(out, 0, "fault", "disk-full", 3.0)
                n = len(out.events)
                p.command({"cmd": "test", "source": "cli"})
                assert _wait_new(out, n, "test", "test", 3.0)
            finally:
                p.stop()
            seen += [e["seq"] for e in out.events]
    finally:
        ballast.free()
    assert seen == sorted(set(seen)), f"sequence numbers reused after the restart: {seen}"


# ---------------------------------------------------------------------------------- frame-rate collapse


class SlowSource(FaultySource):
    """A camera whose frame rate collapses while `delay_s` > 0 (long exposures in the dark, a saturated USB
    bus): each read waits first. Frames stay valid and distinct, so only the rate is wrong."""

    delay_s = 0.0

    def read(self, timeout=1.0):
        if self.delay_s:
            time.sleep(self.delay_s)
        return super().read(timeout)


def test_frame_rate_collapse_raises_fps_collapse_and_it_clears_when_the_rate_returns(tmp_path):
    s = settings_for(tmp_path, camera={"stall_timeout_s": 1.5, "frozen_after_s": 1.5, "fps_collapse_ratio": 0.4})
    src = SlowSource(BedScene(seizure=None), fps=10.0)
    out = ListOutput()
    p = Pipeline(s, source=src, analyzer_factory=MotionAnalyzer, outputs=[out])
    p.start()
    try:
        time.sleep(1.0)
        src.delay_s = 0.4                    # 2.5 frames/s of an expected 10: a quarter, below 0.4 x 10
        t0 = time.monotonic()
        # The rate is measured over 5 s (and only once the camera has been open that long): a quarter of the
        # rate pulls the 5 s average below 40 % after 4 s.
        ev = _wait_new(out, 0, "fault", "fps-collapse", 6.0)
        took = time.monotonic() - t0
        assert ev is not None, (out.events, p.snapshot()["source"])
        assert 2.0 <= took <= 6.0 and ev["state"] == "FAULT", took
        assert p.snapshot()["source"]["frame_rate_hz"] < 4.0
        src.delay_s = 0.0
        t1 = time.monotonic()
        ev = _wait_new(out, 0, "fault_clear", "fps-collapse", 4.0)
        assert ev is not None and ev["state"] == "OK", (out.events, p.snapshot()["source"])
        print(f"fps-collapse raised after {took:.1f} s, cleared after {time.monotonic() - t1:.1f} s")
        kinds = {e["kind"] for e in out.events}
        assert kinds == {"fps-collapse"}, out.events   # a slow camera is neither lost nor frozen
    finally:
        p.stop()


# ---------------------------------------------------------------------------------------- CPU overload


class _ThrottledAnalyzer(MotionAnalyzer):
    """The stand-in analyzer taking `delay_s` per frame (a CPU shared with something heavier)."""

    instances: ClassVar[list] = []
    delay_s = 0.0

    def __init__(self, settings, intrinsics):
        super().__init__(settings, intrinsics)
        type(self).instances.append(self)

    def process(self, t, depth, motion=None):
        if self.delay_s:
            time.sleep(self.delay_s)
        return super().process(t, depth, motion)


def _overload_pipeline(tmp_path, delay_s, **general):
    s = settings_for(tmp_path, general=general, depth={"keyframe_fps": 10.0})
    src = FaultySource(BedScene(seizure=None), fps=10.0)
    out = ListOutput()
    slow = type("Slow", (_ThrottledAnalyzer,), {"delay_s": delay_s, "instances": []})
    p = Pipeline(s, source=src, analyzer_factory=slow, outputs=[out])
    p.health.overload_warmup_s = 1.0
    return p, slow, out


def test_cpu_overload_raised_from_queue_drops_and_cleared_when_analysis_keeps_up(tmp_path):
    p, slow, out = _overload_pipeline(tmp_path, delay_s=0.5)    # 2 of 10 frames/s analysed
    p.start()
    try:
        ev = _wait_new(out, 0, "fault", "cpu-overload", 6.0)
        assert ev is not None, p.snapshot()["queues"]
        assert ev["state"] == "FAULT" and "dropped" in p.health.faults.active["cpu-overload"]
        slow.instances[0].delay_s = 0.0
        t1 = time.monotonic()
        ev = _wait_new(out, 0, "fault_clear", "cpu-overload", 12.0)    # drops are counted over 10 s
        assert ev is not None, p.snapshot()["queues"]
        print(f"cpu-overload cleared {time.monotonic() - t1:.1f} s after analysis kept up again")
        drops = p.frame_q.drops.total + p.core_q.drops.total
        time.sleep(1.0)
        assert p.frame_q.drops.total + p.core_q.drops.total == drops   # no drops once it keeps up
    finally:
        p.stop()


def test_cpu_overload_threshold_is_the_share_of_captured_frames_lost(tmp_path):
    """`general.overload_drop_ratio` is documented as the share of frames dropped between stages: with 0.5,
    losing 60 % of the camera's frames must raise cpu-overload."""
    p, _slow, out = _overload_pipeline(tmp_path, delay_s=0.25, overload_drop_ratio=0.5)  # <= 4 of 10 analysed
    p.start()
    try:
        time.sleep(2.0)
        c0, a0, t0 = p.frame_q.puts.total, p.stages["analysis"].rate.total, time.monotonic()
        ev = _wait_new(out, 0, "fault", "cpu-overload", 6.0)
        time.sleep(max(0.0, t0 + 4.0 - time.monotonic()))    # the share over 4 s at least (40 frames)
        captured = p.frame_q.puts.total - c0
        lost = 1.0 - (p.stages["analysis"].rate.total - a0) / max(1, captured)
        assert lost > 0.55, f"precondition: only {lost:.0%} of {captured} frames lost"
        assert ev is not None, (f"{lost:.0%} of the captured frames were lost but cpu-overload (threshold 50 %) "
                                f"was not raised; queues {p.snapshot()['queues']}")
    finally:
        p.stop()


# ----------------------------------------------------------------- camera moved, bed empty: real Analyzer


def _sim_run(tmp_path, scenario, seed, duration_s, **tables):
    """The real daemon (real Analyzer) on the simulated bedroom as fast as the CPU allows; (events, script)."""
    from appliance.sim import Simulation
    data = {"general": {"state_dir": str(tmp_path / "state")}, "http": {"enabled": False},
            "camera": {"fps": 10.0}, **tables}
    s = config.from_dict(data, source="<test>")
    sim = Simulation(scenario, seed=seed, duration_s=duration_s, fps=10.0)
    speed = 50.0
    out = ListOutput()
    p = Pipeline(s, source=SimulationSource(lambda: sim, speed=speed), outputs=[out], speed=speed, lossless=True)
    p.run_until_finished(timeout_s=60.0)     # 6-12 s normally (lossless, 2 cores shared)
    assert p.finished.is_set(), "the simulated night did not end"
    return out.events, sim.script.events


def test_knocked_camera_is_a_camera_moved_fault_that_clears_after_recalibration(tmp_path):
    events, script = _sim_run(tmp_path, "camera-bump", seed=2, duration_s=28.0)
    bump = next(e for e in script if e["kind"] == "camera-bump")
    got = [(e["event"], e["kind"], e["state"]) for e in events]
    assert got == [("calibrated", "bed-plane", "OK"), ("fault", "camera-moved", "FAULT"),
                   ("calibrated", "bed-plane", "FAULT"), ("fault_clear", "camera-moved", "OK")], got
    _, fault, recal, clear = events
    assert bump["start"] <= fault["t"] <= bump["end"] + 2.5, (bump, fault["t"])
    assert recal["reason"] == "camera-moved" and clear["t"] - fault["t"] <= 5.0, (fault["t"], clear["t"])
    assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)


def test_bed_empty_longer_than_configured_is_a_fault_that_clears_on_return(tmp_path):
    after = 5.0
    events, script = _sim_run(tmp_path, "bed-exit", seed=0, duration_s=95.0,
                              detector={"bed_empty_after_s": after})
    ex = next(e for e in script if e["kind"] == "bed-exit")
    back = ex["params"]["out_of_bed"][1]
    out_of_view = ex["params"]["out_of_view"][0]
    stands_up = ex["start"] + 5.5       # sit 3 s, swing to the edge 2.5 s: then standing, no lying body
    faults = [e for e in events if e["kind"] == "bed-empty"]
    assert [(e["event"], e["state"]) for e in faults] == [("fault", "FAULT"), ("fault_clear", "OK")], events
    raised, cleared = faults
    # Empty from standing up (a standing person is no body lying on the mattress) at the earliest, from
    # leaving the view at the latest; raised `after` s later (+ 5 s for the detector's window).
    assert stands_up + after <= raised["t"] <= out_of_view + after + 5.0, (stands_up, out_of_view, raised["t"])
    assert back - 5.0 <= cleared["t"] <= back + 5.0, (back, cleared["t"])
    assert not any(e["event"] == "alarm" for e in events), events


# ------------------------------------------------------------------ `nocturne status` against `nocturne run`


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "appliance", *args], check=False, capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})


def _status_json(*args):
    r = _cli("status", *args, "--json")
    assert "Traceback" not in r.stderr, r.stderr
    return r.returncode, json.loads(r.stdout)


def test_status_reads_the_file_falls_back_to_http_and_says_why_when_the_daemon_is_gone(tmp_path):
    port = _free_port()
    token = tmp_path / "token"
    token.write_text("correct-horse-battery\n")
    cfg = write_config(tmp_path, camera={"source": "sim"},
                       http={"enabled": True, "port": port, "token_file": str(token)})
    wrong = tmp_path / "wrong-token"
    wrong.write_text("not-the-daemons-token\n")
    (tmp_path / "w").mkdir()
    (tmp_path / "off").mkdir()
    cfg_wrong = write_config(tmp_path / "w", camera={"source": "sim"},
                             http={"enabled": True, "port": port, "token_file": str(wrong)})
    cfg_off = write_config(tmp_path / "off", camera={"source": "sim"})   # [http] enabled = false
    state = tmp_path / "state"
    elsewhere = tmp_path / "elsewhere"     # a state dir the daemon does not write: the file path fails
    elsewhere.mkdir()
    url = f"http://127.0.0.1:{port}/status"
    log = open(tmp_path / "daemon.log", "w")   # noqa: SIM115 - the daemon's output for its lifetime; closed below
    proc = subprocess.Popen([sys.executable, "-m", "appliance", "run", "--config", str(cfg)], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=log, stderr=subprocess.STDOUT)
    try:
        def calibrated():
            try:
                st = json.loads((state / "status.json").read_text())
            except (OSError, ValueError):
                return None
            return st if st.get("last_event") and st["last_event"]["event"] == "calibrated" else None
        assert wait_for(calibrated, 40.0, step=0.2), (proc.poll(), (tmp_path / "daemon.log").read_text()[-2000:])

        # 1. The status file (fresh): text and JSON.
        r = _cli("status", "--config", str(cfg))
        assert r.returncode == 0, r.stdout + r.stderr
        assert "state      OK" in r.stdout and "faults     none" in r.stdout and "last alarm none" in r.stdout
        assert "capture" in r.stdout and "drops      frame queue" in r.stdout and "(live status from" not in r.stdout
        rc, js = _status_json("--config", str(cfg))
        assert rc == 0 and js["running"] and js["from"] == str(state / "status.json") and js["problems"] == []
        st = js["status"]
        assert st["pid"] == proc.pid and st["state"] == "OK" and st["faults"] == []
        assert st["stages"]["analysis"]["rate_hz"] > 0 and st["stages"]["capture"]["latency_ms"]["p50"] is not None
        assert "drops" in st["queues"]["frame"] and st["last_alarm"] is None

        # 2. No status file where it looks: the HTTP endpoint (with the token), text and JSON.
        rc, js = _status_json("--config", str(cfg), "--state-dir", str(elsewhere))
        assert rc == 0 and js["running"] and js["from"] == url, js
        assert js["status"]["pid"] == proc.pid and js["status"]["state"] == "OK"
        assert js["status"]["stages"]["analysis"]["alive"]
        assert js["problems"] == [f"no status file at {elsewhere / 'status.json'}"]
        stale = json.loads((state / "status.json").read_text())
        stale["updated"] = "2026-01-01T00:00:00.000Z"           # a daemon that stopped updating its file
        (elsewhere / "status.json").write_text(json.dumps(stale))
        r = _cli("status", "--config", str(cfg), "--state-dir", str(elsewhere))
        assert r.returncode == 0, r.stdout + r.stderr
        assert r.stdout.startswith(f"(live status from {url}: {elsewhere / 'status.json'} is ") and \
            "state      OK" in r.stdout, r.stdout

        # 3. The endpoint answers, but refuses our token: the daemon runs, its state cannot be read (4).
        r = _cli("status", "--config", str(cfg_wrong), "--state-dir", str(elsewhere))
        assert r.returncode == 4 and "UNKNOWN" in r.stdout and "HTTP 401" in r.stdout and "token" in r.stdout, \
            r.stdout + r.stderr

        # 4. SIGTERM: the daemon's last status file is seconds old, yet nothing is running (3), at once.
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        r = _cli("status", "--config", str(cfg))
        assert r.returncode == 3, r.stdout + r.stderr
        first = r.stdout.splitlines()[0]
        assert first.startswith("nocturne is NOT running") and f"pid {proc.pid}, which is no longer running" in \
            first and f"{url}: connection refused" in first, first
        assert "last known status" in first and "state      OK" in r.stdout
        rc, js = _status_json("--config", str(cfg), "--state-dir", str(elsewhere))
        assert rc == 3 and not js["running"] and js["exit_code"] == 3
        assert js["problems"][1] == f"{url}: connection refused (nothing listens there)", js["problems"]
        # 5. No file and no endpoint configured: says both.
        empty = tmp_path / "empty"
        empty.mkdir()
        r = _cli("status", "--config", str(cfg_off), "--state-dir", str(empty))
        assert r.returncode == 3 and r.stdout.strip() == (
            f"nocturne is not running: no status file at {empty / 'status.json'}; the HTTP endpoint is disabled "
            "(http.enabled = false)"), r.stdout + r.stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        log.close()
    assert "Traceback" not in (tmp_path / "daemon.log").read_text()


def test_status_on_a_full_disk_comes_from_the_http_endpoint_and_says_the_file_is_stale(tmp_path, small_disk):
    """The daemon cannot rewrite status.json on a full disk: `nocturne status` must not call it stopped."""
    port = _free_port()
    state = small_disk / "state"
    tables = {"camera": {"source": "sim"}, "general": {"state_dir": str(state), "min_free_mb": 1.0}}
    cfg = write_config(tmp_path, http={"enabled": True, "port": port}, **tables)
    (tmp_path / "nohttp").mkdir()
    cfg_nohttp = write_config(tmp_path / "nohttp", **tables)
    ballast = Ballast(small_disk)
    log = open(tmp_path / "daemon.log", "w")   # noqa: SIM115 - the daemon's output for its lifetime; closed below
    proc = subprocess.Popen([sys.executable, "-m", "appliance", "run", "--config", str(cfg)], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=log, stderr=subprocess.STDOUT)

    def file_status():
        try:
            return json.loads((state / "status.json").read_text())
        except (OSError, ValueError):
            return None
    try:
        assert wait_for(lambda: (file_status() or {}).get("seq", 0) >= 1, 40.0, step=0.2), \
            (proc.poll(), (tmp_path / "daemon.log").read_text()[-2000:])   # calibrated
        ballast.fill()
        from appliance.commands.status import STALE_S, _age_s
        assert wait_for(lambda: (_age_s((file_status() or {}).get("updated")) or 0) > STALE_S + 0.5, 12.0, step=0.2)
        rc, js = _status_json("--config", str(cfg))
        assert rc == 0 and js["running"] and js["from"] == f"http://127.0.0.1:{port}/status", js["problems"]
        assert "disk-full" in js["status"]["faults"] and js["status"]["state"] == "FAULT"
        assert js["problems"][0].startswith(f"{state / 'status.json'} is ") and "s old" in js["problems"][0]
        r = _cli("status", "--config", str(cfg_nohttp))
        assert r.returncode == 4 and r.stdout.startswith("nocturne's state is UNKNOWN: ") and "s old" in \
            r.stdout and "last known status" in r.stdout, r.stdout + r.stderr
        ballast.free()
        def fresh_and_clear():
            st = file_status() or {}
            return st.get("faults") == [] and st.get("state") == "OK" and (_age_s(st.get("updated")) or 99) < 2.0
        assert wait_for(fresh_and_clear, 8.0, step=0.2), file_status()
        rc, js = _status_json("--config", str(cfg_nohttp))
        assert rc == 0 and js["from"] == str(state / "status.json") and js["status"]["state"] == "OK", js
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        log.close()
        ballast.free()
    assert "Traceback" not in (tmp_path / "daemon.log").read_text()
