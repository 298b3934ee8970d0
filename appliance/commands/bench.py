"""`nocturne bench depth --model FILE.onnx [--json]`: speed figures of the depth stage (more benches may join)."""

import json


def register(sub):
    p = sub.add_parser("bench", help="measure the speed of a pipeline stage on this machine")
    bsub = p.add_subparsers(dest="bench_command", metavar="STAGE", required=True)
    d = bsub.add_parser(
        "depth", help="depth stage vs a bare onnxruntime session: ms/frame, GFLOP/s, matmul peak, peak RSS",
        description="Times the project's depth stage (pre-processing, inference, metric conversion) and a bare "
                    "onnxruntime session on the same model and threads, each in a fresh subprocess. Needs the "
                    "`onnx` package to count FLOPs.")
    d.add_argument("--model", required=True, metavar="FILE.onnx")
    d.add_argument("--threads", type=int, default=2)
    d.add_argument("--provider", default="cpu", choices=("cpu", "openvino", "auto"),
                   help="[depth] provider; the bare session gets the same execution providers")
    d.add_argument("--frames", type=int, default=10, help="timed frames per measurement (after 2 warm-up)")
    d.add_argument("--frames-in-flight", type=int, default=None, metavar="N",
                   help="[depth] frames_in_flight: N frames at once (at most --threads), threads / N intra-op "
                        "threads each (times are then per frame of throughput; the latency line gives a frame's "
                        "own time); default: the config's default")
    d.add_argument("--bed-crop", action="store_true",
                   help="infer on the bed region of the reference geometry (2 m, 70° HFOV, 640x480, 2 x 0.9 m bed)")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.set_defaults(func=run_depth)


def run_depth(args):
    from ..depth import benchmark
    from ..errors import ModelError, UsageError

    if args.frames_in_flight is None:
        from ..config import DepthSettings
        args.frames_in_flight = DepthSettings().frames_in_flight
    if args.threads < 1 or args.frames < 1 or args.frames_in_flight < 1:
        raise UsageError(f"--threads {args.threads}, --frames {args.frames} and --frames-in-flight "
                         f"{args.frames_in_flight} must be >= 1")
    try:
        import onnx  # noqa: F401  (FLOP counting reads the graph)
    except ImportError:
        raise ModelError("nocturne bench depth needs the `onnx` package: pip install 'nocturne[export]'") from None
    from ..depth.session import DepthEstimator

    # start-up checks: a clear error before timing anything
    DepthEstimator(args.model, threads=args.threads, provider=args.provider)
    roi = None
    if args.bed_crop:
        _, rect, _ = benchmark.bed_roi()
        roi = (rect.x0, rect.y0, rect.x1, rect.y1)
    r = benchmark.bench_model(args.model, threads=args.threads, frames=args.frames, roi=roi, provider=args.provider,
                              in_flight=args.frames_in_flight)
    if args.json:
        print(json.dumps(r, sort_keys=True))
        return 0
    print(f"{r['model']}: {r['kind']} {r['input']} {r['precision']}, {r['threads']} threads, {r['frames']} frames, "
          f"{r['frames_in_flight']} in flight, {' + '.join(r['providers'])}")
    print(f"  depth stage     {r['ms_per_frame']:8.1f} ms/frame  {r['frames_per_s']:6.2f} frames/s")
    print(f"  bare session    {r['bare_ms_per_frame']:8.1f} ms/frame  overhead {r['overhead_pct']:+.1f} %")
    if r["frames_in_flight"] > 1:
        print(f"  latency         {r['latency_ms']:8.1f} ms per frame, {r['frames_in_flight']} frames at once")
    print(f"  arithmetic      {r['gflops_per_frame']:8.2f} GFLOP/frame  {r['achieved_gflops']:6.1f} GFLOP/s = "
          f"{100 * r['fraction_of_peak']:.0f} % of matmul peak {r['peak_gflops']:.1f} GFLOP/s (its best run; "
          f"{100 * r['fraction_of_peak_median']:.0f} % of its median run {r['peak_median_gflops']:.1f})")
    print(f"  peak RSS        {r['peak_rss_mb']:8.1f} MB (stage alone, fresh process)")
    if "bed_cm_per_pixel" in r:
        print(f"  bed resolution  {r['bed_cm_per_pixel']:8.2f} cm per model pixel (reference geometry)")
    return 0
