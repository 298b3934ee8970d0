"""Benchmark of the camera-rate motion channel (optical flow lifted by depth keyframes).

  (a) accuracy of the lifted vertical speed against truth: a textured slab on the bed oscillating
      vertically at 1–8 Hz, rendered exactly by ray casting, seen by cameras pitched 25°/45°/65° (RMSE as a
      share of the true speed amplitude; dominant-frequency error), and real simulated clonic seizures
      (dominant frequency of the lifted torso speed against the simulator's chest truth);
  (b) cost per frame of flow + lifting at 160x120 and 320x240 on one core;
  (c) detector on simulated seizures and confounders with depth keyframes at 3 fps + flow at 15 and 25 fps,
      against depth only at 3 fps and 10 fps; and a light-event suite (lights, headlights, IR toggles,
      exposure steps during quiet sleep) counting false alarms.

Usage: python bench/motion.py [--quick] [--part a|b|c|all] [--cache DIR]
"""

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from appliance.motion import FlowTracker, region_speeds, vertical_sensitivity  # noqa: E402
from appliance.recording import Intrinsics  # noqa: E402


# ------------------------------------------------------------------------------------------ (a) slab


def _texture(seed=0, size=512):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 2.0)
    return ((t - t.min()) / (t.max() - t.min()) * 170 + 40).astype(np.float32)


