"""Detector front end: per-frame signals -> uniform-grid ring buffer -> windowed features -> rules.

`Detector.update(signals)` takes one `FrameSignals`-like object per depth frame (duck-typed: ``t``,
``valid``, ``occupied``, ``body_height_m``, ``motion_mps``, ``region_vz`` (6,), ``region_height`` (6,))
at any rate from 5 to 30 frames/s with irregular timestamps and dropped frames. It linearly interpolates
onto a fixed ``analysis_fs`` grid (gaps longer than ``max_gap_s`` break the window: the buffer restarts;
camera-rate input of >= ``camera_rate_min_fps`` switches to the finer ``camera_rate_fs`` grid once, see there),
and every ``hop_s`` computes the features of the last ``window_s`` and returns an `Observation`; between
analysis steps it returns None. Cost per frame: O(1) interpolation, plus O(window) every hop.

State lives in the object (no I/O, no clock): replaying the same signals gives the same observations.
"""

import math
from dataclasses import dataclass, field, fields

import numpy as np

from .classifier import ClassifierConfig, conditions, decide, evidence_rate
from .features import N_REGIONS, resolvable_band, window_features

# Grid channels: 6 region speeds, 6 region heights, motion, body height, area of someone beside the bed.
_VZ = slice(0, N_REGIONS)
_H = slice(N_REGIONS, 2 * N_REGIONS)
_MOTION = 12
_BODY_H = 13
_BESIDE = 14
_NCH = 15


@dataclass(frozen=True)
class DetectorConfig:
    """Front-end parameters plus the rule thresholds (`ClassifierConfig`)."""

    analysis_fs: float = 16.0      # grid rate, Hz: Nyquist 8 Hz = top of the clonic band
    # Camera-rate input (optical flow at 20-30 fps) gets a 20 Hz grid: at 16 Hz the band's 10 % margin stops
    # it at 7.2 Hz, so the 7-8 Hz jerks at a clonic phase's start -- what the flow channel exists for --
    # fall outside it (a steady 7.5 Hz clonus of 0.1 m/s was missed). At 20 Hz the band reaches 8 Hz.
    # Depth-only input (<= 15 fps) keeps the 16 Hz grid the detector was tuned and validated on.
    camera_rate_fs: float = 20.0
    camera_rate_min_fps: float = 18.0   # measured input rate from which the camera-rate grid is used
    window_s: float = 4.0          # analysis window: >= 4 cycles at 1 Hz, short enough for latency
    hop_s: float = 0.5             # analysis cadence (2 Hz)
    max_gap_s: float = 1.0         # a longer hole in the frame stream restarts the window
    vz_clip_mps: float = 0.5       # region speeds are clipped to +-this (glitch frames)
    band_lo_hz: float = 1.0
    band_hi_hz: float = 8.0
    hold_s: float = 4.0            # a condition may lapse this long without ending its duration ...
    leak: float = 1.0              # ... while its duration shrinks at this rate (s per s of lapse)
    baseline_tau_s: float = 20.0   # region-height baseline time constant (quiet windows only)
    floor_history_s: float = 300.0  # noise floor: a low percentile of the band RMS over this long ...
    floor_percentile: float = 20.0  # ... so a 90 s seizure in 5 min cannot raise it
    floor_max_mps: float = 0.06     # and never above this: a recording that starts mid-seizure still alarms
    floor_min_mps: float = 0.004    # and never below this: clean depth has no noise, yet SNRs stay finite
    bed_empty_after_s: float = 120.0
    # A valid frame is analysed once this much body lies on the bed, below the core's occupancy area (0.2 m2):
    # a child's torso under a duvet reads 0.04 m2; below 0.03 m2 there is no body to watch, only flicker.
    min_body_area_m2: float = 0.03
    power_window_s: float = 10.0    # the band-power path's window (a Kalitzin-style detector's)
    power_lo_hz: float = 1.5        # its band's low end (breathing and slow movements stay below)
    rules: ClassifierConfig = field(default_factory=ClassifierConfig)

    @classmethod
    def from_settings(cls, detector_settings):
        """Build from a `DetectorSettings` table: same-named fields go to the front end or the rules."""
        front = {f.name for f in fields(cls)} - {"rules"}
        rule_names = {f.name for f in fields(ClassifierConfig)}
        kw, rk = {}, {}
        for f in fields(detector_settings):
            v = getattr(detector_settings, f.name)
            if f.name in front:
                kw[f.name] = v
            elif f.name in rule_names:
                rk[f.name] = v
        try:
            return cls(**kw, rules=ClassifierConfig(**rk).validate())
        except ValueError as exc:
            from ..errors import ConfigError
            raise ConfigError(f"[detector]: {exc}") from None


