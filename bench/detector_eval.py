"""Detector evaluation on the fixed-seed simulated suite (bench/suite.py): sensitivity, false alarms, latency.

    python -m bench.detector_eval [--cache /work/suite-cache] [--workers 2] [--split both]

Stage 1 (slow, cached under --cache, never in the repo): simulate each case's recording, run the geometry
core over it and store the per-frame signals (`signals.npz`) and the faults the core raised
(`faults.json`). Stage 2 (fast, every run): feed the cached signals through `appliance.detect.Monitor`
(detector + alarm machine) and score the events against the simulator's `truth.json`:

- a seizure is detected when an ``alarm`` falls in [start, end + 30 s]; latency is measured from the
  seizure's onset and from its clonic onset (hypermotor: its onset); the first ``warning`` likewise;
- any other ``alarm`` is a false alarm, attributed to the confounders active in the 15 s before it;
- the confusion table counts, per confounder kind, how many instances raised a warning or an alarm.

It prints both splits: TUNE (thresholds may be chosen on it) and HELD-OUT (only scored). Figures are
what this simulator makes of seizures and sleep; docs/detector.md says what that does and does not prove.
"""

import argparse
import json
import os
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

from bench import suite

MATCH_AFTER_S = 30.0      # an alarm this long after the seizure's end still counts as detecting it
ATTRIBUTE_S = 15.0        # a false alarm is blamed on the confounders active this long before it


# ----- stage 1: recordings and signals (cached) -----------------------------------------------------

def _simulate(case, rec):
    from appliance import sim
    kw = {k: case[k] for k in ("seed", "seconds", "fps", "res", "tilt_deg", "placement", "blanket")}
    sim.simulate(case["scenario"], rec, **kw)


def _core_signals(rec):
    """Per-frame signals and core faults of a recording (the same core step replay and the daemon use)."""
    from appliance.core.monitor import CoreMonitor
    from appliance.recording import open_recording
    r = open_recording(rec)
    core = CoreMonitor(r.intrinsics)
    rows, faults = [], []
    for _, t, depth in r.iter_frames():
        s, evs = core.step(depth, t)
        rows.append(s)
        for e in evs:
            if e.get("event") in ("fault", "fault_clear"):
                faults.append({"t": float(e["t"]), "kind": e["kind"], "active": e["event"] == "fault"})
    return rows, faults


def signals_to_arrays(rows):
    """List of FrameSignals-like objects -> dict of arrays (the cache format)."""
    n = len(rows)
    out = {"t": np.array([r.t for r in rows], float),
           "valid": np.array([bool(r.valid) for r in rows]),
           "occupied": np.array([bool(r.occupied) for r in rows]),
           "body_height_m": np.array([r.body_height_m for r in rows], float),
           "motion_mps": np.array([r.motion_mps for r in rows], float),
           "body_area_m2": np.array([r.body_area_m2 for r in rows], float),
           "beside_area_m2": np.array([getattr(r, "beside_area_m2", 0.0) for r in rows], float)}
    for k in ("region_vz", "region_height", "region_area"):
        out[k] = np.array([np.asarray(getattr(r, k), float) for r in rows]).reshape(n, 6)
    return out


class _Row:
    __slots__ = (
        "beside_area_m2",
        "region_flow",
        "body_area_m2",
        "body_height_m",
        "motion_mps",
        "occupied",
        "region_area",
        "region_height",
        "region_vz",
        "t",
        "valid",
    )


def arrays_to_rows(a):
    rows = []
    for i in range(a["t"].size):
        r = _Row()
        r.t, r.valid, r.occupied = float(a["t"][i]), bool(a["valid"][i]), bool(a["occupied"][i])
        r.body_height_m, r.motion_mps = float(a["body_height_m"][i]), float(a["motion_mps"][i])
        r.body_area_m2 = float(a["body_area_m2"][i])
        r.beside_area_m2 = float(a["beside_area_m2"][i]) if "beside_area_m2" in a else 0.0
        r.region_vz, r.region_height, r.region_area = a["region_vz"][i], a["region_height"][i], a["region_area"][i]
        rows.append(r)
    return rows


def prepare(args):
    """Stage 1 for one case (runs in a worker): returns (name, seconds spent, error or None)."""
    case, cache, recore = args if len(args) == 3 else (*args, False)
    d = Path(cache) / case["name"]
    rec = d / "rec"
    sig = d / "signals.npz"
    t0 = time.perf_counter()
    try:
        if not (rec / "truth.json").exists():
            d.mkdir(parents=True, exist_ok=True)
            _simulate(case, rec)
        t_sim = time.perf_counter() - t0
        if recore or not sig.exists():
            rows, faults = _core_signals(rec)
            np.savez_compressed(d / "signals.tmp.npz", **signals_to_arrays(rows))
            os.replace(d / "signals.tmp.npz", sig)
            (d / "faults.json").write_text(json.dumps(faults))
        return case["name"], t_sim, time.perf_counter() - t0 - t_sim, None
    except Exception as exc:  # noqa: BLE001 -- report and go on with the other cases
        return case["name"], 0.0, 0.0, f"{type(exc).__name__}: {exc}"


