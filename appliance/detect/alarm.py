"""Alarm state machine (docs/contracts.md, "Alarm states") as a pure transition ``step(state, input, now) -> (state, actions)``.

The machine owns no clock and performs no I/O: the caller passes ``now`` (seconds on the pipeline clock)
and performs the returned actions (event dicts, per docs/ARCHITECTURE.md "Alarm events"; the shell adds
``seq``, ``wall`` and ``source`` when it did not come from here).

Inputs (the second argument of `step`):

- ``None`` — a clock tick (mute expiry, auto-clear need time to pass even without frames);
- `Observation`-like object from the detector (duck-typed: ``level`` in ``none|warning|alarm``, ``kind``,
  ``confidence``, ``features``, ``fired``, ``moving``);
- `Fault(kind, active)` — a fault raised (``active=True``) or cleared, e.g. ``camera-moved``, ``bed-empty``;
- `Command(name, duration_s=None, source="cli")` — ``ack``, ``mute``, ``unmute``, ``test``.

Displayed state precedence (decided here, documented in docs/detector.md):
``ALARM > WARNING > MUTED > FAULT > OK``.

- A latched ALARM is never hidden by a FAULT: faults raised during an alarm are still published as
  ``fault`` events (so every output learns that monitoring is impaired), but the state stays ALARM.
- An ALARM latches until acknowledged, or until ``auto_clear_s`` of *observed* stillness: time with no
  valid observations (camera lost, camera moved) does not count as stillness, because we cannot see
  whether the seizure goes on.
- After an acknowledgement the same episode does not re-alarm: the machine re-arms once the detector
  reports ``level == "none"`` again (the caregiver is at the bed; a new seizure after that alarms again).
- MUTED suppresses detector warnings and alarms only, never faults: a fault during a mute is published
  as a ``fault`` event with state MUTED, and shows as FAULT when the mute ends. A mute asked for while an
  ALARM stands acknowledges it first (the caregiver is responding), emitting ``ack`` then ``mute``.
  Mutes are limited to ``mute_max_s``; when a mute ends while the detector still reports a seizure, the
  alarm is raised at once (the observation that follows the expiry carries it).
- ``test`` changes nothing; it emits a ``test`` event so every output sounds its test pattern.
"""

from dataclasses import dataclass, field, replace

from ..vocab import ALARM, COMMANDS, FAULT, MUTED, OK, STATES, WARNING, AlarmEvent  # noqa: F401

LEVELS = ("none", "warning", "alarm")


@dataclass(frozen=True)
class Fault:
    """A fault raised (``active=True``) or cleared; ``kind`` names the cause (``camera-moved`` ...)."""

    kind: str
    active: bool = True
    source: str = "supervisor"


@dataclass(frozen=True)
class Command:
    """A caregiver command: ``ack``, ``mute`` (with ``duration_s``), ``unmute`` or ``test``."""

    name: str
    duration_s: float = None
    source: str = "cli"


@dataclass(frozen=True)
class AlarmConfig:
    """Timing rules of the machine (from `appliance.config.AlarmSettings`)."""

    auto_clear_s: float = 120.0
    mute_max_s: float = 3600.0
    mute_default_s: float = 1800.0
    observation_gap_s: float = 5.0   # longer without observations: stillness is no longer "observed"

    @classmethod
    def from_settings(cls, alarm_settings):
        """Build from an `AlarmSettings` table (fields it lacks keep their defaults)."""
        kw = {}
        for name in ("auto_clear_s", "mute_max_s", "mute_default_s", "observation_gap_s"):
            if hasattr(alarm_settings, name):
                kw[name] = float(getattr(alarm_settings, name))
        return cls(**kw)


@dataclass(frozen=True)
class AlarmState:
    """Everything the machine remembers; immutable, replaced by each `step`."""

    state: str = OK
    alarm_kind: str = None          # latched alarm (None: no alarm)
    alarm_confidence: float = None
    alarm_since: float = None
    warning_kind: str = None        # standing warning (None: none)
    faults: tuple = ()              # active fault kinds, sorted
    muted_until: float = None
    acked_episode: bool = False     # an acknowledged episode: no re-alarm until the detector goes quiet
    last_motion_t: float = None     # last observation that saw movement (or a seizure)
    last_obs_t: float = None
    still_since: float = None       # start of the current run of observed stillness
    config: AlarmConfig = field(default_factory=AlarmConfig)


def initial_state(config=None):
    """The machine at power-on: OK, no faults."""
    return AlarmState(config=config or AlarmConfig())


def displayed(st):
    """The one state every output shows, by precedence ALARM > WARNING > MUTED > FAULT > OK."""
    if st.alarm_kind is not None:
        return ALARM
    if st.warning_kind is not None:
        return WARNING
    if st.muted_until is not None:
        return MUTED
    if st.faults:
        return FAULT
    return OK


def _event(now, event, st, kind, confidence=None, features=None, source="detector"):
    return AlarmEvent(float(now), event, st.state, kind, None if confidence is None else float(confidence),
                      dict(features or {}), source).as_dict()


def _settle(st):
    d = displayed(st)
    return st if d == st.state else replace(st, state=d)


def restore(st, kind, confidence, now):
    """Raise again an alarm that stood, unacknowledged, before a restart: (state, [its `alarm` event]).

    The event is marked ``restored`` (also among its features) so no one takes it for a new seizure.
    """
    st = _settle(replace(st, alarm_kind=str(kind), alarm_confidence=confidence, alarm_since=float(now),
                         warning_kind=None))
    return st, [_event(float(now), "alarm", st, str(kind), confidence, {"restored": True}) | {"restored": True}]