@dataclass(frozen=True)
class Observation:
    """One analysis step's verdict (the alarm machine's input)."""

    t: float
    level: str                      # none | warning | alarm
    kind: str = None                # tonic-clonic | clonic | hypermotor | None
    confidence: float = 0.0
    features: dict = field(default_factory=dict)
    fired: tuple = ()
    moving: bool = False
    resolvable_band_hz: tuple = (1.0, 8.0)
    input_fps: float = float("nan")


POWER_FLOOR_MIN_STEPS = 60   # analysis steps (30 s at the 0.5 s hop) of full power windows before the floor


class Detector:
    """Stateful windowed detector; feed it every frame's signals in time order."""

    def __init__(self, config=None):
        self.cfg = config or DetectorConfig()
        c = self.cfg
        for name in ("analysis_fs", "camera_rate_fs"):
            if not 4.0 <= getattr(c, name) <= 64.0:
                raise ValueError(f"`{name}` must be in [4, 64] Hz, got {getattr(c, name)}")
        if not c.camera_rate_min_fps > 0:
            raise ValueError(f"`camera_rate_min_fps` must be > 0, got {c.camera_rate_min_fps}")
        self._set_grid(c.analysis_fs)
        self._pos = 0
        self._count = 0                  # grid samples since the last restart
        self._since_hop = 0
        self._prev = None                # (t, values) of the last valid frame
        self._next_g = None              # next grid time to fill
        self._dts = []                   # recent frame intervals, for the input rate
        self._baseline = None            # (6,) region heights of quiet windows
        self._bh_base = None             # body top height of quiet windows (lying), m
        self._hist = np.zeros((max(8, int(c.floor_history_s / c.hop_s)), 2 * N_REGIONS + 1))
        self._hist_n = 0                 # analysis steps recorded in _hist (band RMS per region, motion)
        self._floor_cache, self._floor_at = None, 0
        self._power_floor = None
        self._acc = {}                   # condition -> leaky sustained duration, s
        self._lapse = {}                 # condition -> time it last held
        self._last_step = None
        self._evidence = 0.0             # accumulated alarm evidence (1 = ALARM)
        self._last_tonic = -math.inf
        self._last_occupied = None
        self._first_t = None
        self._t_latest = None
        self.last = None                 # the latest Observation
        self._rhythm_regions = None      # (6,) bool of the latest camera-rate sample, None for depth frames

    # ----- per frame -------------------------------------------------------------------------------

    def update(self, s):
        """Feed one frame's signals; return an `Observation` on analysis steps, else None."""
        t = float(s.t)
        if self._first_t is None:
            self._first_t = t
        occupied = bool(getattr(s, "occupied", True))
        if occupied and bool(getattr(s, "valid", True)):
            self._last_occupied = t
        self._t_latest = t
        watched = occupied or _num(getattr(s, "body_area_m2", 0.0)) >= self.cfg.min_body_area_m2
        if not bool(getattr(s, "valid", True)) or not watched:
            # No trustworthy signals, or no body: nothing to analyse, and not evidence of stillness either,
            # so no Observation (the alarm machine must not auto-clear on it). A short run of such frames (a
            # glitch frame) is bridged like a dropped frame; a longer one restarts the window when the next
            # good frame arrives (see max_gap_s). A body below the core's occupancy area is still watched: that
            # area misreads a child, a body under a duvet or a narrowed bed rectangle as an empty bed, and a
            # seizure there went unseen. Occupancy drives only the bed-empty fault.
            return None
        # Camera-rate samples say which regions the flow measured; the others carry keyframe-rate depth
        # speeds, which count as motion but hold no rhythm (features.window_features `rhythm_regions`).
        rf = getattr(s, "region_flow", None)
        self._rhythm_regions = None if rf is None else np.asarray(rf, dtype=bool)
        vals = np.empty(_NCH)
        rv = np.asarray(s.region_vz, dtype=np.float64)
        # A glitch frame the core let through shows as a huge one-frame speed; a region's mean surface
        # cannot move faster than vz_clip_mps, and an unclipped spike would fill a whole window with power.
        vals[_VZ] = np.clip(np.where(np.isfinite(rv), rv, 0.0), -self.cfg.vz_clip_mps, self.cfg.vz_clip_mps)
        vals[_H] = np.asarray(s.region_height, dtype=np.float64)
        vals[_MOTION] = _num(s.motion_mps)
        vals[_BODY_H] = _num(s.body_height_m, math.nan)
        vals[_BESIDE] = _num(getattr(s, "beside_area_m2", 0.0))
        if self._prev is not None:
            dt = t - self._prev[0]
            if dt <= 0:
                return None              # duplicate or out-of-order frame: ignore
            if dt > self.cfg.max_gap_s:
                self._restart()
                if dt > self.cfg.hold_s:
                    self._acc.clear()
                    self._evidence = 0.0
            else:
                self._dts.append(dt)
                if len(self._dts) > 64:
                    del self._dts[:32]
                self._pick_grid()
        if self._prev is None:
            self._prev = (t, vals)
            self._next_g = t
        t0, v0 = self._prev
        obs = None
        while self._next_g <= t:
            a = (self._next_g - t0) / (t - t0) if t > t0 else 1.0
            self._push(v0 + (vals - v0) * a)
            self._next_g += self._dt
            if self._count >= self._n and self._since_hop >= self._hop:
                self._since_hop = 0
                obs = self._analyse(self._next_g - self._dt)
        self._prev = (t, vals)
        return obs

    def _set_grid(self, fs):
        """(Re)allocate the uniform grid at `fs` Hz (the window restarts; floors and baselines are kept)."""
        self.fs = float(fs)
        self._dt = 1.0 / self.fs
        self._n = int(round(self.cfg.window_s * self.fs))
        self._long_win = np.hanning(int(round(self.cfg.power_window_s * self.fs)))
        self._hop = max(1, int(round(self.cfg.hop_s * self.fs)))
        if self._n < 16:
            raise ValueError(f"`window_s` * grid rate must give >= 16 samples, got {self._n}")
        self._buf = np.zeros((2 * self._n, _NCH))
        self._pos = 0
        self._n_long = int(round(self.cfg.power_window_s * self.fs))
        self._long = np.zeros((2 * self._n_long, N_REGIONS))
        self._long_pos = 0
        self._long_count = 0

    def _pick_grid(self):
        """Switch to the camera-rate grid when the input runs that fast (and back, with hysteresis)."""
        if len(self._dts) < 16:
            return
        fps, c = self.input_fps(), self.cfg
        want = self.fs
        if fps >= c.camera_rate_min_fps:
            want = c.camera_rate_fs
        elif fps < 0.8 * c.camera_rate_min_fps:
            want = c.analysis_fs
        if want != self.fs:
            self._set_grid(want)
            self._restart()

    def _restart(self):
        self._long_count = 0
        self._count = 0
        self._since_hop = 0
        self._prev = None
        self._next_g = None

    def _push(self, v):
        i = self._pos
        self._buf[i] = v
        self._buf[i + self._n] = v
        self._pos = (i + 1) % self._n
        self._count += 1
        self._since_hop += 1
        j = self._long_pos
        self._long[j] = v[_VZ]
        self._long[j + self._n_long] = v[_VZ]
        self._long_pos = (j + 1) % self._n_long
        self._long_count += 1

    def _band_power(self, band):
        """(power, balance): per-region power (6,) of the signed speed in `band` over the last `power_window_s`
        (m²/s²), and how evenly the window's motion fills its two halves (0..1); (None, 0.0) before a full
        window."""
        if self._long_count < self._n_long:
            return None, 0.0
        raw = self._long[self._long_pos:self._long_pos + self._n_long]
        x = (raw - raw.mean(axis=0)) * self._long_win[:, None]
        spec = np.abs(np.fft.rfft(x, axis=0)) ** 2 / self._n_long
        f = np.fft.rfftfreq(self._n_long, 1.0 / self.fs)
        sel = (f >= max(band[0], self.cfg.power_lo_hz)) & (f <= band[1])
        if not sel.any():
            return None, 0.0
        # How evenly the window's band energy is spread over its two halves (pooled over the regions): a
        # rhythm goes on through both, one movement's burst sits in one (1: even, 0: all in one half).
        h = self._n_long // 2
        d = np.diff(raw, axis=0)
        e1, e2 = float(np.sum(d[:h] ** 2)), float(np.sum(d[h:] ** 2))
        return spec[sel].sum(axis=0), min(e1, e2) / max(e1, e2, 1e-12)

    def _window(self):
        # Double-written ring: the last n samples, oldest first, are one contiguous slice.
        return self._buf[self._pos:self._pos + self._n]

    def input_fps(self):
        """Median input frame rate over the recent frames (frames/s); NaN before two frames."""
        return 1.0 / float(np.median(self._dts)) if self._dts else math.nan

    def _floor(self):
        """Per-region band-RMS noise floor (6,) and motion floor, m/s; (None, nan) before 8 steps.

        Recomputed every 10 steps (5 s): a percentile over minutes of history moves slowly anyway.
        """
        k = min(self._hist_n, self._hist.shape[0])
        if k < 8:
            # Not yet learned: assume the noisiest floor allowed (a recording that starts mid-seizure still
            # alarms, flicker on the first seconds does not).
            return np.full(N_REGIONS, self.cfg.floor_max_mps), self.cfg.floor_max_mps
        if self._floor_cache is None or self._hist_n - self._floor_at >= 10:
            h = self._hist[:k]
            q = np.percentile(h[:, :N_REGIONS + 1], self.cfg.floor_percentile, axis=0)
            q = np.clip(q, self.cfg.floor_min_mps, self.cfg.floor_max_mps)
            # The band-power floor, once 30 s of full windows are in (fewer overlap too much to say what quiet
            # is); on its own scale (a sum over the band's bins), only kept off zero, for clean depth.
            pw = h[:, N_REGIONS + 1:]
            full = np.isfinite(pw[:, 0])
            self._power_floor = None if np.count_nonzero(full) < POWER_FLOOR_MIN_STEPS else np.maximum(
                np.percentile(pw[full], self.cfg.floor_percentile, axis=0), self.cfg.floor_min_mps ** 2)
            self._floor_cache, self._floor_at = (q[:N_REGIONS], float(q[N_REGIONS])), self._hist_n
        return self._floor_cache

    def _band(self):
        fps = self.input_fps()
        fps = self.fs if math.isnan(fps) else fps
        return resolvable_band(fps, self.cfg.band_lo_hz, self.cfg.band_hi_hz, self.fs)

    @property
    def bed_empty(self):
        """True once no body has been seen for `bed_empty_after_s` (checked at the latest frame)."""
        if self._t_latest is None:
            return False
        ref = self._last_occupied if self._last_occupied is not None else self._first_t
        return self._t_latest - ref >= self.cfg.bed_empty_after_s

    # ----- per analysis step -----------------------------------------------------------------------

    def _analyse(self, t):
        c, r = self.cfg, self.cfg.rules
        w = self._window()
        band = self._band()
        floor, motion_floor = self._floor()
        f = window_features(w[:, _VZ], w[:, _H], w[:, _MOTION], self.fs, band,
                            height_baseline=self._baseline, min_active_mps=r.min_active_mps, floor=floor,
                            floor_ratio=r.floor_ratio, rhythm_regions=self._rhythm_regions)
        brms = f.pop("_band_rms")
        power, balance = self._band_power(band)
        pw = np.full(N_REGIONS, np.nan) if power is None else power
        self._hist[self._hist_n % self._hist.shape[0]] = np.r_[brms, f["motion_mps"], pw]
        self._hist_n += 1
        f["motion_floor_mps"] = motion_floor
        pfloor = self._power_floor
        if power is not None and pfloor is not None:
            ratio = power / pfloor
            f["power_ratio"] = float(power.sum() / pfloor.sum())
            f["power_balance"] = balance
            f["n_power"] = int(np.count_nonzero(ratio >= r.power_ratio_min))
        else:
            f["power_ratio"], f["n_power"] = math.nan, 0
        body_h = w[-int(self.fs):, _BODY_H]
        body_h = body_h[np.isfinite(body_h)]
        top = float(body_h.max()) if body_h.size else 0.0
        f["body_height_m"] = top
        beside = float(w[-int(self.fs):, _BESIDE].max())
        f["beside_area_m2"] = beside
        # A caregiver: someone standing beside the bed (their arms over the bed move the body mask; they are
        # there and will see a seizure). The body top far above its lying baseline (sitting up, kneeling,
        # a hypermotor seizure) is reported as `upright`, and vetoes nothing.
        upright = self._bh_base is not None and top - self._bh_base > r.upright_rise_m
        caregiver = beside > r.beside_max_m2
        cond = conditions(f, r, caregiver=caregiver)

        # Region-height baseline: only quiet windows teach it, so a seizure cannot become "normal".
        if not cond["moving"] and body_h.size and top < r.lying_max_m:
            a = 1.0 - math.exp(-c.hop_s / c.baseline_tau_s)
            self._bh_base = top if self._bh_base is None else self._bh_base + a * (top - self._bh_base)
        if not cond["moving"]:
            hw = w[:, _H]
            ok = np.isfinite(hw)
            cnt = ok.sum(axis=0)
            cur = np.where(cnt > 0, np.where(ok, hw, 0.0).sum(axis=0) / np.maximum(cnt, 1), np.nan) \
                if cnt.any() else None
            if cur is not None:
                if self._baseline is None:
                    self._baseline = cur
                else:
                    a = 1.0 - math.exp(-c.hop_s / c.baseline_tau_s)
                    base = np.where(np.isfinite(self._baseline), self._baseline, cur)
                    self._baseline = np.where(np.isfinite(cur), base + a * (cur - base), base)

        # Leaky duration per condition: +dt while it holds, -leak*dt while it lapses, reset after hold_s
        # without it. One noisy window neither ends a seizure's count nor lets a flickering benign
        # rhythm add up as fast as a steady one.
        dt = min(t - self._last_step, 2 * c.hop_s) if self._last_step is not None else c.hop_s
        self._last_step = t
        sustained = {}
        for name, on in cond.items():
            acc = self._acc.get(name, 0.0)
            if on:
                acc += dt
                self._lapse[name] = t
            elif t - self._lapse.get(name, -math.inf) > c.hold_s:
                acc = 0.0
            else:
                acc = max(0.0, acc - c.leak * dt)
            self._acc[name] = acc
            sustained[name] = acc
        if sustained["tonic"] >= r.tonic_min_s:
            self._last_tonic = t
        boost = r.tonic_boost_factor if t - self._last_tonic <= r.tonic_window_s else 1.0
        rate = evidence_rate(cond, r, boost)
        if rate > 0:
            self._evidence += rate * dt
        elif not (cond["convulsive"] or cond["active"] or cond["power"]) and sustained["convulsive"] == 0.0 \
                and sustained["active"] == 0.0 and sustained["power"] == 0.0:
            self._evidence = 0.0
        else:
            self._evidence = max(0.0, self._evidence - c.leak * dt / r.alarm_multi_s)
        level, kind, conf, fired = decide(f, sustained, r, since_tonic_s=t - self._last_tonic,
                                          evidence=self._evidence)
        f["evidence"] = self._evidence
        f["duration_s"] = sustained["convulsive"]
        f["upright"] = int(upright)
        f["caregiver"] = int(caregiver)
        obs = Observation(t=t, level=level, kind=kind, confidence=conf,
                          # Not-a-number (a figure not yet measurable) is None: events are JSON, and NaN is not.
                          features={k: ((round(v, 4) if math.isfinite(v) else None) if isinstance(v, float) else v)
                                    for k, v in f.items()},
                          fired=fired, moving=cond["moving"], resolvable_band_hz=band,
                          input_fps=self.input_fps())
        self.last = obs
        return obs


