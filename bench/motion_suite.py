"""The detector's full suite (bench/suite.py: 30 seizures, 10 nights) per motion input configuration.

    python -m bench.motion_suite [--cache /tmp/nocturne-motion-suite] [--workers 2]
                                             [--renders 25,10,15] [--split both] [--keep-renders]
                                             [--replay] [--order nights-first|seizures-first]

Every case of bench/suite.py is re-rendered with the simulator's camera image (grey/IR frames, the camera-
rate flow channel needs them) at the camera rate of the configuration, keeping its seed, scenario,
placement, tilt and blanket. Each render is replayed through the daemon's own analysis (`nocturne replay`'s
`replay_recording`) in the configurations it serves, the events are kept, and the render is deleted (a
30-min night at 25 fps with grey frames is 2.6 GB) unless --keep-renders (then --replay re-runs the analysis
after a code change at a third of the cost):

- 25 fps render -> ``flow25+depth3`` (depth keyframes at 3 fps + flow on every frame) and ``depth3``
  (the same depth keyframes, no flow);
- 15 fps render -> ``flow15+depth3``;
- 10 fps render (depth only) -> ``depth10``.

Scoring is bench/detector_eval.py's own (`score_case`, `report`): a seizure is detected by an alarm in
[start, end + 30 s]; every other alarm is a false one. Differences from the depth-only run of
docs/detector.md, on purpose: all cases render at 160x120 (that suite rendered nights at 80x60 and 6 fps, too coarse for flow)
and at the configuration's rate rather than the suite's 8-15 fps.
"""

import argparse
import json
import shutil
import sys
import time
from multiprocessing import Pool
from pathlib import Path

from bench import suite
from bench.detector_eval import report, score_case

RENDERS = {25: (True, (("flow25+depth3", 3.0, True), ("depth3", 3.0, False))),
           15: (True, (("flow15+depth3", 3.0, True),)),
           10: (False, (("depth10", None, False),))}
RES = (160, 120)


def _events_path(cache, mode, name):
    return Path(cache) / mode / f"{name}.json"


def _complete(rec):
    try:
        return json.loads((rec / "meta.json").read_text()).get("complete", False)
    except (OSError, ValueError):
        return False


def run_case(args):
    """Render one case at `fps` (or reuse a kept render), replay it in every configuration of that render,
    keep the events; delete the render unless `keep`."""
    case, fps, cache, keep = args
    gray, modes = RENDERS[fps]
    todo = [m for m in modes if not _events_path(cache, m[0], case["name"]).exists()]
    if not todo:
        return case["name"], fps, 0.0, 0.0, None
    from appliance.replay import replay_recording
    from appliance.sim import simulate

    rec = Path(cache) / "render" / f"{case['name']}-{fps}"
    try:
        t0 = time.process_time()
        if not (_complete(rec) and (rec / "truth.json").exists()):
            shutil.rmtree(rec, ignore_errors=True)
            kw = {k: case[k] for k in ("seed", "seconds", "tilt_deg", "placement", "blanket")}
            simulate(case["scenario"], rec, fps=float(fps), res=RES, gray=gray, **kw)
        t_sim = time.process_time() - t0
        truth = json.loads((rec / "truth.json").read_text())
        t1 = time.process_time()
        for mode, kf, use_gray in todo:
            r = replay_recording(rec, keyframe_fps=kf, use_gray=use_gray, progress=False)
            evs = [{"t": float(e["t"]), "event": e["event"], "kind": e.get("kind")} for e in r.events
                   if e.get("event") in ("alarm", "warning", "fault", "fault_clear")]
            out = {"case": case, "fps": fps, "mode": mode, "truth": truth, "events": evs,
                   "duration_s": float(r.recording.t[-1] - r.recording.t[0]), "frames": int(r.frames)}
            p = _events_path(cache, mode, case["name"])
            p.parent.mkdir(parents=True, exist_ok=True)
            p.with_suffix(".tmp").write_text(json.dumps(out))
            p.with_suffix(".tmp").replace(p)
        return case["name"], fps, t_sim, time.process_time() - t1, None
    except Exception as exc:  # noqa: BLE001 -- report and go on with the other cases
        keep = False
        return case["name"], fps, 0.0, 0.0, f"{type(exc).__name__}: {exc}"
    finally:
        if not keep:
            shutil.rmtree(rec, ignore_errors=True)


def score(cache, mode, cases):
    results = []
    for c in cases:
        p = _events_path(cache, mode, c["name"])
        if not p.exists():
            continue
        d = json.loads(p.read_text())
        truth = d["truth"]
        truth.setdefault("duration_s", d["duration_s"])
        case = dict(c, fps=float(d["fps"]))
        results.append(score_case(case, truth, d["events"]))
    return results


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="/tmp/nocturne-motion-suite")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--renders", default="25,10,15", help="camera rates to render, in this order")
    p.add_argument("--split", choices=("tune", "held-out", "both"), default="both")
    p.add_argument("--score-only", action="store_true", help="score what is cached; render nothing")
    p.add_argument("--keep-renders", action="store_true",
                   help="keep each render (2.6 GB per 25-fps night) so that --replay can re-run the analysis")
    p.add_argument("--replay", action="store_true",
                   help="forget the cached events of the chosen rates and replay them (kept renders are reused)")
    p.add_argument("--order", choices=("nights-first", "seizures-first"), default="nights-first",
                   help="job order: each rate's nights then seizures, or all seizures before all nights")
    a = p.parse_args(argv)
    splits = ("tune", "held-out") if a.split == "both" else (a.split,)
    cases = suite.cases(splits)
    renders = [int(x) for x in a.renders.split(",") if x]
    if a.replay and not a.score_only:
        for fps in renders:
            for mode, _, _ in RENDERS[fps][1]:
                shutil.rmtree(Path(a.cache) / mode, ignore_errors=True)
    if not a.score_only:
        if a.order == "nights-first":
            # Nights first within each rate: they are the long jobs, and two workers finish together that way.
            jobs = [(c, fps, a.cache, a.keep_renders) for fps in renders
                    for c in sorted(cases, key=lambda c: c["group"] != "night")]
        else:
            # Every rate's seizures before any rate's nights: the short jobs give each rate a sensitivity
            # figure early; the nights' false-alarm figures follow as time allows.
            jobs = [(c, fps, a.cache, a.keep_renders) for group in ("seizure", "night") for fps in renders
                    for c in cases if c["group"] == group]
        t0 = time.perf_counter()
        with Pool(a.workers) as pool:
            for name, fps, ts, tr, err in pool.imap_unordered(run_case, jobs):
                print(f"  {name} @ {fps} fps: render {ts:.0f} s CPU, replay {tr:.0f} s CPU"
                      + (f"  ERROR {err}" if err else ""), flush=True)
        print(f"render + replay: {time.perf_counter() - t0:.0f} s wall", flush=True)
    for fps in renders:
        for mode, _, _ in RENDERS[fps][1]:
            for split in splits:
                res = score(a.cache, mode, [c for c in cases if c["split"] == split])
                if res:
                    report(res, f"{mode} -- {split.upper()} ({len(res)} cases)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
