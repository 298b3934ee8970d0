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

import math
from dataclasses import dataclass

KINDS = ("tonic-clonic", "clonic", "hypermotor")


@dataclass(frozen=True)
class ClassifierConfig:
    """Thresholds of the rules (units in the names); defaults justified in docs/detector.md."""

    min_active_mps: float = 0.015       # band RMS speed from which a region takes part (absolute) ...
    floor_ratio: float = 2.0            # ... and relative to its own quiet-sleep noise floor
    rhythm_min: float = 0.45            # pooled autocorrelation peak that counts as rhythmic
    snr_min: float = 2.0                # pooled band RMS over the pooled noise floor (multi-region)
    single_snr_min: float = 2.2         # one region's band RMS over its floor (one-limb path)
    clonic_min_regions: int = 2         # rhythmic regions of the multi-region path (scratching: one) ...
    extent_min: float = 0.5             # ... and at least this share of the regions the body covers
    clonic_min_band_mps: float = 0.03   # pooled band RMS speed of a clonic window
    strong_min_freq_hz: float = 2.2     # bilateral rhythm this fast is the strong path (coughing: 1-2 Hz) ...
    strong_snr_min: float = 3.0         # ... and this far above the noise
    warn_s: float = 2.0                 # any convulsive condition sustained this long: WARNING
    alarm_strong_s: float = 4.0         # bilateral, fast, multi-region rhythm: ALARM
    alarm_multi_s: float = 10.0         # multi-region rhythm (one side, or slow)
    alarm_single_s: float = 20.0        # one region only: longer than any scratching fit (<= 15 s)
    hyper_min_mps: float = 0.08         # mean surface speed of violent thrashing (absolute) ...
    hyper_floor_ratio: float = 3.0      # ... and relative to the quiet motion floor
    hyper_min_regions: int = 3          # thrashing involves most of the body
    hyper_warn_s: float = 3.0
    hyper_alarm_s: float = 8.0          # longer than any roll-over (<= 6 s)
    tonic_min_m: float = 0.01           # torso (region mean) risen this far above its baseline ...
    tonic_max_m: float = 0.25           # ... but not this far (sitting up, standing)
    tonic_max_mps: float = 0.15         # stiffening is slow; faster is a movement, not tone
    tonic_min_s: float = 4.0            # ... for this long: a tonic phase
    tonic_window_s: float = 30.0        # a tonic phase this recent makes a clonic alarm 'tonic-clonic'
    tonic_boost_factor: float = 1.0     # and scales the rhythmic paths' durations (1: not at all; the
    #                                     simulated tonic rise is ~1 cm of region mean, too weak to trust)
    upright_rise_m: float = 0.30        # body top this far above its lying baseline: reported, never a veto
    lying_max_m: float = 0.60           # the lying baseline learns only from body tops below this
    beside_max_m2: float = 0.08         # someone this large standing beside the bed: a caregiver
    active_min_mps: float = 0.03        # sustained vigorous motion: mean surface speed (absolute) ...
    active_floor_ratio: float = 3.0     # ... and relative to the quiet motion floor ...
    active_min_regions: int = 2         # ... in this many regions ...
    alarm_active_s: float = 25.0        # ... for this long: ALARM (longer than any normal sleep movement)
    power_ratio_min: float = 6.0        # band power over 10 s this far above its quiet floor (pooled) ...
    power_min_regions: int = 2          # ... and in this many regions each ...
    power_snr_min: float = 1.3          # ... while the last 4 s are this far above the floor ...
    power_balance_min: float = 0.3      # ... and the motion fills both halves of the 10 s (not one burst) ...
    alarm_power_s: float = 12.0         # ... for this long: ALARM
    move_mps: float = 0.02              # "moving" for the alarm's auto-clear (and 2x the motion floor)

    def validate(self):
        """Raise ValueError naming the first nonsensical field."""
        for name, val in self.__dict__.items():
            if not val >= 0:
                raise ValueError(f"`{name}` must be >= 0, got {val!r}")
        if not self.warn_s <= self.alarm_strong_s <= self.alarm_multi_s <= self.alarm_single_s:
            raise ValueError("durations must satisfy warn_s <= alarm_strong_s <= alarm_multi_s <= alarm_single_s,"
                             f" got {self.warn_s}, {self.alarm_strong_s}, {self.alarm_multi_s}, {self.alarm_single_s}")
        if self.hyper_alarm_s < self.hyper_warn_s:
            raise ValueError(f"`hyper_alarm_s` ({self.hyper_alarm_s}) must be >= `hyper_warn_s` "
                             f"({self.hyper_warn_s})")
        return self


