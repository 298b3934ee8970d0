"""Windowed motion features over the gravity-aligned per-region signals (pure numpy, no state).

The detector front end (`appliance.detect.detector`) resamples every frame's signals onto a uniform grid
(``fs`` Hz) and calls `window_features` every hop on the last window. Everything here is O(window):
one real FFT of ``2N`` points per region.

Regions follow `appliance.core.FrameSignals`: a 3x2 grid over the bed, index ``2*i_len + i_side``, so
``i % 2`` is the side (left/right of the bed's long axis) and ``i // 2`` the row along the bed.
"""

import math

import numpy as np

from ..vocab import N_REGIONS

SIDE = np.arange(N_REGIONS) % 2
ROW = np.arange(N_REGIONS) // 2


def resolvable_band(input_fps, f_lo=1.0, f_hi=8.0, analysis_fs=16.0):
    """The part of the clonic band the input frame rate can resolve.

    Sampling at ``input_fps`` can represent frequencies below its Nyquist limit ``input_fps / 2``; we keep
    a 10 % margin because the simulated and real frame clocks jitter and interpolation attenuates the top
    of the band. Faster motion still shows as rhythm (aliased to a lower frequency), so detection keeps
    working above the band, but the reported frequency is then wrong -- the trace says which band holds.

    Parameters
    ----------
    input_fps : float
        Measured input frame rate, frames/s.
    f_lo, f_hi : float
        Clonic band of interest, Hz.
    analysis_fs : float
        Rate of the uniform analysis grid, Hz.

    Returns
    -------
    (float, float)
        ``(lo, hi)`` Hz with ``hi <= 0.45 * min(input_fps, analysis_fs)``; ``hi < lo`` never happens: the
        band is clipped to at least ``(lo, lo + 0.25)``.
    """
    if not input_fps > 0:
        raise ValueError(f"`input_fps` must be > 0, got {input_fps!r}")
    hi = min(f_hi, 0.45 * min(input_fps, analysis_fs))
    return (float(f_lo), float(max(hi, f_lo + 0.25)))


def _band_mask(nfft, fs, lo, hi):
    f = np.fft.rfftfreq(nfft, 1.0 / fs)
    return (f >= lo) & (f <= hi), f


