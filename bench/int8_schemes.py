"""int8 error and speed of each int8 scheme (appliance.depth.quantize.SCHEMES) on this machine.

    python -m bench.int8_schemes [--size 266] [--config small] [--rounds 5] [--threads 2]
                                              [--workdir DIR] [--json OUT.json]

One random-weights DAV2 export (speed does not depend on the weights; the error inside the network is the
residual stream after every block, export.compare_outputs, which a random model does not hide), quantised
dynamic int8 in every scheme. Error: max over two simulator renders (full view and bed crop each) of
|int8 - fp32| / max |fp32|. Speed: ms/frame of a pinned session per model, interleaved round by round in one
process (machine load hits all alike), median of the rounds. The CPU's int8-relevant flags are printed with
the figures: without VNNI on x86 the full-range u8s8 scheme saturates.
"""

import argparse
import json
import os
import platform
import sys
import tempfile
import time


import numpy as np

from appliance.depth import export, quantize


def _session(path, threads, hw):
    import onnxruntime as ort

    from appliance.depth.session import pin_input_size, session_options

    so = session_options(threads)
    pin_input_size(so, hw)
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=266)
    ap.add_argument("--config", choices=("small", "tiny"), default="small")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workdir")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    work = args.workdir or tempfile.mkdtemp(prefix="int8-schemes-")
    os.makedirs(work, exist_ok=True)
    fp32 = os.path.join(work, f"{args.config}-{args.size}.onnx")
    if not os.path.exists(fp32):
        export.export_model(fp32, args.size, args.size, random_arch=args.config)
    models = {"fp32": fp32}
    for scheme in quantize.SCHEMES:
        models[scheme] = os.path.join(work, f"{args.config}-{args.size}-{scheme}.onnx")
        if not os.path.exists(models[scheme]):
            quantize.quantize_dynamic_model(fp32, models[scheme], scheme)
    flags = quantize.cpu_flags()
    int8_flags = sorted(f for f in flags if f in ("sse4_1", "avx2", "avx512f", "avx512bw", "asimddp")
                        or f in quantize.VNNI_FLAGS)
    tensors = quantize.calibration_tensors(quantize.calibration_frames(2, 480, 640, seed=11), args.size, args.size)
    error = {s: max(export.compare_outputs(fp32, models[s], x=t) for t in tensors) for s in quantize.SCHEMES}
    hw = (args.size, args.size)
    sessions = {name: _session(p, args.threads, hw) for name, p in models.items()}
    x = tensors[0]
    times = {name: [] for name in models}
    for name, s in sessions.items():   # warm-up
        s.run(None, {"pixel_values": x})
    for r in range(args.rounds):
        order = list(models) if r % 2 == 0 else list(models)[::-1]
        for name in order:
            t0 = time.perf_counter()
            sessions[name].run(None, {"pixel_values": x})
            times[name].append(1e3 * (time.perf_counter() - t0))
    result = {"machine": platform.machine(), "cpu_flags": int8_flags, "size": args.size, "config": args.config,
              "threads": args.threads, "rounds": args.rounds, "load": os.getloadavg()[0],
              "ms_per_frame": {k: round(float(np.median(v)), 1) for k, v in times.items()},
              "error_inside_network": {k: round(v, 5) for k, v in error.items()},
              "saturates_here": {s: bool(quantize.saturation_warning("int8-dynamic", s)) for s in quantize.SCHEMES}}
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
