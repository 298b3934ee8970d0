"""Depth-stage speed on this machine: input sizes x precisions of a random full-size DAV2-Small, and the bed crop.

    python -m bench.depth [--sizes 518,308,266,210,bed] [--precisions fp32,dynamic,static]
                                       [--threads 2] [--frames 10] [--frames-in-flight 1,2]
                                       [--workdir DIR] [--json OUT.json]
                                       [--compare 266] [--compare-only]

--compare SIZES: fp32 plain vs fp32 --optimize (and the dynamic-size export of each, fixed per session as the
runtime does), interleaved in ONE process with the matmul peak (each run several times back to back per
round, so the peak is the steady one), FLOPs counted once on the plain fixed-size graph for all of them;
then each one's per-op profile.

Speed does not depend on the weights, so random weights of the exact architecture give honest figures
(depth *quality* is unknown without real weights). Models are exported once into --workdir and reused.
Each figure comes from fresh subprocesses (see appliance/depth/benchmark.py): ms/frame of the project's
depth stage, a bare onnxruntime session with the same options, onnxruntime with default options and the
matmul peak, alternating round by round in one process (so machine load hits all alike; ratios are medians
of per-round ratios), and the stage's peak RSS alone in several fresh processes. The machine is shared: the
load average is printed with the figures.
"""

import argparse
import json
import math
import os
import sys
import time

from appliance.depth import benchmark, export, flops
from appliance.depth.manifest import manifest_path
from bench import depth_compare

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


def _stale(path, precision):
    """A cached --optimize file from before the attention fusion (graph_opt) would measure the old passes."""
    if not precision.startswith("fp32opt"):
        return False
    import onnx

    return not any(n.op_type == "Attention" for n in onnx.load(path, load_external_data=False).graph.node)


def ensure_model(workdir, size_name, precision, seed=0, dynamic=False):
    """The random DAV2-Small file for (size, precision), exported once into `workdir`. Fixed-size by default:
    the FLOP count needs concrete shapes; `dynamic=True` gives the dynamic-size export the runtime uses."""
    h, w = _size(size_name)
    path = os.path.join(workdir, f"dav2s-{w}x{h}-{precision}{'-dyn' if dynamic else ''}.onnx")
    if not (os.path.isfile(path) and os.path.isfile(manifest_path(path))) or _stale(path, precision):
        t = time.time()
        quant = {"fp32": "none", "fp32opt": "none"}.get(precision, precision)
        export.export_model(path, h, w, random_arch="small", quantize=quant, optimize=precision == "fp32opt",
                            calibration_frames=4, seed=seed, dynamic=dynamic)
        print(f"  exported {os.path.basename(path)} in {time.time() - t:.0f} s", file=sys.stderr)
    return path


def _row(r):
    rss = r["peak_rss_mb_runs"]
    return (f"{r['input']:>9} {r['precision']:>12} {r['gflops_per_frame']:6.1f} {r['ms_per_frame']:8.1f} "
            f"{r['bare_ms_per_frame']:8.1f} {r['defaults_ms_per_frame']:8.1f} {r['cpu_ms_per_frame']:7.1f} "
            f"{r['bare_cpu_ms_per_frame']:7.1f} {r['defaults_cpu_ms_per_frame']:7.1f} {r['overhead_pct']:+6.1f} "
            f"{r['pre_post_ms']:6.2f} {r['frames_per_s']:6.2f} {r['achieved_gflops']:7.1f} {r['peak_gflops']:7.1f} "
            f"{100 * r['fraction_of_peak']:5.1f} {100 * r['fraction_of_peak_median']:5.1f} "
            f"{100 * r['fraction_of_peak_best']:6.1f} "
            f"{100 * r['fraction_of_peak_cpu']:6.1f} "
            f"{rss['min']:5.0f}/{rss['median']:3.0f}/{rss['max']:3.0f} {r['file_mb']:6.1f} "
            f"{r.get('bed_cm_per_pixel', float('nan')):6.2f} {r['load_avg_1min']:5.2f} {r['frames_in_flight']:3d} "
            f"{r['latency_ms']:7.1f}")


