"""Interpretable seizure rules: which windowed features fire, for how long, and what that means.

Two pure functions, called by the detector at every analysis step:

- `conditions(features, cfg)` -> which per-window conditions hold right now (booleans), e.g. "rhythmic
  motion in the clonic band in >= 2 regions on both sides";
- `decide(features, sustained, cfg)` -> ``(level, kind, confidence, fired)`` from how long (s) each
  condition has been sustained.

Every threshold is a field of `ClassifierConfig`, set from `[detector]` in the configuration, and explained
in docs/detector.md. The reasoning in one paragraph: a convulsive seizure is *sustained* (tens of seconds),
*rhythmic* (clonic: 1-8 Hz, slowing), *multi-region and bilateral* (whole body, both sides), and *intense*;
every benign sleep movement fails at least one of these -- a roll-over or repositioning is short and not
rhythmic, a hypnic jerk or a periodic limb movement is a single jerk, scratching is rhythmic but in one
small region, coughing is rhythmic but slow, torso-only and short, a caregiver or a person sitting up rises
far above a lying body, a pet is small, and a bumped camera invalidates the signals altogether.
"""

from dataclasses import dataclass

KINDS = ("tonic-clonic", "clonic", "hypermotor")


@dataclass(frozen=True)
class ClassifierConfig:
    """Thresholds of the rules (units in the names); defaults justified in docs/detector.md."""

    min_active_mps: float = 0.03        # band RMS speed from which a region takes part
    rhythm_min: float = 0.45            # pooled autocorrelation peak that counts as rhythmic
    clonic_min_regions: int = 2         # rhythmic regions needed (scratching: one)
    clonic_min_band_mps: float = 0.05   # pooled band RMS speed of a clonic window
    strong_min_regions: int = 3         # "whole body": this many rhythmic regions ...
    strong_min_freq_hz: float = 1.8     # ... at this rate or faster (coughing is 1-2 Hz)
    warn_s: float = 2.0                 # clonic condition sustained this long: WARNING
    alarm_strong_s: float = 5.0         # strong (bilateral, whole-body, fast) clonic: ALARM
    alarm_weak_s: float = 12.0          # any clonic condition (e.g. late slow clonus, one side): ALARM
    hyper_min_mps: float = 0.12         # mean surface speed of violent thrashing
    hyper_min_regions: int = 3          # thrashing involves most of the body
    hyper_min_reversals_hz: float = 0.6  # repeated direction changes (one roll-over reverses ~once)
    hyper_warn_s: float = 3.0
    hyper_alarm_s: float = 8.0
    tonic_min_m: float = 0.03           # torso risen this far above its pre-event baseline ...
    tonic_max_m: float = 0.25           # ... but not this far (sitting up, standing)
    tonic_max_mps: float = 0.15         # stiffening is slow; faster is a movement, not tone
    tonic_boost_window_s: float = 30.0  # a tonic phase this recent shortens the clonic alarm ...
    tonic_boost_factor: float = 0.7     # ... to this fraction of its duration
    upright_m: float = 0.55             # body higher than this: sitting up, standing or a caregiver
    move_mps: float = 0.02              # "moving" for the alarm's auto-clear

    def validate(self):
        """Raise ValueError naming the first nonsensical field."""
        for name, val in self.__dict__.items():
            if not val >= 0:
                raise ValueError(f"`{name}` must be >= 0, got {val!r}")
        if self.alarm_strong_s < self.warn_s or self.alarm_weak_s < self.alarm_strong_s:
            raise ValueError("durations must satisfy warn_s <= alarm_strong_s <= alarm_weak_s, got "
                             f"{self.warn_s}, {self.alarm_strong_s}, {self.alarm_weak_s}")
        if self.hyper_alarm_s < self.hyper_warn_s:
            raise ValueError(f"`hyper_alarm_s` ({self.hyper_alarm_s}) must be >= `hyper_warn_s` "
                             f"({self.hyper_warn_s})")
        return self


def _finite(x, default=0.0):
    return x if x == x else default   # NaN -> default


