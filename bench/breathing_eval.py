"""The breathing estimator and apnoea watch against truth and a naive baseline, per depth-error level.

    python -m bench.breathing_eval [--cache /work/breathing-cache] [--workers 2] [--split tune|held-out|both]
                                   [--config depth|two-rate]
                                   [--only NAME,...] [--no-prepare] [--recore] [--keep] [--json FILE]
                                   [--markdown FILE]

Stage 1 (slow, cached under --cache, never in the repo): each case of bench/breathing_suite.py is simulated
once in its drawn bedroom and written at every level of `LEVELS` from the same render; each level's recording
goes through the daemon's own analysis (`appliance.analysis.Analyzer`, frame by frame as `nocturne replay`
does) with `[breathing] always = true` (so an apnoea without a seizure is watched too), keeping every
per-second `BreathEstimate`, the events, and the baseline's input (the mean body height of the samples the
detector consumed). A carer acknowledges every alarm `ACK_AFTER_S` after it is raised (the apnoea ALARM
latches until acknowledged: without it a second apnoea in a recording could not alarm again).

Stage 2 (fast, every run) scores against truth.json `breathing` (docs/simulator.md):

- quiet in-bed seconds: the whole seconds from `WARMUP_S` on, at least `WINDOW_S` after any scripted event
  (seizure) and any apnoea, hypopnoea or obstructive event ended, and not within 5 s before one; normal pauses
  are quiet sleep;
- rate error: |estimate - reference| over quiet seconds with quality ok (`QUALITY_OK`) and a rate, the
  reference being the mean truth rate over the estimate's window (`WINDOW_S`; seconds in a pause have none);
- coverage: the share of quiet seconds with an estimate of quality ok and a rate;
- central apnoea >= 20 s: alarmed share (an apnoea alarm from its start to `MATCH_AFTER_S` after its end)
  and latency from the end of the last breath (truth `start`) to the alarm;
- false apnoea alarms: every apnoea alarm not so matched; per night = per `NIGHT_H` hours of quiet-night
  time; where they fell (quiet night, hypopnoea, obstructive, other);
- the baseline: rate = the FFT peak (0.1-1.2 Hz) of the detector samples' mean body height over the same
  window, every second, no quality gate, scored the same way.
"""

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from bench import breathing_suite as suite
from bench.envelope_eval import _level_dir, prepare_case, prepared, run_stage1, simulate_case

QUALITY_OK = 0.5          # BREATH.md: "quality ok" (the package's constant when it exists)
WARMUP_S = 60.0           # calibration and the first window
WINDOW_S = 30.0           # the reference rate's window (the estimator's)
MATCH_AFTER_S = 10.0      # an apnoea alarm this long after the apnoea ended still belongs to it
MIN_APNOEA_S = 20.0       # the target's central apnoeas
ACK_AFTER_S = 10.0
NIGHT_H = 8.0
BAND_HZ = (0.1, 1.2)
EVENT_KINDS = ("central", "hypopnoea", "obstructive")


# ----- stage 1 ---------------------------------------------------------------------------------------

def _simulate(case, cache):
    extra = {"gray": True, "light_events": case.get("light_events")} if case.get("gray") else {}
    simulate_case(case, cache, suite.LEVELS, ("seed", "seconds", "fps", "res", "placement", "blanket", "posture"),
                  room=case.get("room") or "random", **extra)


def breathing_settings():
    """The default settings with the breathing watch always on (when the configuration has one)."""
    from appliance.config import Settings
    s = Settings()
    if hasattr(s, "breathing") and hasattr(s.breathing, "always"):
        s = dataclasses.replace(s, breathing=dataclasses.replace(s.breathing, always=True))
    return s