HEADER = (f"{'input':>9} {'prec':>12} {'GFLOP':>6} {'stage':>8} {'bare':>8} {'ortdflt':>8} {'cpu st':>7} "
          f"{'cpu br':>7} {'cpu df':>7} {'ovh%':>6} "
          f"{'pre+po':>6} {'fps':>6} {'GFLOP/s':>7} {'peak':>7} {'%peak':>5} {'%med':>5} {'%pkbst':>6} {'%pkcpu':>6} "
          f"{'RSS min/med/max':>15} {'fileMB':>6} {'cm/px':>6} {'load':>5} {'fif':>3} {'lat ms':>7}")
LEGEND = """columns: stage / bare / ortdflt = median ms per frame of the depth stage (pre-processing, inference,
metric conversion), a bare session with the stage's options on a ready tensor, and onnxruntime with default
options (threads only) — the three and the matmul peak alternate round by round in one process; cpu st /
cpu br / cpu df = the same three in CPU ms per frame (all threads; robust to other processes' load); ovh% =
median over rounds of stage/bare - 1; pre+po = the stage's own work per frame timed directly (stage minus the
session.run inside it), ms; GFLOP/s = counted MatMul/Conv FLOPs / bare time (median over rounds); peak =
better of onnxruntime MatMul 2048x1024x1024 fp32 and numpy, measured in the same rounds (median); %peak =
median over rounds of model GFLOP/s / that round's peak (its best run); %med = the same against the round's
median peak run (one statistic on both sides); %pkbst = best model frame / best peak; %pkcpu = the
same ratio in GFLOP per CPU-second (robust to load; does not charge idle waits, so an upper bound); RSS = peak
RSS MB of the stage alone in fresh processes (min/median/max); cm/px = metres on the mattress per model pixel
in the reference geometry (bed crop rows) or for the full frame; fif = [depth] frames_in_flight: frames
at once, threads / fif intra-op threads each, on the stage's one session and on the bare and defaults sessions
alike (stage / bare / ortdflt, cpu and fps are then per frame of throughput: a batch's wall time over its
frames); lat ms = a frame's own time in the stage (median)."""


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="518,308,266,210,bed,bed-small")
    p.add_argument("--precisions", default="fp32,fp32opt,dynamic,static",
                   help="fp32, fp32opt (fp32 exported with --optimize), dynamic, static (int8)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--provider", default="cpu", choices=("cpu", "openvino", "auto"),
                   help="[depth] provider of the matrix's stage and bare sessions (openvino: needs the "
                        "onnxruntime-openvino package in place of onnxruntime)")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--frames-in-flight", default="1,2",
                   help="[depth] frames_in_flight values (comma list): frames at once, threads / N intra-op "
                        "threads each")
    p.add_argument("--rss-runs", type=int, default=3, help="fresh processes for the peak RSS figure")
    p.add_argument("--profile", default="266", help="sizes (comma list, or 'none') whose fp32 time is broken "
                                                    "down per op type with onnxruntime's profiler")
    p.add_argument("--workdir", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "nocturne-bench-depth"))
    p.add_argument("--json", default=None, metavar="OUT.json")
    p.add_argument("--compare", default="266", help="sizes (comma list, or 'none') where fp32 plain and --optimize "
                                                    "are timed interleaved in one process")
    p.add_argument("--compare-frames", type=int, default=8, help="rounds of the --compare run")
    p.add_argument("--compare-repeat", type=int, default=5, help="back-to-back runs of each model per round")
    p.add_argument("--compare-peak-repeat", type=int, default=15, help="back-to-back peak MatMuls per round (the "
                                                                      "round's peak is their best: the steady peak)")
    p.add_argument("--compare-only", action="store_true", help="skip the matrix")
    args = p.parse_args(argv)
    os.makedirs(args.workdir, exist_ok=True)
    profile_sizes = set(args.profile.split(",")) if args.profile != "none" else set()

    geo = effective_resolution()
    print(f"reference geometry: camera 2 m from a 2 x 0.9 m bed, 70° HFOV, 640x480: "
          f"{geo['camera_cm_per_pixel']:.3f} cm per camera pixel; bed+margin ROI {geo['bed_roi_size_px']} px; "
          f"1.5 cm/px needs a {geo['model_width_for_1.5cm']} px wide bed-crop model or a "
          f"{geo['full_frame_width_for_1.5cm']} px wide full-frame model")
    peak = flops.matmul_peak_gflops(args.threads)
    print(f"matmul peak before the matrix (onnxruntime MatMul 2048x1024x1024 fp32, {args.threads} threads, best of "
          f"15): {peak:.1f} GFLOP/s; numpy {flops.numpy_peak_gflops():.1f}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    comparisons = []
    for size_name in ([] if args.compare == "none" else args.compare.split(",")):
        comparisons.append(compare(args.workdir, size_name, args.threads, args.compare_frames, args.compare_repeat,
                                   args.compare_peak_repeat))
    if args.compare_only:
        if args.json:
            with open(args.json, "w", encoding="utf-8") as f:
                json.dump({"geometry": geo, "peak_gflops_before": peak, "compare": comparisons}, f, indent=1)
        return 0
    print(LEGEND)
    print(f"[depth] provider = {args.provider}")
    _, rect, _ = benchmark.bed_roi()
    results = []
    print(HEADER)
    in_flight = [int(v) for v in args.frames_in_flight.split(",")]
    for size_name in args.sizes.split(","):
        for prec in args.precisions.split(","):
            path = ensure_model(args.workdir, size_name, prec)
            roi = (rect.x0, rect.y0, rect.x1, rect.y1) if size_name in BED_SIZES else None
            for n in in_flight:
                profile = size_name in profile_sizes and prec.startswith("fp32") and args.provider == "cpu" \
                    and n == 1
                r = benchmark.bench_model(path, threads=args.threads, frames=args.frames, roi=roi,
                                          rss_runs=args.rss_runs, provider=args.provider, in_flight=n)
                if profile:
                    depth_compare.add_profile(r, path, args.threads)
                r["size_name"], r["load_avg_1min"] = size_name, os.getloadavg()[0]
                if prec == "fp32opt":
                    r["precision"] = "fp32-opt"
                results.append(r)
                print(_row(r), flush=True)
                if "profile" in r:
                    _print_profile(r)
                    print(HEADER)
    by = {(r["size_name"], r["precision"]): r for r in results if r["frames_in_flight"] == in_flight[0]}
    for bed in BED_SIZES:
        for prec in ("fp32", "fp32-opt", "int8-dynamic", "int8-static"):
            if (bed, prec) in by and ("266", prec) in by:
                b, f = by[(bed, prec)], by[("266", prec)]
                print(f"bed crop {bed} ({b['input']}, {b['bed_cm_per_pixel']:.2f} cm/px) vs full frame 266² "
                      f"({f['bed_cm_per_pixel']:.2f} cm/px), {prec}: {b['frames_per_s']:.2f} vs "
                      f"{f['frames_per_s']:.2f} frames/s = x{b['frames_per_s'] / f['frames_per_s']:.2f} "
                      f"(target >= 5 frames/s at <= 1.5 cm/px: "
                      f"{'met' if b['frames_per_s'] >= 5 and b['bed_cm_per_pixel'] <= 1.5 else 'NOT met'})")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"geometry": geo, "peak_gflops_before": peak, "results": results, "compare": comparisons}, f,
                      indent=1)
    return 0