def conditions(f, cfg, upright=False):
    """Per-window conditions (booleans) from one window's features.

    Parameters
    ----------
    f : dict
        Output of `appliance.detect.features.window_features`.
    cfg : ClassifierConfig
    upright : bool
        The body (or something) stands higher than ``cfg.upright_m``: sitting up, a caregiver.

    Returns
    -------
    dict of str -> bool
        ``clonic`` (rhythmic, multi-region, in band, intense enough), ``strong`` (clonic and whole-body,
        bilateral and fast), ``hyper`` (violent irregular multi-region thrashing), ``convulsive`` (clonic
        or hyper: carries the seizure's duration), ``tonic`` (torso held
        risen, slow), ``moving``.
    """
    rhythmic = f["rhythmicity"] >= cfg.rhythm_min
    clonic = (rhythmic and f["n_rhythmic"] >= cfg.clonic_min_regions
              and f["band_rms_mps"] >= cfg.clonic_min_band_mps and not upright)
    strong = (clonic and f["bilateral"] == 1 and f["n_rhythmic"] >= cfg.strong_min_regions
              and f["freq_hz"] >= cfg.strong_min_freq_hz)
    hyper = (f["motion_mps"] >= cfg.hyper_min_mps and f["n_active"] >= cfg.hyper_min_regions
             and f["reversals_hz"] >= cfg.hyper_min_reversals_hz and not upright)
    torso = _finite(f["torso_elevation_m"], -1.0)
    tonic = (cfg.tonic_min_m <= torso <= cfg.tonic_max_m and f["motion_mps"] <= cfg.tonic_max_mps
             and not upright)
    moving = f["motion_mps"] >= cfg.move_mps or f["band_rms_mps"] >= cfg.min_active_mps
    return {"clonic": clonic, "strong": strong, "hyper": hyper, "convulsive": clonic or hyper,
            "tonic": tonic, "moving": moving}


def decide(f, sustained, cfg, since_tonic_s=float("inf")):
    """Level, kind, confidence and fired features from how long each condition has held.

    Parameters
    ----------
    f : dict
        This window's features.
    sustained : dict of str -> float
        Seconds each condition of `conditions` has held (0 when it does not hold now).
    cfg : ClassifierConfig
    since_tonic_s : float
        Seconds since a tonic phase last held (inf: none seen); a recent one shortens the clonic alarm.

    Returns
    -------
    (str, str | None, float, tuple of str)
        ``level`` in ``none|warning|alarm``; ``kind`` in `KINDS` or None; ``confidence`` 0..1 (0 when
        level is none); ``fired``: the names of the conditions and features behind the decision.
    """
    clon, strong, hyp = sustained.get("clonic", 0.0), sustained.get("strong", 0.0), sustained.get("hyper", 0.0)
    conv = sustained.get("convulsive", max(clon, hyp))
    boost = cfg.tonic_boost_factor if since_tonic_s <= cfg.tonic_boost_window_s else 1.0
    a_strong, a_weak = cfg.alarm_strong_s * boost, cfg.alarm_weak_s * boost

    # The convulsive condition (clonic OR hypermotor) carries the duration: a seizure whose rhythm
    # aliases or breaks up for a few windows keeps counting instead of starting over.
    level, kind, fired = "none", None, []
    if conv > 0:
        alarm = strong >= a_strong or hyp >= cfg.hyper_alarm_s or conv >= a_weak
        level = "alarm" if alarm else "warning" if conv >= cfg.warn_s else "none"
        if hyp > 0 and (strong < a_strong or hyp > clon):
            kind, fired = "hypermotor", ["motion_mps", "n_active", "reversals_hz"]
        else:
            kind = "tonic-clonic" if boost < 1.0 else "clonic"
            fired = ["rhythmicity", "n_rhythmic", "band_rms_mps"]
            if strong > 0:
                fired += ["bilateral", "freq_hz"]
        if boost < 1.0:
            fired.append("tonic_phase")
    if level == "none":
        return "none", None, 0.0, ()
    fired.append("duration_s")

    # Confidence: the mean of sub-scores in 0..1, each saying how far past its threshold a feature is.
    if kind == "hypermotor":
        parts = [min(1.0, f["motion_mps"] / (2 * cfg.hyper_min_mps)), min(1.0, f["n_active"] / 6.0),
                 min(1.0, conv / (2 * cfg.hyper_alarm_s))]
    else:
        parts = [min(1.0, f["rhythmicity"]), min(1.0, f["n_rhythmic"] / 4.0), float(f["bilateral"]),
                 min(1.0, f["band_rms_mps"] / (3 * cfg.clonic_min_band_mps)), min(1.0, conv / (2 * a_weak))]
        if boost < 1.0:
            parts.append(1.0)
    conf = sum(parts) / len(parts)
    return level, kind, round(float(conf), 3), tuple(fired)