def step(st, inp, now):
    """Advance the machine by one input at time ``now``.

    Parameters
    ----------
    st : AlarmState
        Current state (never modified).
    inp : None | Observation | Fault | Command
        What happened; ``None`` is a clock tick.
    now : float
        Pipeline clock, seconds; must not go backwards by more than rounding.

    Returns
    -------
    (AlarmState, list of dict)
        The new state and the events to publish, in order.
    """
    actions = []
    st = _expire_mute(st, now, actions)
    if inp is None:
        pass
    elif isinstance(inp, Fault):
        st = _on_fault(st, inp, now, actions)
    elif isinstance(inp, Command):
        st = _on_command(st, inp, now, actions)
    elif hasattr(inp, "level"):
        st = _on_observation(st, inp, now, actions)
    else:
        raise TypeError(f"step: unknown input {type(inp).__name__}; expected None, Fault, Command or Observation")
    return _settle(st), actions


def _expire_mute(st, now, actions):
    if st.muted_until is not None and now >= st.muted_until:
        st = _settle(replace(st, muted_until=None))
        actions.append(_event(now, "unmute", st, "expired", source="alarm"))
    return st


def _on_fault(st, f, now, actions):
    faults = set(st.faults)
    if f.active and f.kind not in faults:
        faults.add(f.kind)
        st = _settle(replace(st, faults=tuple(sorted(faults))))
        actions.append(_event(now, "fault", st, f.kind, source=f.source))
    elif not f.active and f.kind in faults:
        faults.discard(f.kind)
        st = _settle(replace(st, faults=tuple(sorted(faults))))
        actions.append(_event(now, "fault_clear", st, f.kind, source=f.source))
    return st


def _on_command(st, c, now, actions):
    if c.name not in COMMANDS:
        raise ValueError(f"`command` must be one of {', '.join(COMMANDS)}, got {c.name!r}")
    if c.name == "test":
        actions.append(_event(now, "test", st, "test", source=c.source))
        return st
    if c.name == "ack":
        return _ack(st, now, actions, c.source)
    if c.name == "mute":
        if st.alarm_kind is not None or st.warning_kind is not None:
            st = _ack(st, now, actions, c.source)
        dur = st.config.mute_default_s if c.duration_s is None else float(c.duration_s)
        if not dur > 0:
            raise ValueError(f"`duration_s` of a mute must be > 0, got {c.duration_s!r}")
        dur = min(dur, st.config.mute_max_s)
        st = _settle(replace(st, muted_until=now + dur))
        actions.append(_event(now, "mute", st, "mute", features={"duration_s": dur}, source=c.source))
        return st
    # unmute
    if st.muted_until is not None:
        st = _settle(replace(st, muted_until=None))
        actions.append(_event(now, "unmute", st, "command", source=c.source))
    return st


def _ack(st, now, actions, source):
    if st.alarm_kind is None and st.warning_kind is None:
        # Nothing stands (a second carer, a retry): no event, so no output announces a second ack; the
        # sender's own verdict says it had no effect (MQTT cmd_result, the HTTP answer).
        return st
    kind = st.alarm_kind or st.warning_kind
    st = _settle(replace(st, alarm_kind=None, alarm_confidence=None, alarm_since=None, warning_kind=None,
                         acked_episode=True))
    actions.append(_event(now, "ack", st, kind, source=source))
    return st


def _on_observation(st, obs, now, actions):
    level = getattr(obs, "level", "none") or "none"
    if level not in LEVELS:
        raise ValueError(f"observation level must be one of {', '.join(LEVELS)}, got {level!r}")
    kind = getattr(obs, "kind", None)
    conf = getattr(obs, "confidence", None)
    feats = dict(getattr(obs, "features", None) or {})
    fired = list(getattr(obs, "fired", None) or [])
    if fired:
        feats["fired"] = fired
    moving = bool(getattr(obs, "moving", False)) or level != "none"

    # Observed stillness: a gap in observations restarts it (we could not see).
    gap = st.last_obs_t is None or now - st.last_obs_t > st.config.observation_gap_s
    upd = {"last_obs_t": now}
    if moving:
        upd.update(last_motion_t=now, still_since=None)
    elif gap or st.still_since is None:
        upd["still_since"] = now
    if level == "none" and st.acked_episode:
        upd["acked_episode"] = False
    st = replace(st, **upd)

    if st.alarm_kind is not None:
        # Latched: only stillness (or an ack) clears it; a stronger confidence is remembered.
        if level == "alarm" and conf is not None and conf > (st.alarm_confidence or 0.0):
            st = replace(st, alarm_confidence=conf)
        if st.still_since is not None and now - st.still_since >= st.config.auto_clear_s:
            kind0 = st.alarm_kind
            st = _settle(replace(st, alarm_kind=None, alarm_confidence=None, alarm_since=None,
                                 warning_kind=None))
            actions.append(_event(now, "clear", st, kind0, features={"still_s": now - st.still_since}))
        return st

    suppressed = st.muted_until is not None or st.acked_episode
    if level == "alarm" and not suppressed:
        st = _settle(replace(st, alarm_kind=kind, alarm_confidence=conf, alarm_since=now, warning_kind=None))
        actions.append(_event(now, "alarm", st, kind, conf, feats))
    elif level == "warning" and not suppressed:
        if st.warning_kind is None:
            st = _settle(replace(st, warning_kind=kind))
            actions.append(_event(now, "warning", st, kind, conf, feats))
        elif kind != st.warning_kind:
            st = replace(st, warning_kind=kind)   # same standing warning, better-named cause
    elif st.warning_kind is not None and (level == "none" or suppressed):
        kind0 = st.warning_kind
        st = _settle(replace(st, warning_kind=None))
        actions.append(_event(now, "clear", st, kind0, conf, feats))
    return st