def _num(x, default=0.0):
    try:
        v = float(x)
    except (TypeError, ValueError):
        return default
    return v if math.isfinite(v) else default


def region_count():
    """Number of regions the detector expects in ``region_vz`` / ``region_height``."""
    return N_REGIONS


class Monitor:
    """Detector + alarm machine, per frame: what replay and the pipeline call.

    ``frame(signals)`` feeds the detector, steps the machine with its observation (or a clock tick),
    raises / clears the ``bed-empty`` fault, and returns the events to publish. ``fault(...)`` and
    ``command(...)`` pass the supervisor's faults (``camera-moved`` ...) and caregiver commands through.
    ``state`` is the displayed state for the trace's ``state`` column.
    """

    def __init__(self, detector_config=None, alarm_config=None):
        from . import alarm
        self._alarm = alarm
        self.detector = Detector(detector_config)
        self.alarm_state = alarm.initial_state(alarm_config)
        self.observation = None
        self._bed_empty = False

    @classmethod
    def from_settings(cls, settings):
        """Build from a full `appliance.config.Settings` (its `[detector]` and `[alarm]` tables)."""
        from .alarm import AlarmConfig
        return cls(DetectorConfig.from_settings(settings.detector), AlarmConfig.from_settings(settings.alarm))

    @property
    def state(self):
        """Displayed alarm state: OK, WARNING, ALARM, FAULT or MUTED."""
        return self.alarm_state.state

    def _step(self, inp, now):
        self.alarm_state, actions = self._alarm.step(self.alarm_state, inp, now)
        return actions

    def frame(self, signals):
        """Process one frame's signals; return the list of event dicts it caused (often empty)."""
        t = float(signals.t)
        obs = self.detector.update(signals)
        events = []
        if obs is not None:
            self.observation = obs
            events += self._step(obs, t)
        else:
            events += self._step(None, t)
        empty = self.detector.bed_empty
        if empty != self._bed_empty:
            self._bed_empty = empty
            if empty and self.alarm_state.warning_kind is not None and self.alarm_state.alarm_kind is None:
                # Nobody in the bed: no seizure goes on there, so a standing suspicion ends (an ALARM
                # stays latched). Without observations nothing else would ever clear it.
                events += self._step(Observation(t=t, level="none"), t)
            events += self._step(self._alarm.Fault("bed-empty", empty, source="detector"), t)
        return events

    def fault(self, kind, active, t, source="supervisor"):
        """A fault raised (``active=True``) or cleared by someone else; returns the events."""
        return self._step(self._alarm.Fault(kind, bool(active), source=source), float(t))

    def command(self, name, t, duration_s=None, source="cli"):
        """A caregiver command (ack, mute, unmute, test); returns the events."""
        return self._step(self._alarm.Command(name, duration_s, source=source), float(t))

    def trace_fields(self):
        """Extra per-frame trace columns: state, the detector's level/kind and the resolvable band."""
        o = self.observation
        band = o.resolvable_band_hz if o is not None else self.detector._band()
        f = o.features if o is not None else {}
        return {"state": self.state, "det_level": o.level if o else "", "det_kind": (o.kind or "") if o else "",
                "rhythmicity": f.get("rhythmicity", ""), "freq_hz": f.get("freq_hz", ""),
                "band_lo_hz": round(band[0], 2), "band_hi_hz": round(band[1], 2)}
