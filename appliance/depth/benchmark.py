"""Depth-stage speed measurement: FLOPs from the ONNX graph, matmul peak, stage vs bare session, peak RSS.

Each timed configuration runs in its own subprocess (`python -m appliance.depth.benchmark worker ...`) so
that its peak RSS is its own and not the sum of everything measured before it. The FLOP count needs the
`onnx` package (export or bench extra); the timing workers need only the runtime.
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

# The geometry the issue fixes for the bed-crop target: camera 2 m above a 2 m × 0.9 m bed, 70° HFOV, 640×480.
GEOMETRY = {"distance_m": 2.0, "hfov_deg": 70.0, "width": 640, "height": 480, "bed_length_m": 2.0, "bed_width_m": 0.9,
                "margin": 0.10}


# ------------------------------------------------------------------------------------------------ FLOPs


def _dims(vi):
    return [d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim]


def count_flops(model_path):
    """Floating-point operations of one inference (2 per multiply-add) of MatMul/Gemm/Conv-type nodes.

    Shapes come from ONNX shape inference on the fixed-size graph. Quantised variants (MatMulInteger,
    QLinearMatMul, ConvInteger, QLinearConv) count the same arithmetic. Element-wise ops, softmax and
    layer norms are left out (a few % of DAV2-S), so the achieved GFLOP/s is slightly understated.
    """
    import onnx
    from onnx import numpy_helper, shape_inference

    model = shape_inference.infer_shapes(onnx.load(os.fspath(model_path)), data_prop=True)
    g = model.graph
    shapes = {}
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        shapes[vi.name] = _dims(vi)
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
    consts = {init.name: init for init in g.initializer}
    total, unknown = 0, 0
    for node in g.node:
        op = node.op_type
        try:
            if op in ("MatMul", "MatMulInteger", "QLinearMatMul"):
                a_name, b_name = (node.input[0], node.input[3]) if op == "QLinearMatMul" else node.input[:2]
                a, b = shapes[a_name], shapes[b_name]
                if len(b) == 1:
                    b = b + [1]
                m, k, n = (a[-2] if len(a) >= 2 else 1), a[-1], b[-1]
                batch = a[:-2] if len(a) > len(b) else b[:-2]
                total += 2 * m * k * n * int(np.prod([x for x in batch], dtype=np.int64) if batch else 1)
            elif op == "Gemm":
                a, b = shapes[node.input[0]], shapes[node.input[1]]
                trans_a = any(at.name == "transA" and at.i for at in node.attribute)
                m, k = (a[1], a[0]) if trans_a else (a[0], a[1])
                trans_b = any(at.name == "transB" and at.i for at in node.attribute)
                n = b[0] if trans_b else b[1]
                total += 2 * m * k * n
            elif op in ("Conv", "ConvInteger", "QLinearConv", "ConvTranspose"):
                w_name = node.input[3] if op == "QLinearConv" else node.input[1]
                w = shapes[w_name] if w_name in shapes else list(numpy_helper.to_array(consts[w_name]).shape)
                out = shapes[node.output[0]]
                groups = next((at.i for at in node.attribute if at.name == "group"), 1)
                if op == "ConvTranspose":
                    x = shapes[node.input[0]]
                    total += 2 * x[0] * x[1] * int(np.prod(x[2:])) * (w[1]) * int(np.prod(w[2:]))
                else:
                    total += 2 * out[0] * out[1] * int(np.prod(out[2:])) * w[1] * int(np.prod(w[2:]))
                del groups  # w[1] is already C_in / groups
        except (KeyError, TypeError, IndexError):
            unknown += 1
    return int(total), unknown


# ------------------------------------------------------------------------------------------ matmul peak


def matmul_peak_gflops(threads, m=2048, k=1024, n=1024, repeats=15):
    """Best GFLOP/s of one large fp32 MatMul in onnxruntime (same MLAS kernels as the model) at `threads`."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from .session import session_options

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["A", "B"], ["C"])], "peak",
        [helper.make_tensor_value_info("A", TensorProto.FLOAT, [m, k]),
         helper.make_tensor_value_info("B", TensorProto.FLOAT, [k, n])],
        [helper.make_tensor_value_info("C", TensorProto.FLOAT, [m, n])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    sess = ort.InferenceSession(model.SerializeToString(), sess_options=session_options(threads),
                                providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {"A": rng.standard_normal((m, k), dtype=np.float32), "B": rng.standard_normal((k, n), dtype=np.float32)}
    del onnx
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, feeds)
        best = min(best, time.perf_counter() - t)
    return 2.0 * m * k * n / best / 1e9


def numpy_peak_gflops(m=2048, k=1024, n=1024, repeats=10):
    """Best GFLOP/s of numpy's BLAS matmul (threads set by the caller's environment)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2.0 * m * k * n / best / 1e9


# ---------------------------------------------------------------------------------------------- geometry


def bed_roi(geometry=GEOMETRY):
    """Camera intrinsics and the bed rectangle (+margin) in camera pixels for the issue's reference geometry.

    The camera looks straight down at the bed from `distance_m`, the bed's length along the image x axis.
    Returns (Intrinsics, Rect, metres per camera pixel on the mattress).
    """
    from ..recording import Intrinsics
    from .preprocess import Rect

    g = geometry
    intr = Intrinsics.from_fov(g["width"], g["height"], g["hfov_deg"])
    m_per_px = g["distance_m"] / intr.fx
    w_px = g["bed_length_m"] * (1 + g["margin"]) / m_per_px
    h_px = g["bed_width_m"] * (1 + 2 * g["margin"]) / m_per_px
    cx, cy = g["width"] / 2.0, g["height"] / 2.0
    rect = Rect(round(cx - w_px / 2), round(cy - h_px / 2), round(cx + w_px / 2),
                round(cy + h_px / 2))
    return intr, rect, m_per_px


# ---------------------------------------------------------------------------------------------- workers


def _frames(n, height, width, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.integers(20, 200, size=(height, width, 3), dtype=np.uint8)
    return [np.roll(base, 3 * i, axis=1) for i in range(n)]


def _rss_mb():
    """Peak resident set of this process image, MB. VmHWM, not getrusage: ru_maxrss survives fork+exec, so a
    worker started by a large parent would report the parent's peak."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(mode, model, threads, frames, roi):
    """Run in a fresh process: time `frames` inferences; returns a dict (JSON-able)."""
    from ..recording import Intrinsics
    from .metric import DisparityScale
    from .preprocess import Rect
    from .session import DepthEstimator, DepthStage

    g = GEOMETRY
    intr = Intrinsics.from_fov(g["width"], g["height"], g["hfov_deg"])
    imgs = _frames(4, g["height"], g["width"])
    rss0 = _rss_mb()
    result = {"mode": mode, "threads": threads, "frames": frames, "rss_before_model_mb": rss0}
    stage = bare = None
    if mode in ("stage", "overhead"):
        stage = DepthStage(DepthEstimator(model, threads=threads), scale=DisparityScale(1.0, 0.0, "bench"))
        if roi:
            stage.set_roi(Rect(*roi))
        rect = stage.estimator.input_rect((g["height"], g["width"]), stage._crop(imgs[0]))
        result["input_rect"] = [rect.x0, rect.y0, rect.x1, rect.y1]
    if mode in ("bare", "overhead"):
        import onnxruntime as ort

        from .manifest import read_manifest

        m = read_manifest(model)
        # Bare: onnxruntime's defaults with only the thread count set, so the stage's own options are on trial too.
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        bare = ort.InferenceSession(model, sess_options=so, providers=["CPUExecutionProvider"])
        feed = {m.input_name: np.random.default_rng(0).standard_normal(
            (1, 3, m.input_height, m.input_width), dtype=np.float32)}
    t_stage, t_bare = [], []
    for i in range(frames + 2):  # two warm-up rounds: first runs allocate and pre-pack weights
        if stage is not None:
            t = time.perf_counter()
            stage.process(imgs[i % len(imgs)], intr)
            if i >= 2:
                t_stage.append(time.perf_counter() - t)
        if bare is not None:
            t = time.perf_counter()
            bare.run(None, feed)
            if i >= 2:
                t_bare.append(time.perf_counter() - t)
    if t_stage:
        result["stage_ms"] = [1e3 * x for x in t_stage]
    if t_bare:
        result["bare_ms"] = [1e3 * x for x in t_bare]
    result["peak_rss_mb"] = _rss_mb()
    return result


def run_worker(mode, model, threads, frames, roi=None, timeout=1800):
    """`worker` in a subprocess; returns its dict. The parent's RSS does not count."""
    cmd = [sys.executable, "-m", "appliance.depth.benchmark", "worker", "--mode", mode, "--model", os.fspath(model),
           "--threads", str(threads), "--frames", str(frames)]
    if roi:
        cmd += ["--roi", ",".join(str(int(v)) for v in roi)]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, check=False)
    if p.returncode != 0:
        from ..errors import ModelError

        raise ModelError(f"{model}: benchmark worker failed ({p.returncode}): {p.stderr.strip()[-800:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def bench_model(model, threads=2, frames=10, roi=None, peak=None):
    """All figures for one model file: the dict `nocturne bench depth --json` prints."""
    from .manifest import read_manifest

    m = read_manifest(model)
    flops, unknown = count_flops(model)
    if peak is None:
        peak = matmul_peak_gflops(threads)
    ov = run_worker("overhead", model, threads, frames, roi)
    rs = run_worker("stage", model, threads, max(3, frames // 3), roi)
    stage_ms = float(np.median(ov["stage_ms"]))
    bare_ms = float(np.median(ov["bare_ms"]))
    gflops = flops / 1e9
    out = {
        "model": os.fspath(model), "kind": m.kind, "precision": m.precision,
        "input": f"{m.input_width}x{m.input_height}", "threads": threads, "frames": frames,
        "roi": list(roi) if roi else None, "input_rect": ov.get("input_rect"),
        "ms_per_frame": stage_ms, "bare_ms_per_frame": bare_ms,
        "frames_per_s": 1e3 / stage_ms, "overhead_pct": 100.0 * (stage_ms / bare_ms - 1.0),
        "gflops_per_frame": gflops, "uncounted_nodes": unknown,
        "achieved_gflops": gflops / (bare_ms / 1e3), "peak_gflops": peak,
        "fraction_of_peak": gflops / (bare_ms / 1e3) / peak,
        # Best frames: on a shared machine the fastest frame is the closest to an uncontended one, and the
        # peak is a best-of too, so best/best is the like-for-like efficiency; median/best is conservative.
        "best_ms_per_frame": float(np.min(ov["stage_ms"])), "best_bare_ms_per_frame": float(np.min(ov["bare_ms"])),
        "fraction_of_peak_best": gflops / (float(np.min(ov["bare_ms"])) / 1e3) / peak,
        "peak_rss_mb": rs["peak_rss_mb"], "rss_before_model_mb": rs["rss_before_model_mb"],
        "file_mb": os.path.getsize(model) / 1e6,
    }
    if ov.get("input_rect"):
        from ..recording import Intrinsics

        g = GEOMETRY
        intr = Intrinsics.from_fov(g["width"], g["height"], g["hfov_deg"])
        x0, _y0, x1, _y1 = ov["input_rect"]
        # Metres on the mattress per model pixel: camera pixels per model pixel × metres per camera pixel.
        out["bed_cm_per_pixel"] = 100.0 * (x1 - x0) / m.input_width * g["distance_m"] / intr.fx
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m appliance.depth.benchmark")
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("worker")
    w.add_argument("--mode", choices=("stage", "bare", "overhead"), required=True)
    w.add_argument("--model", required=True)
    w.add_argument("--threads", type=int, default=2)
    w.add_argument("--frames", type=int, default=10)
    w.add_argument("--roi", default=None)
    pk = sub.add_parser("peak")
    pk.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    if args.cmd == "worker":
        roi = tuple(int(v) for v in args.roi.split(",")) if args.roi else None
        print(json.dumps(worker(args.mode, args.model, args.threads, args.frames, roi)))
    else:
        print(json.dumps({"ort_matmul_gflops": matmul_peak_gflops(args.threads),
                          "numpy_matmul_gflops": numpy_peak_gflops()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
