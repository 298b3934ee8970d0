"""Depth-stage speed on this machine: input sizes x precisions of a random full-size DAV2-Small, and the bed crop.

    PYTHONPATH=. python bench/depth.py [--sizes 518,308,266,210,bed] [--precisions fp32,dynamic,static]
                                       [--threads 2] [--frames 10] [--workdir DIR] [--json OUT.json]

Speed does not depend on the weights, so random weights of the exact architecture give honest figures
(depth *quality* is unknown without real weights). Models are exported once into --workdir and reused.
Each figure comes from fresh subprocesses (see appliance/depth/benchmark.py): ms/frame of the project's
depth stage and of a bare onnxruntime session alternating frame by frame (so machine load hits both alike),
and the stage's peak RSS alone. The machine is shared: the load average is printed with the figures.
"""

import argparse
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from appliance.depth import benchmark, export
from appliance.depth.manifest import manifest_path

# Bed-crop models: the bed + margin of the reference geometry is 502x246 camera pixels (aspect 2.04); both
# sizes stay under 1.5 cm per model pixel on the mattress (210x98: ~1.1 cm, 168x84: ~1.3 cm).
BED_SIZES = {"bed": (98, 210), "bed-small": (84, 168)}


def _size(name):
    if name in BED_SIZES:
        return BED_SIZES[name]
    n = int(name)
    return n, n


def effective_resolution():
    """What the reference geometry gives: camera metres per pixel, bed extent in pixels, model size needed."""
    intr, rect, m_per_px = benchmark.bed_roi()
    g = benchmark.GEOMETRY
    need_w = g["bed_length_m"] * (1 + g["margin"]) / 0.015
    return {"camera_cm_per_pixel": 100 * m_per_px, "bed_roi_px": [rect.x0, rect.y0, rect.x1, rect.y1],
            "bed_roi_size_px": [rect.width, rect.height],
            "model_width_for_1.5cm": math.ceil(need_w / 14) * 14,
            "full_frame_width_for_1.5cm": math.ceil(g["width"] * m_per_px / 0.015 / 14) * 14,
            "fx": intr.fx}


def ensure_model(workdir, size_name, precision, seed=0):
    h, w = _size(size_name)
    path = os.path.join(workdir, f"dav2s-{w}x{h}-{precision}.onnx")
    if not (os.path.isfile(path) and os.path.isfile(manifest_path(path))):
        t = time.time()
        export.export_model(path, h, w, random_arch="small", quantize={"fp32": "none"}.get(precision, precision),
                            calibration_frames=4, seed=seed)
        print(f"  exported {os.path.basename(path)} in {time.time() - t:.0f} s", file=sys.stderr)
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="518,308,266,210,bed,bed-small")
    p.add_argument("--precisions", default="fp32,dynamic,static")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--workdir", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "nocturne-bench-depth"))
    p.add_argument("--json", default=None, metavar="OUT.json")
    args = p.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)

    geo = effective_resolution()
    print(f"reference geometry: camera 2 m from a 2 x 0.9 m bed, 70° HFOV, 640x480: "
          f"{geo['camera_cm_per_pixel']:.3f} cm per camera pixel; bed+margin ROI {geo['bed_roi_size_px']} px; "
          f"1.5 cm/px needs a {geo['model_width_for_1.5cm']} px wide bed-crop model or a "
          f"{geo['full_frame_width_for_1.5cm']} px wide full-frame model")
    peak = benchmark.matmul_peak_gflops(args.threads)
    print(f"matmul peak (onnxruntime MatMul 2048x1024x1024 fp32, {args.threads} threads, best of 15): "
          f"{peak:.1f} GFLOP/s; load average {os.getloadavg()[0]:.2f}")
    _, rect, _ = benchmark.bed_roi()
    results = []
    header = (f"{'input':>9} {'prec':>12} {'GFLOP':>6} {'stage ms':>9} {'bare ms':>8} {'ovh %':>6} {'fps':>6} "
              f"{'GFLOP/s':>8} {'%peak':>6} {'best ms':>8} {'%pk best':>8} {'RSS MB':>7} {'file MB':>7} "
              f"{'bed cm/px':>9} {'load':>5}")
    print(header)
    for size_name in args.sizes.split(","):
        for prec in args.precisions.split(","):
            path = ensure_model(args.workdir, size_name, prec)
            roi = (rect.x0, rect.y0, rect.x1, rect.y1) if size_name in BED_SIZES else None
            # Peak re-measured next to each configuration: the machine's load drifts.
            r = benchmark.bench_model(path, threads=args.threads, frames=args.frames, roi=roi)
            r["size_name"], r["load_avg_1min"] = size_name, os.getloadavg()[0]
            results.append(r)
            print(f"{r['input']:>9} {r['precision']:>12} {r['gflops_per_frame']:6.1f} {r['ms_per_frame']:9.1f} "
                  f"{r['bare_ms_per_frame']:8.1f} {r['overhead_pct']:+6.1f} {r['frames_per_s']:6.2f} "
                  f"{r['achieved_gflops']:8.1f} {100 * r['fraction_of_peak']:6.1f} {r['best_ms_per_frame']:8.1f} "
                  f"{100 * r['fraction_of_peak_best']:8.1f} {r['peak_rss_mb']:7.1f} "
                  f"{r['file_mb']:7.1f} {r.get('bed_cm_per_pixel', float('nan')):9.2f} {r['load_avg_1min']:5.2f}",
                  flush=True)
    by = {(r["size_name"], r["precision"]): r for r in results}
    for bed in BED_SIZES:
        for prec in ("fp32", "int8-dynamic", "int8-static"):
            if (bed, prec) in by and ("266", prec) in by:
                b, f = by[(bed, prec)], by[("266", prec)]
                print(f"bed crop {bed} ({b['input']}, {b['bed_cm_per_pixel']:.2f} cm/px) vs full frame 266² "
                      f"({f['bed_cm_per_pixel']:.2f} cm/px), {prec}: {b['frames_per_s']:.2f} vs "
                      f"{f['frames_per_s']:.2f} frames/s = x{b['frames_per_s'] / f['frames_per_s']:.2f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"geometry": geo, "peak_gflops": peak, "results": results}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