def _finite(x, default=0.0):
    return default if math.isnan(x) else x


def conditions(f, cfg, upright=False, caregiver=None):
    """Per-window conditions (booleans) from one window's features.

    Parameters
    ----------
    f : dict
        Output of `appliance.detect.features.window_features` (+ ``motion_floor_mps``).
    cfg : ClassifierConfig
    upright : bool
        Someone else is there (`caregiver`); kept as the positional name of older callers.
    caregiver : bool or None
        A second person stands beside the bed (outside the mattress footprint, `beside_area_m2`): they are
        there and will see a seizure, and their arms over the bed move the body mask. The patient's own
        body rising (sitting up, kneeling, thrashing up off the mattress: hypermotor seizures do) is never a
        veto. None: `upright`.

    Returns
    -------
    dict of str -> bool
        ``single`` (rhythmic motion well above the noise in at least one region), ``clonic`` (rhythmic,
        bilateral, in >= 2 regions and half the body), ``strong`` (clonic and fast), ``hyper`` (violent multi-region
        thrashing), ``convulsive`` (any of those: carries the seizure's duration), ``tonic`` (torso held
        risen, slow), ``moving``.
    """
    upright = upright if caregiver is None else caregiver
    snr = f.get("snr", float("nan"))
    peak = f.get("peak_snr", float("nan"))
    loud = snr >= cfg.snr_min if not math.isnan(snr) else f["band_rms_mps"] >= 2 * cfg.clonic_min_band_mps
    rhythmic = f["rhythmicity"] >= cfg.rhythm_min and f["band_rms_mps"] >= cfg.clonic_min_band_mps \
        and not upright
    single = rhythmic and f["n_rhythmic"] >= 1 and (peak >= cfg.single_snr_min if not math.isnan(peak) else loud)
    nb = max(1, f.get("n_body_regions", 6))
    # Extent relative to the visible body: a whole-body clonus moves most of the regions the body covers,
    # a scratching arm one or two of six (a person on their side, or under a blanket, may cover only 3).
    extent = f["n_rhythmic"] / nb >= cfg.extent_min
    # The clonic phase is bilateral; rhythm on one side only (a coughing torso seen from the side, a
    # scratching arm, a focal seizure) has only the one-region path.
    clonic = rhythmic and f["n_rhythmic"] >= cfg.clonic_min_regions and loud and extent and f["bilateral"] == 1
    strong = clonic and f["freq_hz"] >= cfg.strong_min_freq_hz and (math.isnan(snr) or snr >= cfg.strong_snr_min)
    mfloor = f.get("motion_floor_mps", float("nan"))
    mfloor = 0.0 if math.isnan(mfloor) else mfloor
    hyper = (f["motion_mps"] >= max(cfg.hyper_min_mps, cfg.hyper_floor_ratio * mfloor)
             and f.get("n_moving", f["n_active"]) >= cfg.hyper_min_regions and not upright)
    torso = _finite(f["torso_elevation_m"], -1.0)
    tonic = (cfg.tonic_min_m <= torso <= cfg.tonic_max_m and f["motion_mps"] <= cfg.tonic_max_mps
             and not upright)
    moving = f["motion_mps"] >= max(cfg.move_mps, 2.0 * mfloor) or (not math.isnan(snr) and snr >= cfg.snr_min)
    # Sustained vigorous motion of several regions, far above the noise, whatever its rhythm: a seizure
    # the rhythm and thrashing paths mis-read (a clonus seen in one region, an aliased rhythm at 5 fps, a
    # child thrashing slower than an adult) still alarms once it has lasted longer than any normal sleep
    # movement (`alarm_active_s`).
    active = (f["motion_mps"] >= max(cfg.active_min_mps, cfg.active_floor_ratio * mfloor)
              and f.get("n_moving", f["n_active"]) >= cfg.active_min_regions and not upright)
    # Band power over a longer window against its own quiet floor (a Kalitzin-style detector made
    # noise-adaptive): a rhythm buried in depth flicker within 4 s stands out over 10 s.
    pr = f.get("power_ratio", float("nan"))
    power = (not math.isnan(pr) and pr >= cfg.power_ratio_min and f.get("n_power", 0) >= cfg.power_min_regions
             and not upright)
    # ... while this 4 s window still holds band motion above the floor (a single movement's burst fills the
    # 10 s window for 10 s after it ended; a rhythm goes on).
    power = power and not math.isnan(snr) and snr >= cfg.power_snr_min \
        and f.get("power_balance", 1.0) >= cfg.power_balance_min
    # Tone without rhythm: a torso held risen while no rhythmic or thrashing condition holds (during the
    # clonic phase the torso bounces, which is not a tonic phase).
    tonic = tonic and not (single or clonic or hyper)
    return {"single": single, "clonic": clonic, "strong": strong, "hyper": hyper,
            "convulsive": single or clonic or hyper, "tonic": tonic, "moving": moving, "active": active,
            "power": power}


