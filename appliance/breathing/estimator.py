"""Breathing rate and amplitude from the torso's vertical motion: samples in, one `BreathEstimate` a second out.

Input: every sample the seizure detector analyses (`appliance.core.FrameSignals` of depth frames, or the
motion channel's camera-rate samples, which have the same fields), at any rate from 5 to 30 per second with
irregular timestamps. Each region's signed vertical speed (`region_vz`) is integrated into a displacement and
sampled on a 5 Hz grid (the band's top, 1.2 Hz, is well below its 2.5 Hz Nyquist).

Once a second, over the last `window_s` of still, valid, occupied grid samples:

- each region's displacement is band-passed to 0.1-1.2 Hz (zero phase, so the breaths' times are not delayed);
- the regions' power spectra are summed and their peak gives the rate; the regions' complex amplitudes at the
  peak give each region's weight and sign (chest and abdomen may move in opposite phase; regions without the
  rhythm get ~0), and their weighted sum is the torso signal, in mm of the strongest region;
- quality = how much of the torso signal's band power lies at the peak (a breathing rhythm is one line,
  depth noise and flicker spread over the band);
- breaths = rises (trough to next peak) of the torso signal of at least a share of the established breath
  size; the amplitude is the median rise of the window, `last_breath_t` the peak of the latest breath.

The torso map (the region weights) and the established breath size are kept from the last windows of good
quality, so that when breathing stops (no rhythm left to find the torso by) the machine still knows where to
look and how large a breath was. No threads, no I/O, no clock of its own.
"""

import dataclasses
import math

import numpy as np

from ..vocab import N_REGIONS

QUALITY_OK = 0.5
REASONS = ("moving", "out-of-bed", "torso-not-seen", "too-weak", "warming-up", "invalid-frames")


@dataclasses.dataclass(frozen=True)
class BreathEstimate:
    """One second's breathing figures (see the module docstring and docs/breathing.md).

    t : s, pipeline time (end of the window). rate_bpm : breaths/min or None. amp_mm : median peak-to-trough
    torso rise, mm, or None. quality : 0-1 (ok from `QUALITY_OK`). reason : why there is no (or a poor)
    estimate, one of `REASONS`, None when the quality is ok. breathing : a breath seen in the last
    `breath_gap_s`; None when it cannot be judged (moving, out of bed, invalid frames, no torso map yet).
    last_breath_t : s, the latest breath's peak in the current still stretch, or the stretch's start when none
    was seen there yet (what the apnoea watch counts from); None when `breathing` is None.
    """

    t: float
    rate_bpm: float | None
    amp_mm: float | None
    quality: float
    reason: str | None
    breathing: bool | None
    last_breath_t: float | None = None

    def as_dict(self):
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class BreathConfig:
    """Parameters of the estimator (docs/breathing.md explains each choice)."""

    fs: float = 5.0                 # grid rate, Hz
    window_s: float = 30.0          # >= 3 breaths at 6/min; short enough to follow a minute-scale change
    band_lo_hz: float = 0.1
    band_hi_hz: float = 1.2
    min_still_s: float = 12.0       # still stretch needed for a rate (2 breaths at 10/min)
    judge_after_s: float = 6.0      # still stretch needed to judge `breathing`
    max_gap_s: float = 1.0          # a longer hole in the samples restarts the stretch
    moving_mps: float = 0.005       # the last second's median body speed above max(this, moving_factor x
    moving_factor: float = 3.0      # floor) is movement, the floor being the median of the last still minute
    moving_hold_s: float = 2.0      # the stretch starts this long after the movement ended (settling)
    min_region_m2: float = 0.02     # a region with less body than this is not used
    min_body_m2: float = 0.06       # body area from which someone is in bed for breathing (see `update`)
    breath_gap_s: float = 10.0      # no breath for this long: `breathing` False
    breath_share: float = 0.2       # a breath rises at least this share of the established breath size ...
    breath_floor_mm: float = 0.05   # a window teaches the breath size only when its breaths are this large
    ref_share: float = 0.5          # a good window teaches the breath size when its breaths are this share of it
    ref_breaths: int = 15           # the breath size is the median of this many last breaths of good windows
    ref_min_breaths: int = 5        # ... established (the share rule applies) from this many
    ref_memory_s: float = 600.0     # how long the torso map and breath size are kept without good windows
    conc_lo: float = 0.35           # band-power concentration at the peak mapped to quality 0 ...
    conc_hi: float = 0.65           # ... and to quality 1
    noise_s: float = 20.0           # the signal and noise RMS are taken over the last this long
    snr_lo: float = 1.5             # torso RMS over the rhythm-free regions' RMS mapped to quality 0 ...
    snr_hi: float = 3.0             # ... and to quality 1 (times the concentration's)
    noise_rise: float = 3.5         # a breath rises at least this many noise RMS
    judge_rise: float = 4.0         # no breath counts as no breathing only if a normal breath is this many



