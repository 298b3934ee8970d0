"""`nocturne model export ...` (workstation: DAV2 -> ONNX + manifest) and `nocturne model check FILE.onnx`."""

import argparse
import json


def register(sub):
    p = sub.add_parser("model", help="export a depth model to ONNX, or check an exported one")
    msub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)

    e = msub.add_parser(
        "export", help="DAV2 checkpoint or random weights -> FILE.onnx + FILE.json manifest (needs the export extra)",
        description="Export Depth-Anything-V2 to ONNX (opset 18) and write its manifest. The graph's input size "
                    "stays dynamic unless --fixed-size: --size is the whole view's size, and the bed crop runs "
                    "at its own, smaller size. "
                    "Never downloads: give a local checkpoint directory (transformers format) or the official "
                    ".pth file; see docs/depth-model.md.")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="PATH",
                     help="local transformers directory (e.g. Depth-Anything-V2-Small-hf) or official .pth")
    src.add_argument("--random-weights", nargs="?", const="", metavar="small|tiny",
                     help="random weights of the DAV2 architecture, for tests and speed figures only")
    e.add_argument("--config", choices=("small", "tiny"),
                   help="architecture for --random-weights (same as --random-weights small|tiny)")
    e.add_argument("--kind", choices=("relative", "metric"),
                   help="relative (disparity) or metric (metres) head; needed for an official metric .pth")
    e.add_argument("--size", required=True, metavar="N|WxH",
                   help="input for the whole camera view in pixels, multiples of 14: 266, or 308x224")
    e.add_argument("--fixed-size", action="store_true",
                   help="fix the graph at --size (the bed crop is then letterboxed into it: no speed-up)")
    e.add_argument("--quantize", choices=("none", "dynamic", "static"), default="none",
                   help="int8: dynamic (weights) or static QDQ calibrated on simulator grey/IR bedroom renders")
    e.add_argument("--optimize", action=argparse.BooleanOptionalAction, default=True,
                   help="fold LayerScale into the linear layers, drop the all-zero attention mask, fuse Gelu and "
                        "each attention block into one kernel; checked against the unoptimised graph, or the "
                        "export fails (0.87-0.93x the time per frame at 266², docs/depth-model.md). On by "
                        "default; --no-optimize exports the graph as traced")
    e.add_argument("--int8-scheme", choices=("u8s8-reduce-range", "u8s8", "u8u8"), default=None,
                   help="int8 arithmetic for --quantize (default u8s8-reduce-range: accurate on every CPU; u8s8 "
                        "saturates on x86 without VNNI; u8u8 is slower on x86); recorded in the manifest")
    e.add_argument("--calibration-frames", type=int, default=8, metavar="N", help="frames for --quantize static")
    e.add_argument("--seed", type=int, default=0, help="seed for random weights and calibration frames")
    e.add_argument("--out", required=True, metavar="FILE.onnx")
    e.set_defaults(func=run_export)

    c = msub.add_parser("check", help="verify FILE.onnx against its manifest and run one inference")
    c.add_argument("file", metavar="FILE.onnx")
    c.add_argument("--threads", type=int, default=2)
    c.set_defaults(func=run_check)


def parse_size(text):
    """'266' -> (266, 266); '210x98' (width x height) -> (98, 210) as (height, width)."""
    from ..errors import UsageError

    try:
        if "x" in text.lower():
            w, h = (int(v) for v in text.lower().split("x"))
        else:
            w = h = int(text)
    except ValueError:
        raise UsageError(f"--size {text!r}: expected N or WIDTHxHEIGHT, e.g. 266 or 210x98") from None
    if w <= 0 or h <= 0 or w % 14 or h % 14:
        raise UsageError(f"--size {text}: both sides must be positive multiples of 14 (ViT patch), "
                         f"e.g. {max(14, round(w / 14) * 14)}x{max(14, round(h / 14) * 14)}")
    return h, w


def run_export(args):
    from ..depth import export
    from ..errors import UsageError

    height, width = parse_size(args.size)
    random_arch = None
    if args.random_weights is not None:
        if args.random_weights and args.config and args.random_weights != args.config:
            raise UsageError(f"--random-weights {args.random_weights} contradicts --config {args.config}")
        random_arch = args.random_weights or args.config or "small"
        if random_arch not in export.RANDOM_CONFIGS:
            raise UsageError(f"--random-weights {random_arch!r}; allowed: small, tiny")
    elif args.config:
        raise UsageError("--config small|tiny only goes with --random-weights")
    if not args.out.endswith(".onnx"):
        raise UsageError(f"--out {args.out!r}: must end in .onnx (the manifest is written beside it as .json)")
    if args.int8_scheme and args.quantize == "none":
        raise UsageError("--int8-scheme only goes with --quantize dynamic|static")
    if args.calibration_frames < 1:
        raise UsageError(f"--calibration-frames {args.calibration_frames}: must be >= 1")
    m = export.export_model(args.out, height, width, checkpoint=args.checkpoint, random_arch=random_arch,
                            kind=args.kind, quantize=args.quantize, optimize=args.optimize,
                            calibration_frames=args.calibration_frames, seed=args.seed,
                            dynamic=not args.fixed_size, int8_scheme=args.int8_scheme)
    print(json.dumps({"model": args.out, **m.to_json()}, indent=2, sort_keys=True))
    return 0


def run_check(args):
    import sys

    from ..depth.quantize import saturation_warning
    from ..depth.session import DepthEstimator

    est = DepthEstimator(args.file, threads=args.threads)
    m = est.manifest
    size = f"{m.input_width}x{m.input_height}" + (" (dynamic size)" if m.dynamic_size else "")
    print(f"{args.file}: OK ({m.kind}, {size}, {m.precision}, sha256 {m.sha256[:12]}…, "
          f"provider {est.providers[0]})")
    if m.precision.startswith("int8"):
        print(f"int8 scheme: {m.int8_scheme or 'unrecorded (an older export: full-range u8s8)'}")
    warning = saturation_warning(m.precision, m.int8_scheme)
    if warning:
        print(f"WARNING: {args.file}: {warning}", file=sys.stderr)
    return 0