# ----- stage 2: detector + scoring -------------------------------------------------------------------

def run_monitor(arrays, faults, detector_config=None, alarm_config=None, timing=None):
    """Feed cached signals (and core faults, at their times) to a fresh Monitor; return its events."""
    from appliance.detect.detector import Monitor
    m = Monitor(detector_config, alarm_config)
    rows = arrays_to_rows(arrays)
    fq = sorted(faults, key=lambda f: f["t"])
    j, events = 0, []
    # CPU time, not wall time: the machine is shared, and the target is the cost on one core.
    t0 = time.process_time()
    for r in rows:
        while j < len(fq) and fq[j]["t"] <= r.t:
            events += m.fault(fq[j]["kind"], fq[j]["active"], fq[j]["t"])
            j += 1
        events += m.frame(r)
    if timing is not None:
        timing.append((time.process_time() - t0, len(rows)))
    return events


def score_case(case, truth, events):
    """Per-case outcome: seizures found (with latencies), false alarms (with blamed confounders)."""
    evs = truth["events"]
    seizures = [e for e in evs if e.get("seizure")]
    confs = [e for e in evs if not e.get("seizure")]
    alarms = [e for e in events if e["event"] == "alarm"]
    warnings = [e for e in events if e["event"] == "warning"]
    used = set()
    found = []
    for s in seizures:
        lo, hi = s["start"], s["end"] + MATCH_AFTER_S
        a = next((x for x in alarms if lo <= x["t"] <= hi), None)
        w = next((x for x in warnings if lo <= x["t"] <= hi), None)
        ph = s.get("phases", {})
        clonic_on = ph["clonic"][0] if "clonic" in ph else s["start"]
        if a is not None:
            used.add(id(a))
        found.append({"kind": case["scenario"] if case["group"] == "seizure" else s["kind"],
                      "truth_kind": s["kind"], "detected": a is not None,
                      "alarm_kind": a["kind"] if a else None,
                      "latency_onset_s": a["t"] - s["start"] if a else None,
                      "latency_clonic_s": a["t"] - clonic_on if a else None,
                      "warning_clonic_s": w["t"] - clonic_on if w else None,
                      "focal": "focal" in ph, "tonic": "tonic" in ph})
    false = []
    for a in alarms:
        if id(a) in used:
            continue
        blamed = sorted({c["kind"] for c in confs if c["start"] - 1.0 <= a["t"] and c["end"] + ATTRIBUTE_S >= a["t"]})
        false.append({"t": a["t"], "kind": a["kind"], "blamed": blamed or ["none"]})
    # Confusion by confounder: did this instance raise a warning / an alarm while (or just after) it ran?
    table = []
    for c in confs:
        lo, hi = c["start"], c["end"] + ATTRIBUTE_S
        table.append({"kind": c["kind"],
                      "warning": any(lo <= x["t"] <= hi for x in warnings),
                      "alarm": any(lo <= x["t"] <= hi for x in alarms if id(x) not in used)})
    return {"name": case["name"], "group": case["group"], "seconds": truth.get("duration_s"),
            "setup": f"{case['placement']:7s} tilt {case['tilt_deg']:+5.1f} {case['fps']:4.1f} fps "
                     f"blanket {'on ' if case['blanket'] else 'off'}",
            "found": found, "false": false, "confounders": table}


def evaluate(cases, cache, detector_config=None, alarm_config=None):
    timing, results = [], []
    for case in cases:
        d = Path(cache) / case["name"]
        if not (d / "signals.npz").exists():
            continue
        a = dict(np.load(d / "signals.npz"))
        faults = json.loads((d / "faults.json").read_text())
        truth = json.loads((d / "rec" / "truth.json").read_text())
        truth.setdefault("duration_s", float(a["t"][-1] - a["t"][0]) if a["t"].size else 0.0)
        events = run_monitor(a, faults, detector_config, alarm_config, timing)
        results.append(score_case(case, truth, events))
    return results, timing


def _pct(a, b):
    return f"{100.0 * a / b:5.1f} % ({a}/{b})" if b else "   n/a"


