"""Benchmark of the camera-rate motion channel (optical flow lifted by depth keyframes).

  (a) accuracy of the lifted vertical speed against truth: a textured slab on the bed oscillating
      vertically at 1–8 Hz, rendered exactly by ray casting, seen by cameras pitched 25°/45°/65° (RMSE as a
      share of the true speed amplitude; dominant-frequency error), and real simulated clonic seizures
      (dominant frequency of the lifted torso speed against the simulator's chest truth);
      and the image motion DIS finds on the body against the true image motion (per DIS configuration);
  (b) cost per frame of flow + lifting at 160x120 and 320x240 on one core (CPU time; presets interleaved);
  (c) detector on simulated seizures and confounders with depth keyframes at 3 fps + flow at 15 and 25 fps,
      against depth only at 3 fps and 10 fps; and a light-event suite (lights, headlights, IR toggles,
      exposure steps during quiet sleep) counting warnings and alarms, and a simulated 30-min night.

Usage: python bench/motion.py [--quick] [--part a|b|c|all] [--cache DIR] [--modes flow25+depth3,...]
       [--nights N] [--cases all|nights]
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


# ------------------------------------------------------------------------------------------ (a3) flow


def _sim_flow_frames(placement, blanket, n, offset_s, seed=11, fps=25.0):
    """n consecutive simulated grey frames from `offset_s` into a clonic phase, with the true image motion.

    Returns a list of (grey (H, W) uint8, true image motion (H, W, 2) px/frame, body mask (H, W)).
    """
    from appliance.sim.generate import Simulation
    from appliance.sim.scene import BODY_LABELS

    sim = Simulation("clonic", seed=seed, fps=fps, placement=placement, gray=True, motion_truth=True,
                     blanket=blanket)
    c0 = [e for e in sim.script.events if e.get("seizure")][0]["phases"]["clonic"][0]
    R = np.array(sim.camera_segments[0]["R_wc"])
    K = sim.intrinsics
    xs = (np.arange(K.width) - K.cx) / K.fx
    ys = (np.arange(K.height) - K.cy) / K.fy
    out = []
    for i in range(int((c0 + offset_s) * fps), int((c0 + offset_s) * fps) + n):
        t = i / fps
        sim._update_camera(t)
        _, prims, bf = sim.scene_at(t)
        d, label = sim.renderer.render(prims, bf)
        gray = sim.gray.render(t, prims, bf, d, label)
        vc = sim._velocity(t, prims, bf, d) @ R.T          # camera-frame velocity of each pixel's point
        X, Y = xs[None, :] * d, ys[:, None] * d
        fu = K.fx * (vc[..., 0] / d - X * vc[..., 2] / d ** 2)
        fv = K.fy * (vc[..., 1] / d - Y * vc[..., 2] / d ** 2)
        out.append((gray, np.stack([fu, fv], -1) / fps, np.isin(label, BODY_LABELS)))
    return out


def part_a_flow(quick=False):
    """Image motion DIS finds on the body's pixels against the simulator's true image motion.

    Per placement: the least-squares gain of the estimated on the true motion (1 = unbiased; a smoothed
    flow that mixes a jerking limb with the still mattress around it gives << 1) and the correlation.
    """
    print("(a3) DIS flow on the simulator's clonic body pixels vs true image motion (25 fps, 160x120)")
    cases = [("foot", False, 3.0), ("side", True, 10.0), ("corner", False, 6.0)]
    n = 25 if quick else 50
    data = [(pl, _sim_flow_frames(pl, bl, n, off)) for pl, bl, off in cases]
    print(f"{'preset':>10} " + " ".join(f"{pl + ' gain':>12} {'corr':>5}" for pl, _ in data))
    res = {}
    for preset in ("fast", "fine"):
        line = f"{preset:>10} "
        for pl, fr in data:
            tr = FlowTracker(preset=preset)
            est, true = [], []
            for k, (g, f_true, body) in enumerate(fr):
                fld = tr.update(g, k / 25.0)
                if fld.valid:
                    m = body & fr[k - 1][2]
                    est.append(fld.flow[m] / 25.0)
                    true.append(0.5 * (f_true + fr[k - 1][1])[m])
            e, g = np.concatenate(est), np.concatenate(true)
            gain = float(np.sum(e * g) / np.sum(g * g))
            corr = float(np.corrcoef(e.ravel(), g.ravel())[0, 1])
            res[f"{preset}_{pl}"] = {"gain": gain, "corr": corr}
            line += f"{gain:12.2f} {corr:5.2f} "
        print(line)
    return res


# ------------------------------------------------------------------------------------------ (b) cost


def part_b():
    """CPU time per frame (one thread) of FlowTracker.update + region_speeds, presets interleaved.

    CPU time, not wall time: the machine is shared, and the presets are timed in alternating rounds so a
    load change affects both alike; the ratio is the robust figure.
    """
    print(f"(b) cost per frame, one core (CPU time): DIS flow + photometric checks + lifting + region speeds; "
          f"load average {os.getloadavg()[0]:.1f}")
    tex = _texture()
    out = {}
    for w, h in ((160, 120), (320, 240)):
        K = Intrinsics.from_fov(w, h, 70.0)
        up = np.array([0.0, -math.cos(0.8), -math.sin(0.8)])
        imgs = [render_slab(K, up, 1.5, 0.01 * math.sin(i / 3), tex)[0] for i in range(40)]
        _, z = render_slab(K, up, 1.5, 0.0, tex)
        sens = vertical_sensitivity(z, K.fx, K.fy, K.cx, K.cy, up)
        region = np.zeros((h, w), int)
        cpu = {p: 0.0 for p in ("fast", "fine")}
        n = {p: 0 for p in cpu}
        for rep in range(5):
            for preset in cpu:
                tr = FlowTracker(width=w, preset=preset)
                tr.update(imgs[0], 0.0)
                t0 = time.process_time()
                for i, img in enumerate(imgs[1:], 1):
                    f = tr.update(img, i * 0.04)
                    if f.valid:
                        region_speeds(f.flow, sens, region)
                    n[preset] += 1
                cpu[preset] += time.process_time() - t0
        ms = {p: cpu[p] / n[p] * 1000 for p in cpu}
        print(f"  {w}x{h}: fine (default) {ms['fine']:.2f} ms/frame, fast {ms['fast']:.2f} ms/frame, "
              f"ratio {ms['fine'] / ms['fast']:.2f}" + ("  (target <= 4 ms at 160x120)" if w == 160 else ""))
        out[f"{w}x{h}_ms"] = ms["fine"]
        out[f"{w}x{h}_fast_ms"] = ms["fast"]
    return out


# ------------------------------------------------------------------------------------------ (c) detector


def _replay(rec_p, keyframe_fps, use_gray, stride=1):
    from appliance.replay import replay_recording

    if stride == 1:
        return replay_recording(rec_p, keyframe_fps=keyframe_fps, use_gray=use_gray, progress=False)
    raise ValueError(stride)


NIGHTS = ((61, "foot"),)   # a 30-min simulated night with the simulator's confounder mix (render cost: one)


def part_c(cache, quick=False, modes=None, nights=None, cases="all"):
    """Detector on seizures, confounders, a light-event suite and nights, per input configuration.

    A seizure counts as detected by an alarm in [start - 5 s, end + 30 s]; latency from the clonic onset
    (hypermotor: its onset), for the alarm and the first warning. Every alarm in a confounder recording
    or a night is a false alarm. The light suite (quiet sleep with lights switched, headlights, IR
    toggles, exposure steps) counts warnings and alarms separately; it needs grey frames, so it is not
    run for depth-only inputs.

    modes : labels of the input configurations to run (None: all); nights : how many of `NIGHTS` (None:
    all, 0 with --quick); cases : "all" or "nights" (only the nights: a run split in two for time).
    """
    print("(c) detector: depth keyframes 3 fps + flow 15/25 fps vs depth only 3/10 fps")
    seizures = [("gtcs", 21), ("gtcs", 22), ("clonic", 23), ("hypermotor", 24), ("gtcs-no-tonic", 25)]
    confounders = ["rollover", "scratch", "cough", "plm", "hypnic-jerk", "reposition"]
    lights = [("quiet", "lights"), ("quiet", "headlights"), ("quiet", "ir-toggle"), ("quiet", "exposure"),
              ("quiet", "lights,headlights,ir-toggle,exposure")]
    nights = NIGHTS[:nights] if nights is not None else NIGHTS
    if quick:
        seizures, confounders, lights, nights = seizures[:2], confounders[:2], lights[-1:], ()
    if cases == "nights":
        seizures, confounders, lights = [], [], []
    all_modes = [("flow25+depth3", 25, 3.0, True), ("flow15+depth3", 15, 3.0, True),
                 ("depth3", 25, 3.0, False), ("depth10", 10, None, False)]
    rows = {}
    for label, fps, kf, use_gray in all_modes:
        if modes and label not in modes:
            continue
        t_mode = time.time()
        per_kind, lat, warn = {}, [], []
        for scen, seed in seizures:
            rp = _sim(cache, f"{scen}-{seed}-{fps}", scenario=scen, seed=seed, fps=float(fps), gray=use_gray or
                      fps != 10, placement=("foot", "side", "corner")[seed % 3], blanket=seed % 2 == 0)
            r = _replay(rp, kf, use_gray)
            ev = [e for e in json.loads((Path(rp) / "truth.json").read_text())["events"] if e.get("seizure")][0]
            win = (ev["start"] - 5, ev["end"] + 30)
            alarms = [e["t"] for e in r.events if e["event"] == "alarm" and win[0] <= e["t"] <= win[1]]
            warns = [e["t"] for e in r.events if e["event"] == "warning" and win[0] <= e["t"] <= win[1]]
            ref = ev["phases"].get("clonic", [ev["start"]])[0] if ev["kind"] != "hypermotor" else ev["start"]
            k = per_kind.setdefault(scen, [0, 0])
            k[1] += 1
            if alarms:
                k[0] += 1
                lat.append(alarms[0] - ref)
            if warns:
                warn.append(warns[0] - ref)
        fa, conf_s = 0, 0.0
        for scen in confounders:
            rp = _sim(cache, f"{scen}-31-{fps}", scenario=scen, seed=31, fps=float(fps), gray=use_gray or fps != 10,
                      blanket=True)
            r = _replay(rp, kf, use_gray)
            fa += sum(1 for e in r.events if e["event"] == "alarm")
            conf_s += float(r.recording.t[-1] - r.recording.t[0])
        night_fa, night_warn, night_h = 0, 0, 0.0
        for seed, placement in nights:
            rp = _sim(cache, f"night-{seed}-{fps}", scenario="night", seed=seed, fps=float(fps), gray=fps != 10,
                      placement=placement, blanket=True, seconds=1800)
            r = _replay(rp, kf, use_gray)
            night_fa += sum(1 for e in r.events if e["event"] == "alarm")
            night_warn += sum(1 for e in r.events if e["event"] == "warning")
            night_h += float(r.recording.t[-1] - r.recording.t[0]) / 3600.0
        lw = la = 0
        if use_gray:
            for scen, le in lights:
                rp = _sim(cache, f"light-{le.replace(',', '+')}-{fps}", scenario=scen, seed=41, fps=float(fps),
                          gray=True, seconds=90, light_events=le.split(","))
                r = _replay(rp, kf, use_gray)
                lw += sum(1 for e in r.events if e["event"] == "warning")
                la += sum(1 for e in r.events if e["event"] == "alarm")
        med = lambda v: round(float(np.median(v)), 1) if v else None  # noqa: E731
        mx = lambda v: round(float(np.max(v)), 1) if v else None  # noqa: E731
        rows[label] = {"sensitivity": {k: f"{a}/{n}" for k, (a, n) in per_kind.items()},
                       "latency_from_clonic_median_s": med(lat), "latency_from_clonic_max_s": mx(lat),
                       "warning_from_clonic_median_s": med(warn), "warning_from_clonic_max_s": mx(warn),
                       "confounder_alarms": fa, "confounder_minutes": round(conf_s / 60.0, 1),
                       "night_alarms": night_fa, "night_warnings": night_warn, "nights": len(nights),
                       "night_hours": round(night_h, 2),
                       "false_alarms_per_night": round(night_fa / len(nights), 2) if nights else None,
                       "light_warnings": lw if use_gray else None, "light_alarms": la if use_gray else None,
                       "wall_s": round(time.time() - t_mode)}
        rr = rows[label]
        print(f"  {label:>14}: sensitivity " + ", ".join(f"{k} {v}" for k, v in rr["sensitivity"].items()) +
              f"; alarm latency from clonic onset median {rr['latency_from_clonic_median_s']} s max "
              f"{rr['latency_from_clonic_max_s']} s; warning median {rr['warning_from_clonic_median_s']} s max "
              f"{rr['warning_from_clonic_max_s']} s; confounder alarms {fa} in {len(confounders)} recordings "
              f"({rr['confounder_minutes']} min); nights: {night_fa} alarms, {night_warn} warnings in "
              f"{len(nights)} nights ({rr['night_hours']} h)" +
              (f"; light suite: {lw} warnings, {la} alarms in {len(lights)} recordings" if use_gray else ""),
              flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--part", default="all", choices=("a", "b", "c", "all"))
    ap.add_argument("--cache", default=os.environ.get("NOCTURNE_BENCH_CACHE", "/tmp/nocturne-bench-motion"))
    ap.add_argument("--modes", default="", help="(c) comma-separated input configurations (default: all)")
    ap.add_argument("--nights", type=int, default=None, help="(c) how many simulated nights (default: all)")
    ap.add_argument("--cases", default="all", choices=("all", "nights"), help="(c) everything or the nights only")
    args = ap.parse_args()
    Path(args.cache).mkdir(parents=True, exist_ok=True)
    out = {}
    if args.part in ("a", "all"):
        out["a_slab"] = part_a_slab(args.quick)
        out["a_sim"] = part_a_sim(args.cache, args.quick)
        out["a_flow"] = part_a_flow(args.quick)
    if args.part in ("b", "all"):
        out["b"] = part_b()
    if args.part in ("c", "all"):
        out["c"] = part_c(args.cache, args.quick, [m for m in args.modes.split(",") if m], args.nights,
                          args.cases)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