def analyse(rec_path, settings=None, ack_after_s=ACK_AFTER_S, keyframe_fps=None):
    """Run the daemon's analysis over one recording; returns {estimates, events, baseline, rows}.

    With `keyframe_fps` (two-rate recordings) optical flow runs on every grey frame and depth is used at
    keyframes only, as `nocturne replay --keyframe-fps` does.

    estimates: [{t, rate_bpm, amp_mm, quality, reason, breathing}] as the Analyzer's breathing estimator
    returned them (empty without one); events: every event dict the Analyzer raised, with t; baseline:
    (3, N) t, valid-and-occupied, mean body height (m) of the samples the detector consumed; rows: those
    samples (for replaying the seizure detector over them, `bench.envelope_eval.rows_from_cache`).
    """
    from appliance.analysis import Analyzer
    from appliance.recording import open_recording
    from appliance.replay import _depth_steps, keyframe_indices

    rec = open_recording(rec_path)
    an = Analyzer(settings or breathing_settings(), rec.intrinsics)
    estimates, base, rows = [], [], []
    frame = an.monitor.frame

    def consume(s):
        rows.append(s)
        a = np.asarray(s.region_area, float)
        h = np.asarray(s.region_height, float)
        ok = bool(s.valid and s.occupied) and np.isfinite(h[a > 0]).all() and a.sum() > 0
        base.append((float(s.t), ok, float(np.sum(np.where(a > 0, h, 0.0) * a) / a.sum()) if ok else math.nan))
        return frame(s)

    an.monitor.frame = consume
    est = getattr(an, "breath", None)
    if est is not None:
        update = est.update

        def upd(sample):
            e = update(sample)
            if e is not None:
                estimates.append(_estimate_dict(e))
            return e

        est.update = upd
    events, pending = [], []
    for t, depth, field in _depth_steps(rec, keyframe_indices(rec.t, keyframe_fps), keyframe_fps is not None, an):
        while pending and pending[0] <= t:
            t_ack = pending.pop(0)
            events += [{**e, "t": float(e.get("t", t_ack))}
                       for e in an.command({"cmd": "ack", "source": "bench"}, t_ack)]
        evs = an.process(t, depth, motion=field) if field is not None else an.process(t, depth)
        for e in evs:
            e = {**e, "t": float(e.get("t", t))}
            events.append(e)
            if e.get("event") == "alarm" and ack_after_s is not None:
                pending.append(e["t"] + ack_after_s)
    return {"estimates": estimates, "events": _jsonable(events),
            "baseline": np.array(base, float).reshape(-1, 3).T, "rows": rows}


def _estimate_dict(e):
    return {"t": float(e.t), "rate_bpm": None if e.rate_bpm is None else float(e.rate_bpm),
            "amp_mm": None if e.amp_mm is None else float(e.amp_mm), "quality": float(e.quality),
            "reason": e.reason, "breathing": e.breathing}