def report(results, title):
    print(f"\n=== {title} ===")
    found = [f for r in results for f in r["found"]]
    kinds = sorted({f["kind"] for f in found})
    print("sensitivity per seizure kind:")
    for k in kinds:
        fk = [f for f in found if f["kind"] == k]
        print(f"  {k:14s} {_pct(sum(f['detected'] for f in fk), len(fk))}")
    print(f"  {'all':14s} {_pct(sum(f['detected'] for f in found), len(found))}")
    lat_on = [f["latency_onset_s"] for f in found if f["detected"]]
    lat_cl = [f["latency_clonic_s"] for f in found if f["detected"]]
    warn_cl = [f["warning_clonic_s"] for f in found if f["warning_clonic_s"] is not None]
    for name, v in (("alarm latency from seizure onset", lat_on), ("alarm latency from clonic onset", lat_cl),
                    ("warning latency from clonic onset", warn_cl)):
        if v:
            print(f"  {name:36s} median {np.median(v):6.1f} s   max {np.max(v):6.1f} s   min {np.min(v):6.1f} s")
    print("  per seizure (alarm latency from onset / from clonic onset, warning from clonic onset):")
    for r in results:
        for f in r["found"]:
            lat = (f"alarm {f['latency_onset_s']:6.1f} / {f['latency_clonic_s']:6.1f} s  ({f['alarm_kind']})"
                   if f["detected"] else "MISSED")
            w = f"{f['warning_clonic_s']:6.1f}" if f["warning_clonic_s"] is not None else "  none"
            ph = "".join(("F" if f["focal"] else "-", "T" if f["tonic"] else "-"))
            print(f"    {r['name']:28s} {ph} {r['setup']}  {lat}  warning {w}")
    missed = [(r["name"], f["truth_kind"]) for r in results for f in r["found"] if not f["detected"]]
    if missed:
        print("  missed:", ", ".join(f"{n}" for n, _ in missed))
    nights = [r for r in results if r["group"] == "night"]
    fa_n = sum(len(r["false"]) for r in nights)
    hours = sum((r["seconds"] or 0.0) for r in nights) / 3600.0
    print(f"false alarms in nights: {fa_n} over {len(nights)} nights ({hours:.2f} h): "
          f"{fa_n / max(len(nights), 1):.2f} per night, {fa_n / hours if hours else float('nan'):.2f} per hour")
    fa_sz = sum(len(r["false"]) for r in results if r["group"] == "seizure")
    print(f"false alarms in the seizure recordings outside the seizure: {fa_sz}")
    for r in results:
        for f in r["false"]:
            print(f"  FALSE ALARM {r['name']} t={f['t']:.1f} s kind={f['kind']} blamed={','.join(f['blamed'])}")
    rows = [c for r in results for c in r["confounders"]]
    print("confusion by confounder kind (instances -> raised warning / alarm):")
    print(f"  {'confounder':14s} {'n':>4s} {'warning':>8s} {'alarm':>6s}")
    for k in sorted({c["kind"] for c in rows}):
        ck = [c for c in rows if c["kind"] == k]
        print(f"  {k:14s} {len(ck):4d} {sum(c['warning'] for c in ck):8d} {sum(c['alarm'] for c in ck):6d}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="/work/suite-cache")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--split", choices=("tune", "held-out", "both"), default="both")
    p.add_argument("--only", default="", help="comma-separated case names (debugging)")
    p.add_argument("--no-prepare", action="store_true", help="score the cached cases only; simulate nothing")
    p.add_argument("--recore", action="store_true",
                   help="re-run the core over every cached recording (after a core change), then score")
    a = p.parse_args(argv)
    splits = ("tune", "held-out") if a.split == "both" else (a.split,)
    cases = suite.cases(splits)
    if a.only:
        cases = [c for c in cases if c["name"] in a.only.split(",")]
    Path(a.cache).mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    todo = [c for c in cases if not (Path(a.cache) / c["name"] / "signals.npz").exists()]
    # Tuning material first, nights (slowest) before seizures within each split.
    todo.sort(key=lambda c: (c["split"] != "tune", c["group"] != "night"))
    if a.recore:
        done = [c for c in cases if (Path(a.cache) / c["name"] / "rec" / "truth.json").exists()]
        print(f"re-running the core over {len(done)} cached recordings ...", flush=True)
        with Pool(a.workers) as pool:
            for name, _, tc, err in pool.imap_unordered(prepare, [(c, a.cache, True) for c in done]):
                print(f"  {name}: core {tc:.0f} s" + (f"  ERROR {err}" if err else ""), flush=True)
        todo = []
    if todo and a.no_prepare:
        print(f"{len(todo)} of {len(cases)} cases not prepared yet; scoring the others")
    elif todo:
        print(f"preparing {len(todo)} of {len(cases)} cases with {a.workers} workers ...", flush=True)
        with Pool(a.workers) as pool:
            for name, ts, tc, err in pool.imap_unordered(prepare, [(c, a.cache) for c in todo]):
                print(f"  {name}: simulate {ts:.0f} s, core {tc:.0f} s" + (f"  ERROR {err}" if err else ""),
                      flush=True)
        print(f"stage 1 (simulate + core): {time.perf_counter() - t0:.0f} s wall", flush=True)
    t1 = time.perf_counter()
    for split in splits:
        res, timing = evaluate([c for c in cases if c["split"] == split], a.cache)
        report(res, split.upper())
        if timing:
            sec = sum(s for s, _ in timing)
            n = sum(k for _, k in timing)
            print(f"detector + alarm machine cost: {1e3 * sec / n:.3f} ms CPU per frame on one core ({n} frames)")
    print(f"\nstage 2 (detector over cached signals): {time.perf_counter() - t1:.1f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