def render_slab(K, up, d, height, tex, texel_m=0.012):
    """Grey image of a textured horizontal plane at `height` above the bed plane (n·p + d = 0)."""
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float64), np.arange(K.height, dtype=np.float64))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    nr = rays @ up
    z = (height - d) / nr  # n·(z r) + d = height
    P = rays * z[..., None]
    # Texture coordinates in the plane (two axes perpendicular to up), so the texture moves with it.
    a = np.cross(up, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    mu = (P @ a / texel_m).astype(np.float32) + tex.shape[1] / 2
    mv = (P @ b / texel_m).astype(np.float32) + tex.shape[0] / 2
    img = cv2.remap(tex, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return np.clip(img, 0, 255).astype(np.uint8), z.astype(np.float32)


def dominant_hz(x, fs, lo=0.5, hi=None):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < 8:
        return math.nan
    x = (x - x.mean()) * np.hanning(len(x))
    n = 8 * len(x)
    spec = np.abs(np.fft.rfft(x, n))
    f = np.fft.rfftfreq(n, 1 / fs)
    sel = (f >= lo) & (f <= (hi or fs / 2))
    return float(f[sel][np.argmax(spec[sel])])


def part_a_slab(quick=False):
    print("(a1) textured slab oscillating vertically (amplitude 10 mm), flow at 25 fps, 160x120 grid")
    print(f"{'pitch':>6} {'f Hz':>5} {'RMSE/ampl':>10} {'f_est Hz':>9} {'|df| Hz':>8} {'coverage':>9}")
    fps, amp, dur = 25.0, 0.010, 3.0 if quick else 4.0
    K = Intrinsics.from_fov(160, 120, 70.0)
    tex = _texture()
    worst_rel, worst_df = 0.0, 0.0
    for pitch in (25.0, 45.0, 65.0):
        a = math.radians(pitch)
        up = np.array([0.0, -math.cos(a), -math.sin(a)])
        d = 1.5
        for f in (1.0, 2.0, 4.0, 6.0, 8.0):
            tr = FlowTracker(width=160)
            ts = np.arange(int(dur * fps)) / fps
            est, true = [], []
            for t in ts:
                h = amp * math.sin(2 * math.pi * f * t)
                img, z = render_slab(K, up, d, h, tex)
                fld = tr.update(img, t)
                if not fld.valid:
                    continue
                sens = vertical_sensitivity(z, K.fx, K.fy, K.cx, K.cy, up)
                region = np.full(z.shape, -1)
                region[30:90, 40:120] = 0
                rvz, _, cov = region_speeds(fld.flow, sens, region)
                est.append(rvz[0])
                # Flow between t-dt and t measures the mean speed over that interval.
                true.append((h - amp * math.sin(2 * math.pi * f * (t - 1 / fps))) * fps)
            est, true = np.array(est), np.array(true)
            ampl = np.sqrt(2) * np.std(true)
            rel = float(np.sqrt(np.mean((est - true) ** 2)) / ampl)
            fe = dominant_hz(est, fps)
            worst_rel, worst_df = max(worst_rel, rel), max(worst_df, abs(fe - f))
            print(f"{pitch:6.0f} {f:5.1f} {rel:10.3f} {fe:9.2f} {abs(fe - f):8.2f} {cov:9.2f}")
    print(f"worst RMSE/amplitude {worst_rel:.3f} (target <= 0.20); worst |df| {worst_df:.2f} Hz (target <= 0.3)")
    return {"slab_worst_rmse_rel": worst_rel, "slab_worst_df_hz": worst_df}


# ------------------------------------------------------------------------------------------ (a2) sim


def _sim(cache, name, **kw):
    from appliance.sim import simulate

    out = Path(cache) / name
    if not (out / "meta.json").exists() or not json.loads((out / "meta.json").read_text()).get("complete"):
        import shutil
        shutil.rmtree(out, ignore_errors=True)
        simulate(out=out, **kw)
    return out


def part_a_sim(cache, quick=False):
    """Lifted per-region vertical speed against the simulator's per-region truth on clonic seizures.

    The truth (`--motion-truth`) is the mean true vertical velocity of each region's visible body pixels at
    each frame, in the core's region convention; the flow measures the mean over the interval between two
    frames, so the truth is averaged over consecutive frames before comparing. Figures for the region with
    the most true motion: RMSE as a share of its speed amplitude (sqrt(2)·std), and the dominant frequency of
    both signals in 3 s windows of the clonic phase.
    """
    from appliance.analysis import Analyzer
    from appliance.config import Settings
    from appliance.recording import open_recording
    from appliance.replay import keyframe_indices

    print("(a2) simulated clonic seizures, depth 3 fps + flow 25 fps: lifted region speed vs per-region truth")
    print(f"{'placement':>9} {'tilt':>5} {'region':>6} {'RMSE/ampl':>10} {'corr':>6} {'windows':>8} "
          f"{'median |df|':>12} {'p90 |df|':>9}")
    cases = [("foot", 0.0), ("side", 10.0), ("corner", -10.0)] if not quick else [("foot", 0.0)]
    res = {}
    for placement, tilt in cases:
        rec_p = _sim(cache, f"clonic-mt-{placement}-{tilt:+.0f}", scenario="clonic", seed=11, fps=25.0,
                     placement=placement, tilt_deg=tilt, gray=True, blanket=False, motion_truth=True)
        rec = open_recording(rec_p)
        truth = rec.truth()
        tv = np.array([[np.nan if v is None else v for v in row] for row in truth["frames"]["region_vz_mps"]],
                      float)
        tv = np.vstack([tv[:1], 0.5 * (tv[1:] + tv[:-1])])
        ev = [e for e in truth["events"] if e.get("seizure")][0]
        c0, c1 = ev["phases"]["clonic"]
        an = Analyzer(Settings(), rec.intrinsics)
        keys = set(keyframe_indices(rec.t, 3.0))
        tr = FlowTracker()
        gray = rec.stream("gray")
        est = np.full((len(rec), 6), np.nan)
        for i in range(len(rec)):
            t = float(rec.t[i])
            an.process(t, rec.frame(i) if i in keys else None, motion=tr.update(np.asarray(gray[i]), t))
            s = an.last_signals
            if s is not None and s.valid and an.motion_active:
                est[i] = s.region_vz
        ts = np.asarray(rec.t)
        clonic = (ts >= c0) & (ts < c1)
        r = int(np.nanargmax(np.nanstd(np.where(clonic[:, None], tv, np.nan), axis=0)))
        ok = clonic & np.isfinite(est[:, r]) & np.isfinite(tv[:, r])
        e, g = est[ok, r], tv[ok, r]
        rel = float(np.sqrt(np.mean((e - g) ** 2)) / (np.sqrt(2) * np.std(g)))
        corr = float(np.corrcoef(e, g)[0, 1])
        dfs = []
        for a in np.arange(c0, c1 - 3.0, 1.0):
            sel = ok & (ts >= a) & (ts < a + 3.0)
            if np.count_nonzero(sel) > 40:
                fe, ft = dominant_hz(est[sel, r], 25.0, lo=0.8), dominant_hz(tv[sel, r], 25.0, lo=0.8)
                dfs.append(abs(fe - ft))
        dfs = np.array(dfs)
        print(f"{placement:>9} {tilt:5.0f} {r:6d} {rel:10.3f} {corr:6.2f} {len(dfs):8d} {np.median(dfs):12.2f} "
              f"{np.percentile(dfs, 90):9.2f}")
        res[f"{placement}{tilt:+.0f}"] = {"region": r, "rmse_rel": rel, "corr": corr,
                                          "median_df_hz": float(np.median(dfs)),
                                          "p90_df_hz": float(np.percentile(dfs, 90))}
    return res


# ------------------------------------------------------------------------------------------ (b) cost


def part_b():
    print("(b) cost per frame, one core: DIS flow + photometric checks + lifting + region speeds")
    tex = _texture()
    out = {}
    for w, h in ((160, 120), (320, 240)):
        K = Intrinsics.from_fov(w, h, 70.0)
        up = np.array([0.0, -math.cos(0.8), -math.sin(0.8)])
        imgs = [render_slab(K, up, 1.5, 0.01 * math.sin(i / 3), tex)[0] for i in range(40)]
        _, z = render_slab(K, up, 1.5, 0.0, tex)
        sens = vertical_sensitivity(z, K.fx, K.fy, K.cx, K.cy, up)
        region = np.zeros((h, w), int)
        tr = FlowTracker(width=w)
        tr.update(imgs[0], 0.0)
        n, t0 = 0, time.perf_counter()
        for rep in range(5):
            for i, img in enumerate(imgs[1:], 1):
                f = tr.update(img, rep * 2.0 + i * 0.04)
                if f.valid:
                    region_speeds(f.flow, sens, region)
                n += 1
            tr.reset()
            tr.update(imgs[0], rep * 2.0 + 1.9)
        ms = (time.perf_counter() - t0) / n * 1000
        print(f"  {w}x{h}: {ms:.2f} ms/frame (target <= 4 ms at 160x120)")
        out[f"{w}x{h}_ms"] = ms
    return out


# ------------------------------------------------------------------------------------------ (c) detector


def _replay(rec_p, keyframe_fps, use_gray, stride=1):
    from appliance.replay import replay_recording

    if stride == 1:
        return replay_recording(rec_p, keyframe_fps=keyframe_fps, use_gray=use_gray, progress=False)
    raise ValueError(stride)


def part_c(cache, quick=False):
    print("(c) detector: depth keyframes 3 fps + flow 15/25 fps vs depth only 3/10 fps")
    seizures = [("gtcs", 21), ("gtcs", 22), ("clonic", 23), ("hypermotor", 24), ("gtcs-no-tonic", 25)]
    confounders = ["rollover", "scratch", "cough", "plm", "hypnic-jerk", "reposition"]
    lights = [("quiet", "lights"), ("quiet", "headlights"), ("quiet", "ir-toggle"), ("quiet", "exposure"),
              ("quiet", "lights,headlights,ir-toggle,exposure")]
    if quick:
        seizures, confounders, lights = seizures[:2], confounders[:2], lights[-1:]
    modes = [("flow25+depth3", 25, 3.0, True), ("flow15+depth3", 15, 3.0, True),
             ("depth3", 25, 3.0, False), ("depth10", 10, None, False)]
    rows = {}
    for label, fps, kf, use_gray in modes:
        det, lat_clonic, lat_onset, fa = 0, [], [], 0
        for scen, seed in seizures:
            rp = _sim(cache, f"{scen}-{seed}-{fps}", scenario=scen, seed=seed, fps=float(fps), gray=use_gray or
                      fps != 10, placement=("foot", "side", "corner")[seed % 3], blanket=seed % 2 == 0)
            r = _replay(rp, kf, use_gray)
            ev = [e for e in json.loads((Path(rp) / "truth.json").read_text())["events"] if e.get("seizure")][0]
            alarms = [e["t"] for e in r.events if e["event"] == "alarm" and ev["start"] - 5 <= e["t"] <= ev["end"] + 30]
            if alarms:
                det += 1
                ref = ev["phases"].get("clonic", [ev["start"]])[0] if ev["kind"] != "hypermotor" else ev["start"]
                lat_clonic.append(alarms[0] - ref)
                lat_onset.append(alarms[0] - ev["start"])
        for scen in confounders:
            rp = _sim(cache, f"{scen}-31-{fps}", scenario=scen, seed=31, fps=float(fps), gray=use_gray or fps != 10,
                      blanket=True)
            r = _replay(rp, kf, use_gray)
            fa += sum(1 for e in r.events if e["event"] == "alarm")
        lfa = 0
        if use_gray:
            for scen, le in lights:
                rp = _sim(cache, f"light-{le.replace(',', '+')}-{fps}", scenario=scen, seed=41, fps=float(fps),
                          gray=True, seconds=90, light_events=le.split(","))
                r = _replay(rp, kf, use_gray)
                lfa += sum(1 for e in r.events if e["event"] in ("alarm", "warning"))
        rows[label] = {"sensitivity": det / len(seizures), "median_latency_from_clonic_s":
                       float(np.median(lat_clonic)) if lat_clonic else None,
                       "max_latency_from_clonic_s": float(np.max(lat_clonic)) if lat_clonic else None,
                       "confounder_alarms": fa, "light_suite_warnings_or_alarms": lfa if use_gray else None}
        print(f"  {label:>14}: sensitivity {det}/{len(seizures)}, latency from clonic onset median "
              f"{rows[label]['median_latency_from_clonic_s']} s max {rows[label]['max_latency_from_clonic_s']} s, "
              f"confounder alarms {fa}/{len(confounders)}" +
              (f", light-suite warnings+alarms {lfa}/{len(lights)}" if use_gray else ""))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--part", default="all", choices=("a", "b", "c", "all"))
    ap.add_argument("--cache", default=os.environ.get("NOCTURNE_BENCH_CACHE", "/tmp/nocturne-bench-motion"))
    args = ap.parse_args()
    Path(args.cache).mkdir(parents=True, exist_ok=True)
    out = {}
    if args.part in ("a", "all"):
        out["a_slab"] = part_a_slab(args.quick)
        out["a_sim"] = part_a_sim(args.cache, args.quick)
    if args.part in ("b", "all"):
        out["b"] = part_b()
    if args.part in ("c", "all"):
        out["c"] = part_c(args.cache, args.quick)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