def _jsonable(events):
    return json.loads(json.dumps(events, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _analyse_level(case, d):
    from bench.detector_eval import signals_to_arrays
    from bench.envelope_eval import _flows
    out = analyse(d / "rec", keyframe_fps=case.get("keyframe_fps"))
    np.save(d / "baseline.npy", out["baseline"])
    if out["rows"]:
        np.savez_compressed(d / "signals.npz", region_flow=_flows(out["rows"]), **signals_to_arrays(out["rows"]))
    tmp = d / "breath.tmp.json"
    tmp.write_text(json.dumps({"estimates": out["estimates"], "events": out["events"]}))
    os.replace(tmp, d / "breath.json")


def prepare(args):
    """Stage 1 for one case (a worker): (name, seconds simulating, seconds analysing, error or None)."""
    case, cache, recore, keep = args
    return prepare_case(case, cache, recore, keep, suite.LEVELS, "breath.json", _simulate, _analyse_level)


# ----- stage 2: scoring (pure) -----------------------------------------------------------------------

def quiet_seconds(truth, window_s=WINDOW_S, warmup_s=WARMUP_S):
    """Whole seconds of quiet in-bed time (see the module docstring), as an int array."""
    b = truth["breathing"]
    secs = np.array([k for k, _ in b["rate_bpm"]], int)
    ok = secs >= warmup_s
    spans = [(e["start"], e["end"]) for e in truth.get("events", []) if not e.get("light")]
    spans += [(a["start"], a["end"]) for a in b["apnoea"] if a["kind"] in EVENT_KINDS]
    for a, e in spans:
        ok &= ~((secs >= a - 5.0) & (secs < e + window_s))
    return secs[ok]


def reference_rates(truth, window_s=WINDOW_S):
    """{second: mean truth rate over (second - window, second]} where at least half the window has a rate."""
    rate = [(k, v) for k, v in truth["breathing"]["rate_bpm"]]
    vals = np.array([np.nan if v is None else v for _, v in rate], float)
    out = {}
    w = int(round(window_s))
    for i, (k, _) in enumerate(rate):
        seg = vals[max(0, i - w + 1):i + 1]
        if seg.size and np.isfinite(seg).sum() >= 0.5 * w:
            out[k] = float(np.nanmean(seg))
    return out


def by_second(estimates):
    """{whole second: the latest estimate within it}."""
    out = {}
    for e in sorted(estimates, key=lambda e: e["t"]):
        out[int(math.floor(e["t"] + 1e-6))] = e
    return out


def good(e):
    return e is not None and e["quality"] >= QUALITY_OK and e["rate_bpm"] is not None


def score_rate(truth, estimates, window_s=WINDOW_S, warmup_s=WARMUP_S):
    """(errors over quiet seconds with a good estimate, quiet seconds, covered quiet seconds)."""
    quiet = quiet_seconds(truth, window_s, warmup_s)
    ref = reference_rates(truth, window_s)
    est = by_second(estimates)
    errs, covered = [], 0
    for k in quiet:
        e = est.get(int(k), est.get(int(k) - 1))
        if not good(e):
            continue
        covered += 1
        if int(k) in ref:
            errs.append(abs(e["rate_bpm"] - ref[int(k)]))
    return errs, len(quiet), covered


def apnoea_alarms(events):
    return [e for e in events if e.get("event") == "alarm" and e.get("kind") == "apnoea"]


def score_apnoea(truth, events, min_s=MIN_APNOEA_S, after_s=MATCH_AFTER_S):
    """Central apnoeas (>= min_s and shorter ones) with alarm latencies, and the false apnoea alarms.

    Returns {"long": [{start, dur, postictal, latency or None}], "short": [...], "false": [{t, where}]}.
    """
    b = truth["breathing"]
    alarms = sorted(apnoea_alarms(events), key=lambda e: e["t"])
    used = set()
    out = {"long": [], "short": [], "false": []}
    for a in sorted((a for a in b["apnoea"] if a["kind"] == "central"), key=lambda a: a["start"]):
        hit = next((i for i, x in enumerate(alarms) if i not in used and a["start"] <= x["t"] <= a["end"] + after_s),
                   None)
        if hit is not None:
            used.add(hit)
        dur = a["end"] - a["start"]
        out["long" if dur >= min_s else "short"].append(
            {"start": a["start"], "dur": dur, "postictal": a["postictal"],
             "latency": None if hit is None else alarms[hit]["t"] - a["start"]})
    others = [a for a in b["apnoea"] if a["kind"] in ("hypopnoea", "obstructive")]
    for i, x in enumerate(alarms):
        if i in used:
            continue
        where = next((a["kind"] for a in others if a["start"] <= x["t"] <= a["end"] + after_s), None)
        out["false"].append({"t": x["t"], "where": where or ("night" if truth["scenario"] == "quiet-breathing"
                                                             else "other")})
    return out


def baseline_estimates(base, window_s=WINDOW_S, band=BAND_HZ):
    """Per-second rate estimates of the naive baseline from (t, ok, mean height) samples: the FFT peak of the
    detrended, Hann-windowed height over the last window, whenever half the window has samples; quality 1."""
    t, ok, h = (np.asarray(x, float) for x in base)
    ok = ok > 0.5
    if t.size < 8:
        return []
    out = []
    fs = 1.0 / float(np.median(np.diff(t)))
    n_pad = 4096
    f = np.fft.rfftfreq(n_pad, 1.0 / fs)
    sel = (f >= band[0]) & (f <= band[1])
    for k in range(int(math.ceil(t[0] + window_s)), int(t[-1]) + 1):
        m = ok & (t > k - window_s) & (t <= k)
        if m.sum() < 0.5 * window_s * fs:
            continue
        grid = np.arange(k - window_s, k, 1.0 / fs)
        x = np.interp(grid, t[m], h[m])
        x = x - np.polyval(np.polyfit(grid - grid[0], x, 1), grid - grid[0])
        spec = np.abs(np.fft.rfft(x * np.hanning(x.size), n_pad))
        out.append({"t": float(k), "rate_bpm": 60.0 * float(f[sel][np.argmax(spec[sel])]), "amp_mm": None,
                    "quality": 1.0, "reason": None, "breathing": None})
    return out


def _pct(x, q):
    return float(np.percentile(x, q)) if len(x) else math.nan


def summarise(items):
    """Figures of a list of per-recording results (`score_recording`)."""
    errs = [e for r in items for e in r["errors"]]
    quiet = sum(r["quiet"] for r in items)
    cov = sum(r["covered"] for r in items)
    longs = [a for r in items for a in r["apnoea"]["long"]]
    shorts = [a for r in items for a in r["apnoea"]["short"]]
    lat = [a["latency"] for a in longs if a["latency"] is not None]
    night_h = sum(r["night_s"] for r in items) / 3600.0
    false = [f for r in items for f in r["apnoea"]["false"]]
    f_night = sum(1 for f in false if f["where"] == "night")
    return {"recordings": len(items), "rate_med": _pct(errs, 50), "rate_p90": _pct(errs, 90), "rate_n": len(errs),
            "coverage": cov / quiet if quiet else math.nan, "quiet_s": quiet,
            "apnoea_alarmed": (len(lat), len(longs)), "latency_med": _pct(lat, 50),
            "latency_max": float(max(lat)) if lat else math.nan,
            "short_alarmed": (sum(a["latency"] is not None for a in shorts), len(shorts)),
            "false_night": f_night, "night_h": night_h,
            "false_per_night": f_night / night_h * NIGHT_H if night_h else math.nan,
            "false_where": {w: sum(1 for f in false if f["where"] == w) for w in ("night", "hypopnoea", "obstructive",
                                                                                  "other")},
            "warnings": sum(r["warnings"] for r in items)}


def score_recording(case, truth, estimates, events):
    errs, quiet, covered = score_rate(truth, estimates)
    night_s = float(quiet) if truth["scenario"] == "quiet-breathing" else 0.0
    return {"name": case["name"], "errors": errs, "quiet": quiet, "covered": covered,
            "apnoea": score_apnoea(truth, events), "night_s": night_s,
            "warnings": sum(1 for e in events if e.get("event") == "warning"
                            and e.get("kind") in ("slow-breathing", "breathing-not-seen")
                            and truth["scenario"] == "quiet-breathing")}


def posture_of(truth):
    segs = truth["breathing"]["posture"]
    return max(segs, key=lambda s: s[1] - s[0])[2] if segs else "supine"


def groups(case, truth):
    """The table rows a recording counts in."""
    return {"placement": case["placement"], "posture": posture_of(truth), "sleeper": "child" if case["child"]
            else "adult", "duvet": case["duvet"]}


def _f(x, nd=1):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def markdown(figures, split):
    """Markdown tables of one split's figures (`evaluate`)."""
    lines = [f"#### {split.upper()}: by noise level", "",
             "| level | recordings | rate err med / p90 (bpm) | baseline med / p90 | coverage | central ≥ 20 s "
             "alarmed | latency med / max (s) | false apnoea alarms (quiet nights) | per night | in hypopnoea / "
             "obstructive / other | short (10–20 s) alarmed |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for lv, fig in figures.items():
        o, b = fig["ours"]["all"], fig["baseline"]["all"]
        a, n = o["apnoea_alarmed"]
        sa, sn = o["short_alarmed"]
        fw = o["false_where"]
        lines.append(f"| {lv} | {o['recordings']} | {_f(o['rate_med'], 2)} / {_f(o['rate_p90'], 2)} | "
                     f"{_f(b['rate_med'], 2)} / {_f(b['rate_p90'], 2)} | {_f(100 * o['coverage'])} % | "
                     f"{a}/{n} | {_f(o['latency_med'])} / {_f(o['latency_max'])} | {o['false_night']} in "
                     f"{_f(o['night_h'], 2)} h | {_f(o['false_per_night'], 2)} | {fw['hypopnoea']} / "
                     f"{fw['obstructive']} / {fw['other']} | {sa}/{sn} |")
    for key in ("placement", "posture", "sleeper", "duvet"):
        lines += ["", f"#### {split.upper()}: by {key} (ours; coverage and rate error med / p90 bpm, then central "
                  f"≥ 20 s alarmed)", ""]
        names = sorted({g for fig in figures.values() for g in fig["ours"][key]})
        lines.append("| level | " + " | ".join(names) + " |")
        lines.append("|---|" + "---|" * len(names))
        for lv, fig in figures.items():
            cells = []
            for g in names:
                o = fig["ours"][key].get(g)
                if o is None:
                    cells.append("–")
                    continue
                a, n = o["apnoea_alarmed"]
                cells.append(f"{_f(100 * o['coverage'])} %, {_f(o['rate_med'], 2)} / {_f(o['rate_p90'], 2)}, {a}/{n}")
            lines.append(f"| {lv} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def evaluate(data):
    """{level: {"ours": {...}, "baseline": {...}}} from [(level, case, truth, estimates, events, baseline)]."""
    out = {}
    for lv in sorted({d[0] for d in data}):
        rows = [d for d in data if d[0] == lv]
        ours = [(c, tr, score_recording(c, tr, est, ev)) for _, c, tr, est, ev, _ in rows]
        base = [(c, tr, score_recording(c, tr, baseline_estimates(b), [])) for _, c, tr, _, _, b in rows]
        fig = {}
        for tag, res in (("ours", ours), ("baseline", base)):
            f = {"all": summarise([r for _, _, r in res])}
            for key in ("placement", "posture", "sleeper", "duvet"):
                f[key] = {}
                for g in sorted({groups(c, tr)[key] for c, tr, _ in res}):
                    f[key][g] = summarise([r for c, tr, r in res if groups(c, tr)[key] == g])
            fig[tag] = f
        fig["detail"] = [{"name": r["name"], "apnoea": r["apnoea"], "coverage": r["covered"] / r["quiet"]
                          if r["quiet"] else None} for _, _, r in ours]
        out[f"{lv:g}"] = fig
    return out


def load(cases, cache):
    out = []
    for case in cases:
        for lv in suite.LEVELS:
            d = _level_dir(cache, case, lv)
            if not (d / "breath.json").exists():
                continue
            b = json.loads((d / "breath.json").read_text())
            out.append((lv, case, json.loads((d / "truth.json").read_text()), b["estimates"], b["events"],
                        np.load(d / "baseline.npy")))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="/work/breathing-cache")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--split", choices=("tune", "held-out", "both"), default="tune")
    p.add_argument("--config", choices=("depth", "two-rate"), default="depth")
    p.add_argument("--only", default="")
    p.add_argument("--no-prepare", action="store_true")
    p.add_argument("--recore", action="store_true", help="re-run stage 1's analysis on kept recordings")
    p.add_argument("--keep", action="store_true", help="keep the recordings (for --recore)")
    p.add_argument("--json", default="", help="write the figures to this file")
    p.add_argument("--markdown", default="", help="write the tables to this file")
    a = p.parse_args(argv)
    splits = ("tune", "held-out") if a.split == "both" else (a.split,)
    cases = suite.cases(splits, a.config)
    if a.only:
        cases = [c for c in cases if c["name"] in a.only.split(",")]
    Path(a.cache).mkdir(parents=True, exist_ok=True)
    if not a.no_prepare:
        todo = [c for c in cases if a.recore or not prepared(c, a.cache, suite.LEVELS, "breath.json")]
        # The event cases first, one of each scenario in turn, then the nights: on a loaded machine a run cut
        # short still has apnoeas of every kind to score.
        todo.sort(key=lambda c: (c["group"] != "event", int(c["name"][-2:]), c["scenario"]))
        run_stage1(prepare, todo, len(cases), a)
    figures, md = {}, []
    for split in splits:
        data = load([c for c in cases if c["split"] == split], a.cache)
        if not data:
            continue
        figures[split] = evaluate(data)
        md.append(markdown({lv: {k: v for k, v in f.items() if k != "detail"} for lv, f in figures[split].items()},
                           split))
    text = "\n".join(md)
    print(text)
    if a.json:
        Path(a.json).write_text(json.dumps(figures, indent=1, default=str))
    if a.markdown:
        Path(a.markdown).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