def window_features(vz, height, motion, fs, band, height_baseline=None, min_active_mps=0.03, floor=None,
                    floor_ratio=2.5, rhythm_regions=None):
    """Features of one analysis window.

    Parameters
    ----------
    vz : ndarray (N, 6) float
        Signed mean vertical speed per region, m/s, on a uniform grid at ``fs``.
    height : ndarray (N, 6) float
        Mean height per region above the mattress, m (NaN where the region holds no body).
    motion : ndarray (N,) float
        Mean absolute vertical speed of the body surface, m/s.
    fs : float
        Grid rate, Hz.
    band : (float, float)
        Resolvable clonic band ``(lo, hi)`` Hz (see `resolvable_band`).
    height_baseline : ndarray (6,) float, optional
        Pre-event region heights, m; gives the tonic ``elevation_m`` features (NaN without).
    min_active_mps : float
        Band-limited RMS speed from which a region counts as moving in the band, m/s.
    floor : ndarray (6,) float, optional
        Each region's band-limited RMS speed in quiet sleep (the depth noise floor), m/s; a region is
        active only above ``floor_ratio * floor`` too, and ``snr`` is the pooled ratio to the floor.
    floor_ratio : float
        How far above its noise floor a region must move to count.
    rhythm_regions : ndarray (6,) bool, optional
        The regions whose signal can hold the band (None: all). With camera-rate flow, a region the flow
        cannot see carries the depth keyframes' speed, a staircase at keyframe rate: it says how much the
        region moves (``n_moving``, the noise floor) but no rhythm above the keyframes' Nyquist rate, so
        every rhythm and band feature treats it as silent, as if it held no motion.

    Returns
    -------
    dict of str -> float
        ``rhythmicity`` (0..1, autocorrelation peak of the band-passed motion, all regions pooled),
        ``freq_hz`` (dominant rhythm), ``band_ratio`` (share of motion power inside the band),
        ``band_rms_mps`` (pooled band-limited RMS speed), ``rms_mps`` (pooled RMS speed, all
        frequencies), ``motion_mps`` (window mean of the core's motion signal), ``n_active``,
        ``n_moving`` (regions moving above breathing at all, any frequency), ``n_rhythmic``,
        ``n_rows`` (rows along the bed with rhythmic motion), ``sides`` (0, 1 or 2 sides
        with rhythmic motion), ``bilateral`` (0/1), ``side_coherence`` (0..1, |cross-correlation| of the
        two sides' band-passed motion within half a period), ``top_share`` (share of band power in the
        single strongest region: 1 = one limb), ``elevation_m`` (largest region rise over baseline),
        ``torso_elevation_m`` (middle row), ``reversals_hz`` (sign changes per second of the pooled
        low-passed motion: repeated thrashing vs one roll), ``snr`` (pooled band RMS over the pooled
        noise floor; NaN without ``floor``), ``peak_snr`` (the strongest region's ratio to its own floor),
        ``n_body_regions`` (regions holding body now);
        ``_band_rms`` (6,) per-region band RMS, m/s (not a scalar: for the caller's floor tracking).
    """
    vz = np.asarray(vz, dtype=np.float64)
    n = vz.shape[0]
    if vz.ndim != 2 or vz.shape[1] != N_REGIONS or n < 8:
        raise ValueError(f"`vz` must have shape (N >= 8, {N_REGIONS}), got {vz.shape}")
    lo, hi = band
    x = vz - vz.mean(axis=0)
    nfft = 2 * n   # zero padding: linear (not circular) autocorrelation
    spec = np.fft.rfft(x, n=nfft, axis=0)
    power = spec.real ** 2 + spec.imag ** 2                       # (nfft/2+1, 6)
    inband, freqs = _band_mask(nfft, fs, lo, hi)
    above_breath = freqs >= 0.5                                   # breathing lives below 0.5 Hz
    scale = 1.0 / (nfft * n)
    # Every region's own figures: its band RMS (the caller's noise floor) and whether it moves at all.
    band_rms_all = np.sqrt(np.maximum(2.0 * power[inband].sum(axis=0) * scale, 0.0))
    move_rms = np.sqrt(np.maximum(2.0 * power[above_breath].sum(axis=0) * scale, 0.0))
    keep = np.ones(N_REGIONS, dtype=bool) if rhythm_regions is None else np.asarray(rhythm_regions, dtype=bool)
    if not keep.all():
        spec = np.where(keep[None, :], spec, 0.0)
        power = np.where(keep[None, :], power, 0.0)
    # Parseval on the zero-padded FFT: sum |X|^2 over the full spectrum = nfft * sum x^2.
    full = 2.0 * power.sum(axis=0) - power[0] - power[-1]
    band_pow = 2.0 * power[inband].sum(axis=0)                     # (6,)
    band_rms = np.sqrt(np.maximum(band_pow * scale, 0.0))          # per region, m/s
    rms = np.sqrt(np.maximum(full * scale, 0.0))
    moving_pow = 2.0 * power[above_breath].sum(axis=0)
    pooled_band = float(band_pow.sum())
    band_ratio = pooled_band / float(moving_pow.sum()) if moving_pow.sum() > 0 else 0.0

    # Per-region participation: moving in the band above the absolute minimum and the noise floor.
    thr = np.full(N_REGIONS, float(min_active_mps))
    snr = peak_snr = float("nan")
    if floor is not None:
        fl = np.asarray(floor, dtype=np.float64)
        thr = np.maximum(thr, floor_ratio * fl)
        pooled_floor = math.sqrt(float(np.sum(fl[keep] ** 2)))
        snr = math.sqrt(pooled_band * scale) / pooled_floor if pooled_floor > 0 else float("nan")
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(fl > 0, band_rms / np.maximum(fl, 1e-9), 0.0)
        peak_snr = float(ratio.max())
    active = band_rms >= thr
    # Broadband participation (everything above breathing): jerks faster than the frame rate can
    # resolve alias out of the band, but a region moving at all still shows here (`rhythm_regions` too).
    moving = move_rms >= thr

    # Autocorrelation of the band-passed motion (Wiener-Khinchin), pooled by power over the active
    # regions (all regions when none is active), so regions jerking in anti-phase (left vs right) add
    # up instead of cancelling, and the noise of still regions does not dilute one jerking limb.
    bp = np.where(inband[:, None], power, 0.0)
    ac = np.fft.irfft(bp, n=nfft, axis=0)[:n]                      # (n, 6)
    unbias = n / (n - np.arange(n, dtype=np.float64))              # lag-length correction
    ac = ac * unbias[:, None]
    use = active if active.any() else np.ones(N_REGIONS, dtype=bool)
    pooled = ac[:, use].sum(axis=1)
    band_spec = np.where(inband, power[:, use].sum(axis=1), 0.0)
    rhythm, freq, period = 0.0, 0.0, 0.0
    if pooled[0] > 0 and band_spec.max() > 0:
        # Frequency from the pooled spectral peak (parabolic refinement); a jerk train's fundamental
        # is preferred over its harmonic when the half-frequency bin holds comparable power.
        k = int(np.argmax(band_spec))
        half = int(round(k / 2))
        if freqs[half] >= lo and band_spec[max(half - 1, 0):half + 2].max() >= 0.5 * band_spec[k]:
            k = half - 1 + int(np.argmax(band_spec[max(half - 1, 0):half + 2])) if half >= 1 else k
        off = 0.0
        if 0 < k < band_spec.size - 1 and band_spec[k - 1] > 0 and band_spec[k + 1] > 0:
            y0, y1, y2 = np.log(band_spec[k - 1:k + 2])
            den = y0 - 2 * y1 + y2
            off = 0.5 * (y0 - y2) / den if den < 0 else 0.0
        freq = float((k + max(-0.5, min(0.5, off))) * fs / nfft)
        # Rhythmicity: the normalised autocorrelation at the period or a whole multiple of it (at a
        # fractional lag, interpolated): a 6 Hz rhythm on a 16 Hz grid repeats exactly every 3 periods.
        r = pooled / pooled[0]
        period = fs / freq if freq > 0 else 0.0
        lags = period * np.arange(1, 8)
        lags = lags[(lags >= 1.5) & (lags <= n / 2)]
        if lags.size:
            rhythm = float(min(1.0, max(0.0, np.interp(lags, np.arange(n), r).max())))
    rhythmic = np.zeros(N_REGIONS, dtype=bool)
    if rhythm > 0:
        ac0 = np.where(ac[0] > 0, ac[0], np.inf)
        lags = period * np.arange(1, 8)
        lags = lags[(lags >= 1.5) & (lags <= n / 2)]
        i0 = np.floor(lags).astype(int)
        fr = (lags - i0)[:, None]
        at = ac[i0] * (1.0 - fr) + ac[np.minimum(i0 + 1, n - 1)] * fr     # (lags, 6) interpolated
        near = at.max(axis=0) / ac0
        rhythmic = active & (near >= 0.35)
    sides = len(set(SIDE[rhythmic].tolist()))
    rows = len(set(ROW[rhythmic].tolist()))
    top_share = float(band_pow.max() / pooled_band) if pooled_band > 0 else 1.0

    # Side coherence: normalised cross-correlation of the two sides' band-passed sums near lag 0.
    coh = 0.0
    bpx = np.fft.irfft(np.where(inband[:, None], spec, 0.0), n=nfft, axis=0)[:n]
    left, right = bpx[:, SIDE == 0].sum(axis=1), bpx[:, SIDE == 1].sum(axis=1)
    norm = math.sqrt(float(left @ left) * float(right @ right))
    if norm > 0:
        w = min(n - 1, max(1, int(fs / (2.0 * max(freq, lo)))))
        # Linear cross-correlation at lags -w..w from one zero-padded FFT pair.
        xc = np.fft.irfft(np.fft.rfft(left, nfft) * np.conj(np.fft.rfft(right, nfft)), nfft)
        coh = float(min(1.0, max(np.abs(xc[:w + 1]).max(), np.abs(xc[-w:]).max()) / norm))

    # Sign reversals of the pooled low-passed motion (< 3 Hz): one roll-over reverses once or twice;
    # thrashing keeps reversing. Counted on the sum with the sign of each region's dominant direction.
    reversals = 0.0
    lp = freqs <= 3.0
    low = np.fft.irfft(np.where(lp[:, None], spec, 0.0), n=nfft, axis=0)[:n]
    strongest = int(np.argmax(rms))
    sig = low[:, strongest]
    thr = 0.25 * (np.abs(sig).max() if sig.size else 0.0)
    if thr > 0:
        s = np.sign(np.where(np.abs(sig) >= thr, sig, 0.0))
        s = s[s != 0]
        reversals = float(np.count_nonzero(s[1:] != s[:-1]) * fs / n)

    elev = torso = float("nan")
    if height_baseline is not None:
        h = np.asarray(height, dtype=np.float64)
        last = h[-max(1, int(fs)):]                                # the last second
        ok = np.isfinite(last)
        cnt = ok.sum(axis=0)
        cur = np.where(cnt > 0, np.where(ok, last, 0.0).sum(axis=0) / np.maximum(cnt, 1), np.nan)
        rise = cur - np.asarray(height_baseline, dtype=np.float64)
        if np.isfinite(rise).any():
            elev = float(np.nanmax(rise))
        mid = rise[ROW == 1]
        if np.isfinite(mid).any():
            torso = float(np.nanmax(mid))

    m = np.asarray(motion, dtype=np.float64)
    m = m[np.isfinite(m)]
    return {
        "rhythmicity": rhythm,
        "freq_hz": freq,
        "band_ratio": float(band_ratio),
        "band_rms_mps": float(math.sqrt(pooled_band * scale)),
        "rms_mps": float(math.sqrt(max(float(full.sum()) * scale, 0.0))),
        "motion_mps": float(m.mean()) if m.size else 0.0,
        "n_active": int(np.count_nonzero(active)),
        "n_moving": int(np.count_nonzero(moving)),
        "n_rhythmic": int(np.count_nonzero(rhythmic)),
        "n_rows": rows,
        "sides": sides,
        "bilateral": int(sides == 2),
        "side_coherence": coh,
        "top_share": top_share,
        "elevation_m": elev,
        "torso_elevation_m": torso,
        "reversals_hz": reversals,
        "snr": snr,
        "peak_snr": peak_snr,
        "n_body_regions": int(np.count_nonzero(np.isfinite(np.asarray(height, dtype=np.float64)[-1]))),
        "_band_rms": band_rms_all,        # (6,) per region, for the detector's noise floor
    }