def evidence_rate(cond, cfg, boost=1.0):
    """How fast this window's conditions move the alarm evidence (1 = ALARM), per second.

    Each path's rate is the inverse of the time it alone needs to alarm: the weaker the evidence, the
    longer it must last. A seizure whose windows alternate between paths (strong, multi-region, one
    region, thrashing) keeps accumulating instead of starting over on each path.
    """
    rate = 0.0
    if cond.get("strong"):
        rate = max(rate, 1.0 / (cfg.alarm_strong_s * boost))
    if cond.get("clonic"):
        rate = max(rate, 1.0 / (cfg.alarm_multi_s * boost))
    if cond.get("single"):
        rate = max(rate, 1.0 / (cfg.alarm_single_s * boost))
    if cond.get("hyper"):
        rate = max(rate, 1.0 / cfg.hyper_alarm_s)
    if cond.get("active"):
        rate = max(rate, 1.0 / cfg.alarm_active_s)
    if cond.get("power"):
        rate = max(rate, 1.0 / cfg.alarm_power_s)
    return rate


def decide(f, sustained, cfg, since_tonic_s=float("inf"), evidence=0.0):
    """Level, kind, confidence and fired features from how long each condition has held.

    Parameters
    ----------
    f : dict
        This window's features.
    sustained : dict of str -> float
        Seconds each condition of `conditions` has held (leaky; 0 when it lapsed too long).
    cfg : ClassifierConfig
    since_tonic_s : float
        Seconds since a tonic phase last held (inf: none seen); a recent one names the kind tonic-clonic.
    evidence : float
        Accumulated `evidence_rate` (>= 1: ALARM).

    Returns
    -------
    (str, str | None, float, tuple of str)
        ``level`` in ``none|warning|alarm``; ``kind`` in `KINDS` or None; ``confidence`` 0..1 (0 when
        level is none); ``fired``: the names of the conditions and features behind the decision.
    """
    g = sustained.get
    single, clon, strong, hyp, conv = g("single", 0.0), g("clonic", 0.0), g("strong", 0.0), g("hyper", 0.0), \
        g("convulsive", 0.0)
    act = g("active", 0.0)
    tonic = since_tonic_s <= cfg.tonic_window_s
    if conv <= 0 and evidence <= 0:
        return "none", None, 0.0, ()
    level = "alarm" if evidence >= 1.0 else "warning" if conv >= cfg.warn_s else "none"
    if level == "none":
        return "none", None, 0.0, ()
    # Rhythm-led unless thrashing clearly dominated: clonic jerks are intense enough to satisfy the
    # thrashing condition too, but thrashing is rarely rhythmic for long.
    if max(single, clon) * 2.0 >= max(hyp, act):
        kind = "tonic-clonic" if tonic else "clonic"
        fired = ["rhythmicity", "freq_hz", "n_rhythmic", "snr" if clon > 0 else "peak_snr"]
        if strong > 0:
            fired.append("bilateral")
    else:
        kind, fired = "hypermotor", ["motion_mps", "n_moving"]
        if hyp <= 0:
            fired.append("path:active")
    if tonic:
        fired.append("tonic_phase")
    fired += [f"path:{p}" for p, v in (("strong", strong), ("clonic", clon), ("single", single), ("hyper", hyp))
              if v > 0] + ["duration_s"]

    # Confidence: the mean of sub-scores in 0..1, each saying how far past its threshold a feature is.
    snr = _finite(f.get("snr", float("nan")), 0.0)
    if kind == "hypermotor":
        parts = [min(1.0, f["motion_mps"] / (2 * cfg.hyper_min_mps)), min(1.0, f["n_active"] / 6.0),
                 min(1.0, conv / (2 * cfg.hyper_alarm_s))]
    else:
        parts = [min(1.0, f["rhythmicity"]), min(1.0, f["n_rhythmic"] / 3.0), float(f["bilateral"]),
                 min(1.0, snr / (2 * cfg.snr_min)), min(1.0, conv / (2 * cfg.alarm_multi_s))]
        if tonic:
            parts.append(1.0)
    conf = sum(parts) / len(parts)
    return level, kind, round(float(conf), 3), tuple(fired)