def compare(workdir, size_name, threads, frames, repeat=5, peak_repeat=15):
    """fp32 plain vs --optimize at one size, fixed-size and dynamic-size exports, interleaved in one process."""
    h, w = _size(size_name)
    paths = {"fp32": ensure_model(workdir, size_name, "fp32"),
             "fp32 --optimize": ensure_model(workdir, size_name, "fp32opt"),
             "fp32 dyn": ensure_model(workdir, size_name, "fp32", dynamic=True),
             "fp32 dyn --optimize": ensure_model(workdir, size_name, "fp32opt", dynamic=True)}
    # The stage does not spin ([depth] spin_threads = false): inside the daemon a spinning session's keyframes
    # took 1.10-1.12x as long (bench/soak.py). Alone, spinning saves the workers' wake-ups between kernels.
    paths["fp32 --optimize spin"] = paths["fp32 --optimize"] + depth_compare.SPIN_SUFFIX
    load0 = os.getloadavg()
    rows = depth_compare.compare_models(list(paths.values()), h, w, threads=threads, frames=frames, repeat=repeat,
                                    peak_repeat=peak_repeat)
    load1 = os.getloadavg()
    print(f"\nplain vs --optimize, {w}x{h} fp32, {threads} threads, {frames} rounds interleaved in one process "
          f"with the matmul peak ({repeat} model runs and {peak_repeat} peak runs back to back per round); "
          f"FLOPs counted on the plain fixed-size graph for all "
          f"({rows[0]['gflops_per_frame']:.2f} GFLOP); load average before {' '.join(f'{x:.2f}' for x in load0)}, "
          f"after {' '.join(f'{x:.2f}' for x in load1)}")
    print(f"  {'graph':22s} {'ms':>7s} {'best':>7s} {'cpu ms':>7s} {'GFLOP/s':>8s} {'peak':>7s} {'%peak':>6s} "
          f"{'%med':>6s} {'%best':>6s} {'%cpu':>6s} {'t/plain':>7s}")
    for name, r in zip(paths, rows):
        r["graph"] = name
        print(f"  {name:22s} {r['ms_per_frame']:7.1f} {r['best_ms']:7.1f} {r['cpu_ms_per_frame']:7.1f} "
              f"{r['achieved_gflops']:8.1f} {r['peak_gflops']:7.1f} {100 * r['fraction_of_peak']:6.1f} "
              f"{100 * r['fraction_of_peak_median']:6.1f} "
              f"{100 * r['fraction_of_peak_best']:6.1f} {100 * r['fraction_of_peak_cpu']:6.1f} "
              f"{r['time_vs_first']:7.3f}")
    r0 = rows[0]
    print(f"  steady peak per round (median / best): onnxruntime {r0['peak_ort_gflops']:.1f} / "
          f"{r0['peak_ort_best_gflops']:.1f}, numpy {r0['peak_numpy_gflops']:.1f} / {r0['peak_numpy_best_gflops']:.1f} "
          f"GFLOP/s; best frame vs onnxruntime's best peak: " + ", ".join(
              f"{name} {100 * r0['gflops_per_frame'] * 1e3 / r['best_ms'] / r0['peak_ort_best_gflops']:.1f} %"
              for name, r in zip(paths, rows)))
    print("  ms = median over rounds of each round's median run; %peak = median over rounds of that model "
          "GFLOP/s / the round's steady peak (best of its runs, better of onnxruntime and numpy MatMul "
          "2048x1024x1024); %med = the same against the round's median peak run (one statistic on both "
          "sides); %best = best frame / best peak run; %cpu = per CPU-second (an upper bound while "
          "CPU time < wall time)")
    profiles = {}
    for name in ("fp32", "fp32 --optimize"):
        prof = depth_compare.profile_ops(paths[name], threads)
        profiles[name] = prof
        total = prof["kernel_ms"]
        ops = sorted(prof["ms"].items(), key=lambda kv: -kv[1])
        print(f"  per op type, {name} (profiler, {prof['model_run_ms']:.0f} ms/run while profiled): "
              + ", ".join(f"{op} {ms:.1f} ms ({100 * ms / total:.1f} %)" for op, ms in ops))
    print(f"  load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    return {"size": [h, w], "rows": rows, "profiles": profiles, "load_before": load0, "load_after": load1}


def _print_profile(r):
    prof = r["profile"]
    print(f"  time per op category ({r['input']} {r['precision']}, onnxruntime profiler, {prof['model_run_ms']:.0f} "
          f"ms/run while profiled) vs FLOP share:")
    flop = {"matmul": r["matmul_gflops_per_frame"], "conv": r["conv_gflops_per_frame"]}
    total = r["gflops_per_frame"]
    for cat, share in sorted(prof["category_share"].items(), key=lambda kv: -kv[1]):
        f = flop.get(cat, 0.0)
        print(f"    {cat:12s} time {100 * share:5.1f} %   FLOPs {100 * f / total:5.1f} % ({f:5.2f} GFLOP)")
    ops = sorted(prof["ms"].items(), key=lambda kv: -kv[1])
    print("    by op type (ms/frame while profiled): " + ", ".join(f"{op} {ms:.1f}" for op, ms in ops))
    if "matmul_achieved_gflops" in r:
        print(f"    GEMM part alone (MatMul/Gemm FLOPs over their share of the bare time): "
              f"{r['matmul_achieved_gflops']:.1f} GFLOP/s = {100 * r['matmul_fraction_of_peak']:.0f} % of the "
              f"measured peak {r['peak_gflops']:.1f} ({100 * r['matmul_fraction_of_peak_cpu']:.0f} % per CPU-second); "
              f"conv part {r.get('conv_achieved_gflops', float('nan')):.1f} "
              f"GFLOP/s; whole model {r['achieved_gflops']:.1f} GFLOP/s = {100 * r['fraction_of_peak']:.0f} % "
              f"({100 * r['fraction_of_peak_cpu']:.0f} % per CPU-second)")


if __name__ == "__main__":
    sys.exit(main())
