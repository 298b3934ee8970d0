"""Replay speed of the geometry core on a 160x120, 10 fps recording, one thread.

Simulates a recording (default: a tonic-clonic seizure scenario, so the body moves), then times
- the core alone: `CoreMonitor.step` on frames already in memory (ms per frame: median, mean, 99th
  percentile, steady state after calibration; and the one-off calibration frame);
- the whole replay loop of the core: streaming frames from the memory-mapped recording (float16 -> float32,
  invalid -> NaN) plus the core, as `nocturne replay` drives it: real-time factor = recording duration /
  wall time.
Threads are pinned to one before numpy loads (OMP/OpenBLAS/MKL) and OpenCV is set to one thread.

Target: <= 2 ms per frame, >= 50x real time at 10 fps.

Run: python -m bench.replay_speed [--seconds 120] [--scenario gtcs] [--rec DIR]
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from appliance.core import CoreMonitor, CoreParams
from appliance.recording import open_recording


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--scenario", default="gtcs")
    ap.add_argument("--rec", help="use this recording instead of simulating one")
    ap.add_argument("--passes", type=int, default=3, help="timing passes (the best is reported)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    tmp = None
    try:
        if args.rec:
            path = Path(args.rec)
        else:
            from appliance.sim import simulate
            tmp = Path(tempfile.mkdtemp(prefix="nocturne_speed_"))
            path = tmp / "rec"
            t0 = time.perf_counter()
            simulate(args.scenario, path, seed=3, seconds=args.seconds, fps=10, res=(160, 120))
            print(f"simulated {args.scenario}, {args.seconds:g} s in {time.perf_counter() - t0:.1f} s")
        rec = open_recording(path)
        k = rec.intrinsics
        print(f"recording: {len(rec)} frames, {k.width}x{k.height}, {rec.fps:g} fps, {rec.duration_s:.1f} s, "
              f"depth {rec.depth.dtype}")
        frames = [(t, d) for _, t, d in rec.iter_frames()]

        best_core, best_loop = None, None
        for _ in range(args.passes):
            mon = CoreMonitor(k, CoreParams())
            per = np.empty(len(frames))
            cpu = np.empty(len(frames))
            valid = 0
            for i, (t, d) in enumerate(frames):
                t0, c0 = time.perf_counter(), time.thread_time()
                s, _ = mon.step(d, t)
                per[i] = time.perf_counter() - t0
                cpu[i] = time.thread_time() - c0
                valid += s.valid
            if best_core is None or np.median(cpu) < np.median(best_core[1]):
                best_core = (per, cpu, valid)
            mon = CoreMonitor(k, CoreParams())
            t0, c0 = time.perf_counter(), time.process_time()
            for _, t, d in rec.iter_frames():
                mon.step(d, t)
            wall, cput = time.perf_counter() - t0, time.process_time() - c0
            if best_loop is None or cput < best_loop[1]:
                best_loop = (wall, cput)
        per, cpu, valid = best_core
        print(f"machine load average (1 min): {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; CPU time is "
              "this thread's own, wall time includes waiting for a core")
        first_cal = int(np.argmax(cpu))
        for name, arr in (("CPU ", cpu), ("wall", per)):
            steady = np.delete(arr, first_cal) * 1e3
            print(f"core only, one thread, {name}: median {np.median(steady):.3f} ms/frame, mean "
                  f"{np.mean(steady):.3f}, p99 {np.percentile(steady, 99):.3f}, max {np.max(steady):.2f} "
                  f"(calibration frame {1e3 * arr[first_cal]:.1f} ms); mean incl. calibration and refinement "
                  f"{1e3 * np.mean(arr):.3f} ms -> {rec.duration_s / arr.sum():.0f}x real time")
        print(f"{valid}/{len(per)} frames valid")
        wall, cput = best_loop
        print(f"replay loop (memory-mapped read + float16->float32 + core): CPU {1e3 * cput / len(rec):.3f} ms/frame "
              f"-> {rec.duration_s / cput:.0f}x real time; wall {1e3 * wall / len(rec):.3f} ms/frame -> "
              f"{rec.duration_s / wall:.0f}x real time at {rec.fps:g} fps")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