# scipy.signal.butter(2, [0.1, 1.2], btype="band", fs=5.0, output="sos"): the default band at the default grid,
# written out because importing scipy.signal costs the daemon ~70 MB of RSS for one filter design
# (bench/breathing_cost.py; tests/test_breathing.py checks these against scipy).
DEFAULT_SOS = np.array([[0.23976965909375933, 0.47953931818751866, 0.23976965909375933,
                         1.0, -0.1493818444044822, 0.21447627868929386],
                        [1.0, -2.0, 1.0, 1.0, -1.82395757803369, 0.8403357005249195]])


def _bandpass(cfg):
    if (cfg.fs, cfg.band_lo_hz, cfg.band_hi_hz) == (5.0, 0.1, 1.2):
        return DEFAULT_SOS
    from scipy.signal import butter  # another band or grid: designed once, at construction
    return butter(2, [cfg.band_lo_hz, cfg.band_hi_hz], btype="band", fs=cfg.fs, output="sos")


def _sos_zi(sos):
    """Steady-state initial conditions of each section for a unit step (as scipy.signal.sosfilt_zi)."""
    zi = np.zeros((len(sos), 2))
    scale = 1.0
    for k, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        # Transposed direct form II: z1 = b1 x - a1 y + z2, z2 = b2 x - a2 y, at y = gain x in steady state.
        g = (b0 + b1 + b2) / (1.0 + a1 + a2)
        z2 = b2 - a2 * g
        z1 = b1 - a1 * g + z2
        zi[k] = scale * np.array([z1, z2])
        scale *= g
    return zi


def _sosfilt(sos, x, zi):
    """Filter columns of x (n, m) by the sections, from states zi (sections, 2, m)."""
    y = x.copy()
    for k, (b0, b1, b2, _, a1, a2) in enumerate(sos):
        z1, z2 = zi[k, 0].copy(), zi[k, 1].copy()
        col = y
        out = np.empty_like(col)
        for i in range(len(col)):
            xi = col[i]
            yi = b0 * xi + z1
            z1 = b1 * xi - a1 * yi + z2
            z2 = b2 * xi - a2 * yi
            out[i] = yi
        y = out
    return y


def filtfilt(sos, zi, x, padlen):
    """Zero-phase filtering of the columns of x (n, m) with odd extension (as scipy.signal.sosfiltfilt)."""
    padlen = min(padlen, len(x) - 1)
    if padlen > 0:
        x = np.concatenate([2 * x[0] - x[padlen:0:-1], x, 2 * x[-1] - x[-2:-padlen - 2:-1]])
    y = _sosfilt(sos, x, zi[:, :, None] * x[0][None, None, :])
    y = y[::-1]
    y = _sosfilt(sos, y, zi[:, :, None] * y[0][None, None, :])[::-1]
    return y[padlen:len(y) - padlen] if padlen > 0 else y


