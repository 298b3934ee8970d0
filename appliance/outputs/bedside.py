"""Bedside unit output: alarm-bus events -> ALARM/CLEAR/FAULT/TEST over the serial link; buttons -> commands."""

import logging

from ..errors import ConfigError
from .base import Output, OutputHealth, wall_clock_iso

logger = logging.getLogger(__name__)

DEFAULT_MUTE_S = 1800.0     # a mute from the unit's button when the settings carry no mute length
UNIT_HEARTBEAT_S = 1.0      # the unit's heartbeat period (PROTOCOL.md §6)
DEFAULT_FAILSAFE_S = 4.0    # host silence before the unit sounds "monitor lost" (target: <= 5 s)


def event_to_messages(event, M):
    """(mtype, fields) messages for one alarm-bus event (pure; `M` is firmware_bridge.messages)."""
    kind = event.get("event")
    seq = int(event.get("seq", 0)) & 0xFFFFFFFF
    state = event.get("state", "")
    if kind == "alarm" or (kind == "unmute" and state == "ALARM"):
        return [(M.H_ALARM, dict(level=M.LEVEL_ALARM, kind=M.alarm_kind_code(event.get("kind")), event_seq=seq))]
    if kind == "warning" or (kind == "unmute" and state == "WARNING"):
        return [(M.H_ALARM, dict(level=M.LEVEL_WARNING, kind=M.alarm_kind_code(event.get("kind")),
                                 event_seq=seq))]
    if kind in ("clear", "ack", "mute"):
        reason = {"clear": M.REASON_CLEAR, "ack": M.REASON_ACK, "mute": M.REASON_MUTE}[kind]
        return [(M.H_CLEAR, dict(target=M.TARGET_ALARM, reason=reason, event_seq=seq))]
    if kind == "fault":
        return [(M.H_FAULT, dict(kind=M.fault_kind_code(event.get("kind")), event_seq=seq))]
    if kind == "fault_clear":
        return [(M.H_CLEAR, dict(target=M.TARGET_FAULT, reason=M.REASON_CLEAR, event_seq=seq))]
    if kind == "test":
        return [(M.H_TEST, dict(pattern=M.PATTERN_ALARM, duration_ds=30, event_seq=seq))]
    return []


class BedsideOutput(Output):
    """Drives one bedside unit through `firmware_bridge.link.HostLink`.

    Parameters
    ----------
    settings : appliance.config.BedsideSettings
    on_command : callable(dict)
        Receives {"cmd": "ack"|"mute", "source": "bedside", "action": "press"|"hold", "alarm_seq": int,
        "wall": str, "duration_s": float (mute only)} once per distinct button press on the unit.
    port : str or None
        Overrides `settings.port` (tests, `nocturne test-alarm --port`).
    """

    name = "bedside"

    def __init__(self, settings, on_command=None, port=None):
        super().__init__(on_command)
        from firmware_bridge import link, messages
        self.M = messages
        self.settings = settings
        self.mute_s = float(getattr(settings, "mute_s", DEFAULT_MUTE_S))
        failsafe_s = float(getattr(settings, "failsafe_s", DEFAULT_FAILSAFE_S))
        # Timings that would make either side declare a healthy link lost are a configuration error.
        if failsafe_s < 2 * settings.heartbeat_s:
            raise ConfigError("bedside.failsafe_s = %g must be at least twice bedside.heartbeat_s = %g, or the "
                              "unit sounds 'monitor lost' whenever one heartbeat is late" % (
                                  failsafe_s, settings.heartbeat_s))
        if settings.link_lost_s < UNIT_HEARTBEAT_S * 2:
            raise ConfigError("bedside.link_lost_s = %g must be >= %g (twice the unit's heartbeat period)" % (
                settings.link_lost_s, UNIT_HEARTBEAT_S * 2))
        self.config_fields = dict(volume=int(settings.volume), failsafe_ds=int(round(failsafe_s * 10)))
        self.alarm = None        # (mtype, fields) of the alarm/warning the unit should be sounding, or None
        self.fault = None
        self.link = link.HostLink(port or settings.port, baud=settings.baud, heartbeat_s=settings.heartbeat_s,
                                  link_lost_s=settings.link_lost_s, on_button=self._on_button,
                                  on_link_up=self._resync)
        self.started = False

    def start(self):
        self.link.start()
        self.started = True

    def publish(self, event):
        msgs = event_to_messages(event, self.M)
        kind = event.get("event")
        for mtype, fields in msgs:
            if mtype == self.M.H_ALARM:
                self.alarm = (mtype, fields)
            elif mtype == self.M.H_FAULT:
                self.fault = (mtype, fields)
            elif mtype == self.M.H_CLEAR:
                if fields["target"] == self.M.TARGET_ALARM:
                    self.alarm = None
                else:
                    self.fault = None
            self.link.send(mtype, tag=event.get("seq"), **fields)
        if not msgs:
            logger.debug("bedside: event %s not shown on the unit", kind)

    def _resync(self):
        """Runs in the link thread after each handshake: configuration and the state the unit must show."""
        out = [(self.M.H_CONFIG, dict(self.config_fields))]
        out += [m for m in (self.fault, self.alarm) if m is not None]
        return out

    def _on_button(self, msg):
        M = self.M
        standing = self.alarm
        if standing is not None and msg.event_seq != standing[1]["event_seq"]:
            # The press silenced something else (event_seq 0: nothing was sounding, e.g. monitor-lost while the
            # cable was out; or an older alarm): it must not acknowledge an alarm the carer never heard here.
            # The unit has (or gets, on resync) the standing alarm and keeps sounding it.
            logger.warning("bedside button for event_seq %d ignored: the standing alarm is event_seq %d",
                           msg.event_seq, standing[1]["event_seq"])
            return
        cmd = {"cmd": "ack" if msg.button == M.BUTTON_ACK else "mute", "source": "bedside",
               "action": "hold" if msg.action == M.ACTION_HOLD else "press", "alarm_seq": msg.event_seq,
               "wall": wall_clock_iso()}
        if cmd["cmd"] == "mute":
            cmd["duration_s"] = self.mute_s
        logger.info("bedside button: %s", cmd)
        try:
            self.on_command(cmd)
        except Exception:
            logger.exception("bedside: on_command failed for %s", cmd)

    def health(self):
        st = self.link.status()
        if not self.started:
            return OutputHealth(self.name, False, "not started", st.pending)
        detail = st.detail
        if st.up and st.unit_pattern:
            detail += "; unit sounding %s" % st.unit_pattern
        return OutputHealth(self.name, st.up, detail, st.pending)

    def stop(self, timeout=5.0):
        self.link.stop(timeout)