class BreathingEstimator:
    """Feed `update(sample)` every analysed sample in time order; it returns a `BreathEstimate` once a second."""

    def __init__(self, config=None):
        c = self.cfg = config or BreathConfig()
        if not 2.5 * c.band_hi_hz <= c.fs <= 50.0:
            raise ValueError(f"`fs` must be in [{2.5 * c.band_hi_hz}, 50] Hz, got {c.fs}")
        if not 0 < c.band_lo_hz < c.band_hi_hz:
            raise ValueError(f"band must satisfy 0 < lo < hi, got {c.band_lo_hz}, {c.band_hi_hz}")
        self._sos = _bandpass(c)
        self._zi = _sos_zi(self._sos)
        self._n = round(c.window_s * c.fs)
        self._nfft = 512
        while self._nfft < 4 * self._n:
            self._nfft *= 2
        self._freqs = np.fft.rfftfreq(self._nfft, 1.0 / c.fs)
        self._band = (self._freqs >= c.band_lo_hz) & (self._freqs <= c.band_hi_hz)
        self._hann = {}
        # Grid ring (newest last once unrolled): displacement per region, and whether the sample is usable.
        self._x = np.zeros((self._n, N_REGIONS))
        self._area = np.zeros((self._n, N_REGIONS))
        self._gt = np.full(self._n, -np.inf)
        self._pos = 0
        self._disp = np.zeros(N_REGIONS)     # integrated displacement, m
        self._prev_t = None
        self._good_t = None                  # the last good sample's time
        self._prev_disp = None
        self._next_g = None
        self._next_emit = None
        self._motion = []                    # body speeds since the last grid sample
        self._mot_hist = np.full(int(60 * c.fs), np.nan)   # a minute of grid body speeds (floor)
        self._mot_pos = 0
        self._still_since = None             # start of the current still, valid, occupied stretch (s)
        self._moving_until = -math.inf
        self._recent = []                    # the last second's grid body speeds
        self._bad = None                     # why the stretch is broken now (reason), None when usable
        self._weights = None                 # (6,) torso map of the last good window
        self._ref_rise = None                # established breath size, m: median of `_taught`
        self._taught = []                    # (peak time, rise m) of the last breaths of good windows
        self._ref_t = -math.inf
        self._ref_rate = None                # breaths/min of the last good window
        self._last_breath = None
        self.last = None
        self.figures = {}        # the latest window's concentration and SNR (bench diagnostics)

    # ------------------------------------------------------------------------------------- per sample

    def update(self, s):
        """Take one sample (FrameSignals-like); return a `BreathEstimate` when a second has passed, else None."""
        c = self.cfg
        t = float(s.t)
        if self._next_emit is None:
            self._next_emit = math.floor(t) + 1.0
            self._next_g = t
        valid = bool(getattr(s, "valid", True))
        area = np.asarray(getattr(s, "region_area", np.ones(N_REGIONS)), dtype=np.float64)
        # In bed: the core's occupancy, or a body smaller than its threshold (a child, a body half under a
        # duvet the depth flattens): breathing needs a torso, not a grown-up's footprint.
        occupied = bool(getattr(s, "occupied", True)) or float(np.nansum(area)) >= c.min_body_m2
        vz = np.asarray(s.region_vz, dtype=np.float64)
        bad = None
        if not valid:
            bad = "invalid-frames"
        elif not occupied:
            bad = "out-of-bed"
        elif not np.isfinite(vz).all():
            bad = "invalid-frames"
        good = bad is None
        if good:
            m = float(getattr(s, "motion_mps", 0.0))
            if math.isfinite(m):
                self._motion.append(m)
            gap = self._good_t is None or t - self._good_t > c.max_gap_s
            if self._bad is not None or gap or self._prev_t is None:
                self._restart(t)
            else:
                # This sample's speed is its change since the previous sample (of any kind): a bridged bad
                # sample's share of the motion is lost, not counted twice.
                self._disp = self._disp + vz * (t - self._prev_t)
            self._good_t = t
            self._bad = None
        elif self._bad is None and self._good_t is not None and t - self._good_t <= c.max_gap_s:
            pass   # a glitch frame, a flicker of the body mask: bridged like a dropped frame
        else:
            self._bad = bad
            self._still_since = None
        # Grid samples up to t (linear interpolation of the displacement between samples).
        while self._next_g <= t:
            g = self._next_g
            if good and self._prev_disp is not None and t > self._prev_t:
                w = (g - self._prev_t) / (t - self._prev_t)
                x = self._prev_disp + (self._disp - self._prev_disp) * min(max(w, 0.0), 1.0)
            else:
                x = self._disp
            self._grid(g, x, area, self._bad is None)
            self._next_g = g + 1.0 / c.fs
        self._prev_t = t
        self._prev_disp = self._disp.copy() if good else None
        if t >= self._next_emit:
            self._next_emit = math.floor(t) + 1.0
            self.last = self._estimate(t)
            return self.last
        return None

    def _restart(self, t):
        self._disp = np.zeros(N_REGIONS)
        self._still_since = t
        self._prev_disp = None

    def _grid(self, g, x, area, usable):
        c = self.cfg
        mot = max(self._motion) if self._motion else math.nan
        self._motion = []
        if usable and math.isfinite(mot):
            floor = np.nanmedian(self._mot_hist) if np.isfinite(self._mot_hist).any() else math.nan
            lim = max(c.moving_mps, c.moving_factor * floor) if math.isfinite(floor) else c.moving_mps * 2
            # The median of the last second: one frame's spike (a flicker of the body's outline) is no
            # movement, a seizure's sustained motion is, even where its mean body speed is small.
            self._recent.append(mot)
            del self._recent[:-max(1, round(c.fs))]
            if float(np.median(self._recent)) > lim:
                self._moving_until = g + c.moving_hold_s
                self._still_since = None
            else:
                self._mot_hist[self._mot_pos] = mot
                self._mot_pos = (self._mot_pos + 1) % len(self._mot_hist)
        if not usable:
            return
        if g < self._moving_until:
            self._still_since = None
            return
        if self._still_since is None:
            self._still_since = g
            self._disp = np.zeros(N_REGIONS)
            x = self._disp
        self._x[self._pos] = x
        self._area[self._pos] = area
        self._gt[self._pos] = g
        self._pos = (self._pos + 1) % self._n

    # --------------------------------------------------------------------------------- once a second

    def _estimate(self, t):
        c = self.cfg
        if self._bad is not None:
            return BreathEstimate(t, None, None, 0.0, self._bad, None)
        if t < self._moving_until or self._still_since is None:
            return BreathEstimate(t, None, None, 0.0, "moving", None)
        order = np.r_[self._pos:self._n, 0:self._pos]
        gt = self._gt[order]
        keep = gt >= self._still_since - 1e-9
        n = int(np.count_nonzero(keep))
        span = n / c.fs
        if span < c.judge_after_s:
            return BreathEstimate(t, None, None, 0.0, "warming-up", None)
        x = self._x[order][keep]
        area = np.median(self._area[order][keep], axis=0)
        regions = area >= c.min_region_m2
        if not regions.any():
            return BreathEstimate(t, None, None, 0.0, "torso-not-seen", None)
        x = x - x.mean(axis=0)
        y = filtfilt(self._sos, self._zi, x, 3 * (2 * len(self._sos) + 1))
        y[:, ~regions] = 0.0
        rate = amp = None
        quality = 0.0
        fresh = t - self._ref_t <= c.ref_memory_s
        weights = self._weights if fresh else None
        tail = y[-int(c.noise_s * c.fs):]
        rms = np.sqrt(np.mean(tail * tail, axis=0))
        if span >= c.min_still_s:
            win = self._hann.get(n)
            if win is None:
                win = self._hann[n] = np.hanning(n)
            spec = np.fft.rfft(y * win[:, None], n=self._nfft, axis=0)
            power = (spec.real ** 2 + spec.imag ** 2)
            pb = power.sum(axis=1)
            pb[~self._band] = 0.0
            if pb.sum() > 0:
                k = int(np.argmax(pb))
                a = spec[k]
                ref = int(np.argmax(np.abs(a)))
                w = (a * np.conj(a[ref])).real / max(abs(a[ref]) ** 2, 1e-30)
                w[~regions] = 0.0
                z = y @ w / max(float(w @ w), 1e-12)
                zs = np.fft.rfft(z * win, n=self._nfft)
                zp = zs.real ** 2 + zs.imag ** 2
                f0 = self._peak(pb, k)
                half = max(0.03, 0.12 * f0)
                near = self._band & (np.abs(self._freqs - f0) <= half)
                conc = zp[near].sum() / max(zp[self._band].sum(), 1e-30)
                snr = _rms(z[-len(tail):]) / max(self._noise(rms, w, regions), 1e-12)
                quality = float(np.clip((conc - c.conc_lo) / (c.conc_hi - c.conc_lo), 0.0, 1.0)
                                * np.clip((snr - c.snr_lo) / (c.snr_hi - c.snr_lo), 0.0, 1.0))
                rate = 60.0 * f0
                self.figures = {"concentration": float(conc), "snr": float(snr)}
                rises = _rises(z)
                if len(rises):
                    rise = float(np.median(rises[:, 0]))
                    # The zero-phase band-pass shrinks a breath by its gain at the rate (near the band's edges).
                    amp = rise / max(self._gain(f0), 0.2)
                    # Only breaths of about the established size teach the torso map and the size: a run of
                    # small rhythmic noise after breathing stopped must not shrink the size it is judged by.
                    established = fresh and len(self._taught) >= c.ref_min_breaths
                    if quality >= QUALITY_OK and amp >= c.breath_floor_mm * 1e-3 and (
                            not established or rise >= c.ref_share * self._ref_rise):
                        weights = w
                        self._weights = w
                        self._ref_t = t
                        self._ref_rate = rate
                        self._teach(rises, t - (n - 1) / c.fs, fresh)
        # Breaths, with the torso map of the last good window (this one's when it is good).
        breathing = last = None
        if weights is not None and self._ref_rise is not None:
            z = y @ weights / max(float(weights @ weights), 1e-12)
            noise = self._noise(rms, weights, regions)
            # A breath rises well above the noise's own excursions, and by a share of the established size.
            thr = max(c.breath_share * self._ref_rise, c.noise_rise * noise)
            rises = _rises(z)
            t0 = t - (n - 1) / c.fs
            big = rises[rises[:, 0] >= thr] if len(rises) else rises
            # The latest breath of this still stretch (remembered once it left the window), else its start.
            found = t0 + float(big[-1, 1]) / c.fs if len(big) else None
            seen = [x for x in (found, self._last_breath) if x is not None and x >= self._still_since]
            last = max(seen) if seen else self._still_since
            self._last_breath = last
            # A slow breather's breaths are far apart: the gap allowed grows with the period last measured.
            gap = max(c.breath_gap_s, 1.6 * 60.0 / self._ref_rate) if self._ref_rate else c.breath_gap_s
            breathing = t - last < gap
            if not breathing and self._ref_rise < c.judge_rise * noise:
                # The noise here could hide a normal breath: no breath seen is no evidence of no breathing.
                breathing = last = None
        if quality >= QUALITY_OK:
            reason = None
        elif span < c.min_still_s:
            reason = "warming-up"
        else:
            reason = "too-weak"
        return BreathEstimate(t, None if rate is None else round(rate, 2),
                              None if amp is None else round(amp * 1e3, 2), round(quality, 3), reason, breathing,
                              last)

    def _teach(self, rises, t0, fresh):
        """Learn the breath size from a good window's breaths (rises, peak indices from t0).

        The size is the median of the last `ref_breaths` single breaths, each counted once (the window
        re-measures the breaths in its span, which replace what earlier windows said of them): one sigh,
        two to three times deeper, is one breath among them and cannot raise it, where a running mean of the
        window's median rise, fed every second from windows a sigh dominated (a short stretch after the sigh
        itself read as movement), learned the sigh.
        """
        c = self.cfg
        taught = [b for b in self._taught if b[0] < t0 - 0.5 / c.fs] if fresh else []
        taught += [(t0 + float(i) / c.fs, float(r)) for r, i in rises]
        self._taught = taught[-c.ref_breaths:]
        self._ref_rise = float(np.median([r for _, r in self._taught]))

    def _noise(self, rms, w, regions):
        """Noise of the torso signal: the band RMS of the regions without the rhythm, through the weights."""
        aw = np.abs(w)
        rest = regions & (aw < 0.5 * max(aw.max(), 1e-12))
        if not rest.any():
            return 0.0
        sigma = float(np.median(rms[rest]))
        return sigma / math.sqrt(max(float(w @ w), 1e-12))

    def _gain(self, f):
        """Gain of the zero-phase band-pass (the filter run forward and back) at frequency f Hz."""
        z = np.exp(-2j * math.pi * f / self.cfg.fs)
        h = 1.0 + 0j
        for b0, b1, b2, a0, a1, a2 in self._sos:
            h *= (b0 + b1 * z + b2 * z * z) / (a0 + a1 * z + a2 * z * z)
        return float(abs(h) ** 2)

    def _peak(self, p, k):
        """Frequency of the spectral peak at bin k, refined by a parabola through its neighbours."""
        if 0 < k < len(p) - 1:
            a, b, g = p[k - 1], p[k], p[k + 1]
            den = a - 2 * b + g
            d = 0.5 * (a - g) / den if den < 0 else 0.0
            return float(self._freqs[k] + np.clip(d, -0.5, 0.5) * (self._freqs[1] - self._freqs[0]))
        return float(self._freqs[k])


def _rms(v):
    return float(np.sqrt(np.mean(v * v))) if len(v) else 0.0


def _rises(z):
    """(n, 2): each rise of `z` from a trough to the next peak, and the peak's index (confirmed peaks only)."""
    d = np.diff(z)
    s = np.sign(d)
    s[s == 0] = 1
    turn = np.flatnonzero(s[1:] != s[:-1]) + 1   # indices of extrema of z
    if len(turn) < 2:
        return np.zeros((0, 2))
    vals = z[turn]
    peaks = s[turn - 1] > 0                       # rising into it: a peak
    out = []
    # A peak counts once the signal has fallen after it (a later trough): the filter's end of window makes
    # rises that the next second's window does not confirm.
    for i in range(1, len(turn) - 1):
        if peaks[i] and not peaks[i - 1] and vals[i] - vals[i + 1] >= 0.5 * (vals[i] - vals[i - 1]):
            out.append((vals[i] - vals[i - 1], turn[i]))
    return np.array(out, dtype=np.float64).reshape(-1, 2)
