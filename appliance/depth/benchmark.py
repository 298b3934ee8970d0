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
import tempfile
import threading
import time

import numpy as np

# The geometry the issue fixes for the bed-crop target: camera 2 m above a 2 m × 0.9 m bed, 70° HFOV, 640×480.
GEOMETRY = {"distance_m": 2.0, "hfov_deg": 70.0, "width": 640, "height": 480, "bed_length_m": 2.0, "bed_width_m": 0.9,
                "margin": 0.10}


# ------------------------------------------------------------------------------------------------ FLOPs


def _dims(vi):
    return [d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim]


def node_flops(model_path, size=None):
    """[(node name, op type, FLOPs or None if the shapes are unknown)] for MatMul/Gemm/Conv-type nodes.

    A dynamic-size graph is counted at `size` = (height, width), default its manifest's input size."""
    import onnx
    from onnx import numpy_helper, shape_inference

    model = onnx.load(os.fspath(model_path))
    dims = model.graph.input[0].type.tensor_type.shape.dim
    if any(not d.HasField("dim_value") for d in dims[2:]):
        if size is None:
            from .manifest import read_manifest

            m = read_manifest(model_path)
            size = (m.input_height, m.input_width)
        # onnx's shape inference cannot follow the exporter's Shape/Concat arithmetic to the DPT neck's
        # reshapes, so the shapes of a dynamic graph are taken from one onnxruntime run at `size`.
        shapes = _run_shapes(model, _FLOP_OPS, size)
    else:
        model = shape_inference.infer_shapes(model, data_prop=True)
        shapes = {}
        for vi in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
            shapes[vi.name] = _dims(vi)
    g = model.graph
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
    consts = {init.name: init for init in g.initializer}
    out = []
    for node in g.node:
        op = node.op_type
        if op not in _FLOP_OPS:
            continue
        try:
            out.append((node.name, op, _flops_of(node, shapes, consts, numpy_helper)))
        except (KeyError, TypeError, IndexError):
            out.append((node.name, op, None))
    return out


_FLOP_OPS = ("MatMul", "MatMulInteger", "QLinearMatMul", "Gemm", "Conv", "ConvInteger", "QLinearConv", "ConvTranspose",
             "Attention", "MultiHeadAttention")


def _run_shapes(model, ops, size):
    """{tensor: shape} of every non-constant input and output of `ops` nodes, from one onnxruntime run of
    `model` (an onnx ModelProto; not modified) on a (1, 3, *size) zero input."""
    import onnx
    import onnxruntime as ort

    m = onnx.ModelProto()
    m.CopyFrom(model)
    inits = {i.name for i in m.graph.initializer}
    have = {o.name for o in m.graph.output}
    want = sorted({t for n in m.graph.node if n.op_type in ops for t in list(n.input) + list(n.output)
                   if t and t not in inits and t not in have})
    m.graph.output.extend([onnx.ValueInfoProto(name=t) for t in want])  # untyped: int8 tensors too
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # keep every named tensor
    sess = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    inp = sess.get_inputs()[0]
    names = [o.name for o in sess.get_outputs()]
    values = sess.run(names, {inp.name: np.zeros((1, 3, *size), dtype=np.float32)})
    shapes = {n: list(v.shape) for n, v in zip(names, values)}
    shapes.update({i.name: list(i.dims) for i in m.graph.initializer})
    return shapes


def _flops_of(node, shapes, consts, numpy_helper):
    op = node.op_type
    if op in ("Attention", "MultiHeadAttention"):
        # graph_opt's fused attention counts what it replaced: QKᵀ and AV (2·S·S·hidden each, all heads) and,
        # for Attention, the Q/K/V projections it took in (MultiHeadAttention gets them as separate MatMuls).
        b, s, hidden = shapes[node.input[0]]
        s_kv = s if op == "Attention" else shapes[node.input[1]][1]
        proj = 2 * b * s * hidden * shapes[node.input[1]][1] if op == "Attention" else 0
        return proj + 4 * b * s * s_kv * hidden
    if op in ("MatMul", "MatMulInteger", "QLinearMatMul"):
        a_name, b_name = (node.input[0], node.input[3]) if op == "QLinearMatMul" else node.input[:2]
        a, b = shapes[a_name], shapes[b_name]
        if len(b) == 1:
            b = b + [1]
        m, k, n = (a[-2] if len(a) >= 2 else 1), a[-1], b[-1]
        batch = a[:-2] if len(a) > len(b) else b[:-2]
        return 2 * m * k * n * int(np.prod([x for x in batch], dtype=np.int64) if batch else 1)
    if op == "Gemm":
        a, b = shapes[node.input[0]], shapes[node.input[1]]
        trans_a = any(at.name == "transA" and at.i for at in node.attribute)
        m, k = (a[1], a[0]) if trans_a else (a[0], a[1])
        trans_b = any(at.name == "transB" and at.i for at in node.attribute)
        n = b[0] if trans_b else b[1]
        return 2 * m * k * n
    w_name = node.input[3] if op == "QLinearConv" else node.input[1]
    w = shapes[w_name] if w_name in shapes else list(numpy_helper.to_array(consts[w_name]).shape)
    if op == "ConvTranspose":
        x = shapes[node.input[0]]
        return 2 * x[0] * x[1] * int(np.prod(x[2:])) * (w[1]) * int(np.prod(w[2:]))
    out = shapes[node.output[0]]
    return 2 * out[0] * out[1] * int(np.prod(out[2:])) * w[1] * int(np.prod(w[2:]))  # w[1] = C_in / groups


def count_flops(model_path, size=None):
    """Floating-point operations of one inference (2 per multiply-add) of MatMul/Gemm/Conv-type nodes.

    Shapes come from ONNX shape inference on the fixed-size graph. Quantised variants (MatMulInteger,
    QLinearMatMul, ConvInteger, QLinearConv) count the same arithmetic. Element-wise ops, softmax and
    layer norms are left out (a few % of DAV2-S), so the achieved GFLOP/s is slightly understated.
    Returns (total FLOPs, number of such nodes whose shapes were unknown).
    """
    nodes = node_flops(model_path, size)
    return int(sum(f for _, _, f in nodes if f)), sum(1 for _, _, f in nodes if f is None)


def flops_by_kind(model_path, size=None):
    """FLOPs split into `matmul` (MatMul/Gemm: the ViT's linear layers and attention) and `conv` (Conv and
    ConvTranspose: patch embedding and the DPT head). The two categories of `op_category`. `size`: (H, W) of
    a dynamic-size graph, as in `count_flops`."""
    out = {"matmul": 0, "conv": 0}
    for _, op, f in node_flops(model_path, size):
        if f:
            out["conv" if "Conv" in op else "matmul"] += int(f)
    return out


def op_category(op_type):
    """Category of an onnxruntime kernel (after its graph fusions) for the time breakdown."""
    if "MatMul" in op_type or "Gemm" in op_type:
        return "matmul"
    if op_type in ("Attention", "MultiHeadAttention"):  # graph_opt's fused attention: QKV GEMM + QKᵀ + softmax + AV
        return "attention"
    if "Conv" in op_type:
        return "conv"
    if op_type in ("QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear"):
        return "quantize"
    if "LayerNorm" in op_type:
        return "layernorm"
    if op_type == "Softmax":
        return "softmax"
    if op_type in ("Resize", "Upsample") or op_type.startswith("Nchwc"):
        return "resize"
    if op_type in ("Transpose", "Reshape", "ReorderInput", "ReorderOutput", "Concat", "Slice", "Squeeze",
                   "Unsqueeze", "Expand", "Gather", "Identity", "Flatten"):
        return "layout"
    return "elementwise"


# ------------------------------------------------------------------------------------------ matmul peak


def _peak_session(threads, m=2048, k=1024, n=1024):
    """(run callable, FLOPs) of one large fp32 MatMul in onnxruntime (the same MLAS kernels as the model)."""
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
    return (lambda: sess.run(None, feeds)), 2.0 * m * k * n


def _numpy_peak_run(m=2048, k=1024, n=1024):
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    return (lambda: a @ b), 2.0 * m * k * n


def matmul_peak_gflops(threads, m=2048, k=1024, n=1024, repeats=15):
    """Best GFLOP/s of one large fp32 MatMul in onnxruntime (same MLAS kernels as the model) at `threads`."""
    run, flops = _peak_session(threads, m, k, n)
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - t)
    return flops / best / 1e9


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


# ------------------------------------------------------------------------------------------- interleaving

# Pause after each timed configuration. numpy's OpenBLAS threads and a session with onnxruntime's spinning
# defaults keep their cores busy for a few tens of ms after a call returns; whatever runs next then loses
# ~20 % (266² fp32, one process, measured: 200 vs 159-169 ms right after a numpy MatMul, 165-171 ms with a
# 0.05-0.2 s pause). The pause lets them go quiet so no configuration pays for its predecessor.
SETTLE_S = 0.2


def interleaved_orders(names):
    """Orders for one cycle of rounds in which each name directly follows each other name equally often
    (a Williams design: n rounds for an even count of names, 2n for an odd one).

    Rotating one order each round does not do that: rotation keeps every neighbour, so a name always
    follows the same one (and, reversed, its other neighbour)."""
    names = list(names)
    n = len(names)
    first, lo, hi = [0], 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    rows = [[(j + r) % n for j in first] for r in range(n)]
    if n % 2:
        rows += [row[::-1] for row in rows]
    return [[names[j] for j in row] for row in rows]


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


class _TimedSession:
    """Wraps the stage's onnxruntime session to time session.run alone (bench only), so that the stage's own
    pre- and post-processing is measured directly: stage time minus the run inside it (per calling thread,
    for frames in flight)."""

    def __init__(self, sess):
        self._sess = sess
        self._last = threading.local()

    @property
    def last(self):
        return getattr(self._last, "s", 0.0)

    def run(self, *args, **kwargs):
        t = time.perf_counter()
        try:
            return self._sess.run(*args, **kwargs)
        finally:
            self._last.s = time.perf_counter() - t

    def __getattr__(self, name):
        return getattr(self._sess, name)


def _concurrently(fn, n):
    """fn(k) for k < n, in n threads started together ([depth] frames_in_flight); their results in order.
    n == 1 calls fn(0) in this thread."""
    if n == 1:
        return [fn(0)]
    out = [None] * n
    start = threading.Barrier(n)

    def one(k):
        start.wait()
        out[k] = fn(k)
    threads = [threading.Thread(target=one, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def _defaults_session(model, threads, providers=("CPUExecutionProvider",)):
    """onnxruntime with only the thread count set: what a user gets without the stage's options."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    return ort.InferenceSession(model, sess_options=so, providers=list(providers))


def worker(mode, model, threads, frames, roi, provider="cpu", in_flight=1):
    """Run in a fresh process: time `frames` inferences; returns a dict (JSON-able).

    mode "overhead": in ONE process, in rounds whose orders make each configuration follow each other one
    equally often (`interleaved_orders`), with a SETTLE_S pause after each: the depth stage, a bare session
    with the stage's options on a ready input tensor, a session with onnxruntime's defaults, and the matmul
    peak (onnxruntime and numpy). Machine load then hits all of them alike; per-round ratios are reported as
    medians.
    mode "stage": the stage alone, for its peak RSS.
    `provider`: [depth] provider; the bare and defaults sessions get the same execution providers as the
    stage (the matmul peak stays onnxruntime's CPU MatMul and numpy's: the machine's, not the provider's).
    `in_flight`: [depth] frames_in_flight. Each round then runs that many frames at once in as many threads,
    on the stage's one session and on the bare and defaults sessions alike (threads // in_flight intra-op
    threads each); a configuration's time per frame is the wall time of the whole batch over its frames
    (throughput), and each frame's own time is kept as its latency.
    """
    from ..recording import Intrinsics
    from .metric import DisparityScale
    from .preprocess import Rect
    from .session import (
        DepthEstimator,
        DepthStage,
        fix_malloc_threshold,
        frames_at_once,
        pin_input_size,
        session_options,
    )

    g = GEOMETRY
    intr = Intrinsics.from_fov(g["width"], g["height"], g["hfov_deg"])
    imgs = _frames(4, g["height"], g["width"])
    rss0 = _rss_mb()
    n = frames_at_once(in_flight, threads)   # as DepthEstimator
    result = {"mode": mode, "threads": threads, "frames": frames, "rss_before_model_mb": rss0, "in_flight": n}
    stage = DepthStage(DepthEstimator(model, threads=threads, provider=provider, frames_in_flight=n),
                       scale=DisparityScale(1.0, 0.0, "bench"))
    session_threads = stage.estimator.session_threads
    providers = result["providers"] = stage.estimator._session.get_providers()
    if roi:
        hw = None
        if stage.estimator.dynamic:   # the size the daemon gives the crop ([depth] crop_pixel_m at the bed's depth)
            from ..config import DepthSettings
            from .preprocess import crop_input_size

            dh, dw = stage.estimator.default_hw
            hw, _ = crop_input_size(Rect(*roi), intr, g["distance_m"], DepthSettings().crop_pixel_m, dh * dw)
        stage.set_roi(Rect(*roi), input_hw=hw)
    result["input_hw"] = [int(v) for v in stage.estimator.input_hw]
    rect = stage.estimator.input_rect((g["height"], g["width"]), stage._crop(imgs[0]))
    result["input_rect"] = [rect.x0, rect.y0, rect.x1, rect.y1]
    timed = _TimedSession(stage.estimator._session)
    stage.estimator._session = timed
    inside, inside_lock = [0, 0], threading.Lock()   # frames inside the stage now, the most at once

    def stage_frame(i):   # (this frame's own time, the stage's work in it besides session.run)
        with inside_lock:
            inside[0] += 1
            inside[1] = max(inside)
        t = time.perf_counter()
        try:
            stage.process(imgs[i % len(imgs)], intr)
        finally:
            dt = time.perf_counter() - t
            with inside_lock:
                inside[0] -= 1
        return dt, dt - timed.last

    def batch(one):
        return lambda i: _concurrently(lambda k: one(i + k), n)

    def frame(f):
        def one(_):
            t = time.perf_counter()
            f()
            return time.perf_counter() - t, 0.0
        return one
    runs = {"stage": batch(stage_frame)}
    if mode == "overhead":
        import onnxruntime as ort

        from .manifest import read_manifest

        m = read_manifest(model)
        fix_malloc_threshold()
        # The bare session is the stage's session without the stage: the same options, and for a dynamic-size
        # graph the same free-dimension overrides (left symbolic it ran 1.12-1.15x as long as the stage did,
        # which read as a negative overhead and charged the model's GFLOP/s for it).
        so = session_options(session_threads)
        if m.dynamic_size:
            pin_input_size(so, stage.estimator.input_hw)
        bare = ort.InferenceSession(model, sess_options=so, providers=providers)
        result["bare_input_shape"] = list(bare.get_inputs()[0].shape)
        default = _defaults_session(model, session_threads, providers)
        feed = {m.input_name: stage.estimator._tensor(imgs[0], rect)}
        peak_run, peak_flops = _peak_session(threads)
        np_run, _ = _numpy_peak_run()
        # The peaks time themselves: best of 10 back to back after a warm run. A single MatMul right after a
        # 100 MB model is cold and measures ~40 % below the steady peak, which would flatter the model.
        runs.update({"bare": batch(frame(lambda: bare.run(None, feed))),
                     "defaults": batch(frame(lambda: default.run(None, feed))),
                     "peak_ort": lambda i: _steady(peak_run), "peak_numpy": lambda i: _steady(np_run)})
        result["peak_flops"] = peak_flops
    times = {k: [] for k in runs}
    cpu = {k: [] for k in runs}
    latency = {k: [] for k in runs}
    peak_median = {k: [] for k in runs if k.startswith("peak")}
    pre_post = []
    orders = interleaved_orders(runs)
    for i in range(frames + 2):  # two warm-up rounds: first runs allocate and pre-pack weights
        for name in orders[i % len(orders)]:
            t, c = time.perf_counter(), time.process_time()
            got = runs[name](i)
            dt, dc = time.perf_counter() - t, time.process_time() - c
            time.sleep(SETTLE_S)
            if name.startswith("peak"):
                dt, dc, med = got
                if i >= 2:
                    peak_median[name].append(med)
            else:   # a batch of n frames: time per frame
                dt, dc = dt / n, dc / n
            if i >= 2:
                times[name].append(dt)
                cpu[name].append(dc)
                if not name.startswith("peak"):
                    latency[name] += [x[0] for x in got]
                if name == "stage":
                    pre_post += [x[1] for x in got]
    for name, ts in times.items():
        result[f"{name}_ms"] = [1e3 * x for x in ts]
        # CPU time of all this process's threads: with workers that sleep instead of spinning, the work the
        # frame cost, which other processes' load hardly changes (wall time on a shared box does).
        result[f"{name}_cpu_ms"] = [1e3 * x for x in cpu[name]]
        if latency[name]:
            result[f"{name}_latency_ms"] = [1e3 * x for x in latency[name]]
    for name, ts in peak_median.items():
        result[f"{name}_median_ms"] = [1e3 * x for x in ts]
    result["pre_post_ms"] = [1e3 * x for x in pre_post]
    result["stage_max_in_flight"] = inside[1]
    result["peak_rss_mb"] = _rss_mb()
    return result


def _steady(run, n=10):
    """(best wall s, its CPU s, median wall s) of `n` back-to-back calls of `run` after one untimed call."""
    run()
    best, walls = (math.inf, 0.0), []
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        run()
        walls.append(time.perf_counter() - t)
        best = min(best, (walls[-1], time.process_time() - c))
    return best[0], best[1], float(np.median(walls))


def run_worker(mode, model, threads, frames, roi=None, timeout=1800, provider="cpu", in_flight=1):
    """`worker` in a subprocess; returns its dict. The parent's RSS does not count."""
    cmd = [sys.executable, "-m", "appliance.depth.benchmark", "worker", "--mode", mode, "--model", os.fspath(model),
           "--threads", str(threads), "--frames", str(frames), "--provider", provider, "--in-flight", str(in_flight)]
    if roi:
        cmd += ["--roi", ",".join(str(int(v)) for v in roi)]
    return _run_json_worker(cmd, threads, timeout, f"{model}: benchmark worker")


def _run_json_worker(cmd, threads, timeout, what):
    """Run a benchmark worker command in a fresh process (this project on its path, the BLAS libraries held
    to `threads`); the dict it prints as its last stdout line, or ModelError naming `what`."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, check=False)
    if p.returncode != 0:
        from ..errors import ModelError

        raise ModelError(f"{what} failed ({p.returncode}): {p.stderr.strip()[-800:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def profile_ops(model, threads=2, frames=5):
    """Where one inference's time goes: onnxruntime's profiler over `frames` runs of the stage's session.

    Returns {"ms": {op type: ms per frame}, "category_share": {category: share of kernel time},
    "category_ms": {...}}. Categories as in op_category; profiling adds a little time to every kernel, so
    use the shares, not the absolute times.
    """
    import onnxruntime as ort

    from .manifest import read_manifest
    from .session import fix_malloc_threshold, session_options

    m = read_manifest(model)
    fix_malloc_threshold()
    so = session_options(threads)
    so.enable_profiling = True
    with tempfile.TemporaryDirectory(prefix="nocturne-prof-") as tmp:
        so.profile_file_prefix = os.path.join(tmp, "p")
        sess = ort.InferenceSession(model, sess_options=so, providers=["CPUExecutionProvider"])
        feed = {m.input_name: np.random.default_rng(0).standard_normal(
            (1, 3, m.input_height, m.input_width), dtype=np.float32)}
        for _ in range(2 + frames):
            sess.run(None, feed)
        with open(sess.end_profiling(), encoding="utf-8") as f:
            events = json.load(f)
    # Only the timed runs: node events inside the last `frames` model_run intervals.
    model_runs = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                        if e.get("cat") == "Session" and e.get("name") == "model_run")[-frames:]
    per = {}
    for e in events:
        if e.get("cat") != "Node" or not e.get("name", "").endswith("_kernel_time"):
            continue
        if any(a <= e["ts"] <= b for a, b in model_runs):
            op = e["args"]["op_name"]
            per[op] = per.get(op, 0.0) + e["dur"] / 1e3 / len(model_runs)
    cat = {}
    for op, ms in per.items():
        cat[op_category(op)] = cat.get(op_category(op), 0.0) + ms
    total = sum(per.values()) or 1.0
    return {"ms": per, "category_ms": cat, "category_share": {k: v / total for k, v in cat.items()},
            "kernel_ms": total, "model_run_ms": float(np.median([b - a for a, b in model_runs]) / 1e3)}


SPIN_SUFFIX = "#spin"


def _session_for(model, threads, height, width, profile_prefix=None):
    """The stage's onnxruntime options on `model`; a dynamic-size input is fixed to (height, width) with a
    free-dimension override, as the stage does. Returns (session, feed) with a fixed-seed input.
    `model` ending in SPIN_SUFFIX: the same file with intra-op spinning on ([depth] spin_threads = true)."""
    import onnxruntime as ort

    from .session import session_options

    spin = os.fspath(model).endswith(SPIN_SUFFIX)
    model = os.fspath(model).removesuffix(SPIN_SUFFIX)
    so = session_options(threads, spin=spin)
    if profile_prefix:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    probe = ort.InferenceSession(model, sess_options=session_options(threads), providers=["CPUExecutionProvider"])
    inp = probe.get_inputs()[0]
    del probe
    for dim, value in zip(inp.shape[2:], (height, width)):
        if isinstance(dim, str):
            so.add_free_dimension_override_by_name(dim, int(value))
    sess = ort.InferenceSession(model, sess_options=so, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(0).standard_normal((1, 3, height, width), dtype=np.float32)
    return sess, {inp.name: x}


def compare_worker(models, threads, frames, height, width, repeat=1, peak_repeat=1):
    """Run in a fresh process: bare sessions of several `models` (same network, e.g. plain and --optimize) and
    the matmul peak (onnxruntime and numpy), in rounds in ONE process, each following each other equally
    often (`interleaved_orders`), with a SETTLE_S pause after each. In each round every model runs `repeat`
    times back to back and each peak `peak_repeat` times (after one untimed run each): a single peak MatMul
    right after a 100 MB model is a cold, 10 ms run that measures well below the machine's steady peak
    (median 150-160 GFLOP/s where 15 in a row reach 240-280), which would flatter the model's ratio.
    Returns {"ms": {key: [per-round median]}, "best_ms": {key: [per-round min]}, "cpu_ms": {...},
    "peak_flops": F}; keys m0, m1, ..., peak_ort, peak_numpy."""
    from .session import fix_malloc_threshold

    fix_malloc_threshold()
    runs = {}
    for i, model in enumerate(models):
        sess, feed = _session_for(model, threads, height, width)
        runs[f"m{i}"] = (lambda s, f: (lambda: s.run(None, f)))(sess, feed)
    peak_run, peak_flops = _peak_session(threads)
    np_run, _ = _numpy_peak_run()
    runs.update({"peak_ort": peak_run, "peak_numpy": np_run})
    names = list(runs)
    ms = {k: [] for k in names}
    best = {k: [] for k in names}
    cpu = {k: [] for k in names}
    orders = interleaved_orders(names)
    for i in range(frames + 2):  # two warm-up rounds
        for name in orders[i % len(orders)]:
            n = peak_repeat if name.startswith("peak") else repeat
            if n > 1:
                runs[name]()
            ts, cs = [], []
            for _ in range(n):
                t, c = time.perf_counter(), time.process_time()
                runs[name]()
                ts.append(1e3 * (time.perf_counter() - t))
                cs.append(1e3 * (time.process_time() - c))
            time.sleep(SETTLE_S)
            if i >= 2:
                ms[name].append(float(np.median(ts)))
                best[name].append(min(ts))
                cpu[name].append(float(np.median(cs)))
    return {"ms": ms, "best_ms": best, "cpu_ms": cpu, "peak_flops": peak_flops, "load_avg": list(os.getloadavg()),
            "repeat": repeat, "peak_repeat": peak_repeat}


def compare_models(models, height, width, threads=2, frames=10, flops=None, timeout=1800, repeat=1, peak_repeat=1):
    """Plain vs optimised (or any set of graphs of the SAME network and input size; a path ending in
    SPIN_SUFFIX is that file with spinning workers), interleaved in one fresh process with the matmul peak.
    FLOPs are counted once, on models[0] (the unoptimised graph), and used for every model: a fused node then
    cannot change the count. Returns one dict per model: median ms, GFLOP/s, fraction of peak (median of
    per-round ratios, the peak measured in the same round), best frame / best peak, per-CPU-second fraction,
    and time relative to models[0] (median of per-round ratios).
    `repeat` / `peak_repeat`: back-to-back runs per round (compare_worker); the round's peak is then its
    best peak run (the steady peak), the model's figure its median run."""
    if flops is None:
        flops, unknown = count_flops(os.fspath(models[0]).removesuffix(SPIN_SUFFIX))
        if unknown:
            from ..errors import ModelError

            raise ModelError(f"{models[0]}: {unknown} MatMul/Conv nodes of unknown shape; give a fixed-size graph "
                             f"as models[0] for the FLOP count")
    cmd = [sys.executable, "-m", "appliance.depth.benchmark", "compare", "--threads", str(threads), "--frames",
           str(frames), "--size", f"{height}x{width}", "--repeat", str(repeat), "--peak-repeat", str(peak_repeat)]
    cmd += [os.fspath(m) for m in models]
    r = _run_json_worker(cmd, threads, timeout, "compare worker")
    pf = r["peak_flops"]

    def lib_peak(stat, lib):
        """Per round, GFLOP/s of one library's peak MatMul ("peak_ort", "peak_numpy") by one of the worker's
        statistics ("best_ms", "ms", "cpu_ms")."""
        return pf / 1e6 / np.array(r[stat][lib])

    def better_peak(stat):
        return np.maximum(lib_peak(stat, "peak_ort"), lib_peak(stat, "peak_numpy"))

    peak, peak_cpu = better_peak("best_ms"), better_peak("cpu_ms")
    ort_best, numpy_best = lib_peak("best_ms", "peak_ort"), lib_peak("best_ms", "peak_numpy")
    # The same statistic on both sides: each round's median model run against its median peak run. The
    # round's best peak against the median model run (fraction_of_peak) charges the model for every
    # disturbance on a noisy machine and none to the peak.
    peak_med = better_peak("ms")
    base = np.array(r["ms"]["m0"])
    out = []
    for i, model in enumerate(models):
        t, c = np.array(r["ms"][f"m{i}"]), np.array(r["cpu_ms"][f"m{i}"])
        g = flops / 1e6 / t
        out.append({"model": os.fspath(model), "gflops_per_frame": flops / 1e9, "ms_per_frame": float(np.median(t)),
                    "best_ms": float(np.min(r["best_ms"][f"m{i}"])), "cpu_ms_per_frame": float(np.median(c)),
                    "achieved_gflops": float(np.median(g)), "peak_gflops": float(np.median(peak)),
                    "peak_best_gflops": float(np.max(peak)),
                    "peak_ort_best_gflops": float(np.max(ort_best)),
                    "peak_numpy_best_gflops": float(np.max(numpy_best)),
                    "peak_ort_gflops": float(np.median(ort_best)), "peak_numpy_gflops": float(np.median(numpy_best)),
                    "fraction_of_peak": float(np.median(g / peak)),
                    "fraction_of_peak_median": float(np.median(g / peak_med)),
                    "peak_median_gflops": float(np.median(peak_med)),
                    "fraction_of_peak_best": flops / 1e6 / float(np.min(r["best_ms"][f"m{i}"])) / float(np.max(peak)),
                    "repeat": repeat, "peak_repeat": peak_repeat,
                    "fraction_of_peak_cpu": float(np.median(flops / 1e6 / c / peak_cpu)),
                    "time_vs_first": float(np.median(t / base)), "ms_runs": r["ms"][f"m{i}"],
                    "peak_runs": [float(v) for v in peak], "load_avg_worker": r["load_avg"]})
    return out


def _stats(xs):
    return {"min": float(np.min(xs)), "median": float(np.median(xs)), "max": float(np.max(xs))}


def bench_model(model, threads=2, frames=10, roi=None, peak=None, rss_runs=3, profile=False, provider="cpu",
                in_flight=1):
    """All figures for one model file: the dict `nocturne bench depth --json` prints.

    Times come from one process where the stage, a bare session (same options), an onnxruntime-defaults
    session and the matmul peak alternate (worker "overhead"); peak RSS from `rss_runs` fresh processes
    running the stage alone (min/median/max). `peak` is ignored for the ratios (the peak is measured in the
    same rounds as the model); kept for callers that print a separately measured figure. `in_flight`:
    [depth] frames_in_flight (times per frame are then throughput: a batch's wall time over its frames;
    `latency_ms` is a frame's own time).
    """
    from .manifest import read_manifest

    m = read_manifest(model)
    ov = run_worker("overhead", model, threads, frames, roi, provider=provider, in_flight=in_flight)
    # The size the model ran at: the manifest's, or a dynamic-size model's bed crop (worker: crop_pixel_m); a
    # fixed-size graph is counted at its own size whatever `size` says.
    hw = tuple(ov["input_hw"])
    flops, unknown = count_flops(model, hw)
    kinds = flops_by_kind(model, hw)
    rss = [run_worker("stage", model, threads, 3, roi, provider=provider, in_flight=in_flight)
           for _ in range(max(1, int(rss_runs)))]
    st, bare, dflt = (np.array(ov[k]) for k in ("stage_ms", "bare_ms", "defaults_ms"))

    def lib_peak(key):
        """Per round, GFLOP/s of one library's peak MatMul by one of the worker's statistics."""
        return ov["peak_flops"] / 1e6 / np.array(ov[key])

    def better_peak(stat):
        """Per round, the better of onnxruntime's and numpy's MatMul ("_ms": best run, "_median_ms", "_cpu_ms")."""
        return np.maximum(lib_peak(f"peak_ort{stat}"), lib_peak(f"peak_numpy{stat}"))
    pk, pk_np = lib_peak("peak_ort_ms"), lib_peak("peak_numpy_ms")
    peak_round = better_peak("_ms")
    # ... and each library's median run of the round: a model frame is one sample of its typical speed, so
    # set against the peak's typical run it is one statistic on both sides (the best run flatters the peak).
    peak_round_median = better_peak("_median_ms")
    model_gflops_round = flops / 1e6 / bare
    peak_cpu_round = better_peak("_cpu_ms")
    stage_ms, bare_ms = float(np.median(st)), float(np.median(bare))
    peak_med = float(np.median(peak_round))
    out = {
        "model": os.fspath(model), "kind": m.kind, "precision": m.precision,
        "input": f"{hw[1]}x{hw[0]}", "threads": threads, "frames": frames,
        "frames_in_flight": ov["in_flight"], "latency_ms": float(np.median(ov["stage_latency_ms"])),
        "max_in_flight": ov["stage_max_in_flight"], "bare_input_shape": ov["bare_input_shape"],
        "provider": provider, "providers": ov["providers"],
        "roi": list(roi) if roi else None, "input_rect": ov.get("input_rect"),
        "ms_per_frame": stage_ms, "bare_ms_per_frame": bare_ms, "defaults_ms_per_frame": float(np.median(dflt)),
        "frames_per_s": 1e3 / stage_ms,
        # Overhead: median over rounds of stage/bare (same round, same load), and the stage's own work timed
        # directly (stage minus the session.run inside it): the second is immune to load drift.
        "overhead_pct": 100.0 * (float(np.median(st / bare)) - 1.0),
        "overhead_of_medians_pct": 100.0 * (stage_ms / bare_ms - 1.0),
        "pre_post_ms": float(np.median(ov["pre_post_ms"])),
        "pre_post_pct": 100.0 * float(np.median(ov["pre_post_ms"])) / bare_ms,
        "options_gain": float(np.median(dflt / bare)),
        "cpu_ms_per_frame": float(np.median(ov["stage_cpu_ms"])),
        "bare_cpu_ms_per_frame": float(np.median(ov["bare_cpu_ms"])),
        "defaults_cpu_ms_per_frame": float(np.median(ov["defaults_cpu_ms"])),
        "gflops_per_frame": flops / 1e9, "uncounted_nodes": unknown,
        "matmul_gflops_per_frame": kinds["matmul"] / 1e9, "conv_gflops_per_frame": kinds["conv"] / 1e9,
        "achieved_gflops": float(np.median(model_gflops_round)), "peak_gflops": peak_med,
        "peak_ort_gflops": float(np.median(pk)), "peak_numpy_gflops": float(np.median(pk_np)),
        "peak_best_gflops": float(np.max(peak_round)),
        "fraction_of_peak": float(np.median(model_gflops_round / peak_round)),
        "peak_median_gflops": float(np.median(peak_round_median)),
        "fraction_of_peak_median": float(np.median(model_gflops_round / peak_round_median)),
        # Best frames: on a shared machine the fastest frame is the closest to an uncontended one; the peak's
        # best is its uncontended figure too, so best/best is the like-for-like efficiency.
        # The same ratio in CPU time (GFLOP per CPU-second of the model vs of the peak MatMul, same rounds):
        # robust to other processes' load, but it does not charge the model for a core left idle while the
        # other works (serial kernels), so on an idle box the wall-clock ratio can only be lower.
        "achieved_gflops_per_cpu_s": float(np.median(flops / 1e6 / np.array(ov["bare_cpu_ms"]))),
        "peak_gflops_per_cpu_s": float(np.median(peak_cpu_round)),
        "fraction_of_peak_cpu": float(np.median(flops / 1e6 / np.array(ov["bare_cpu_ms"]) / peak_cpu_round)),
        "best_ms_per_frame": float(np.min(st)), "best_bare_ms_per_frame": float(np.min(bare)),
        "fraction_of_peak_best": flops / 1e6 / float(np.min(bare)) / float(np.max(peak_round)),
        "peak_rss_mb": float(np.median([r["peak_rss_mb"] for r in rss])),
        "peak_rss_mb_runs": _stats([r["peak_rss_mb"] for r in rss]),
        "rss_before_model_mb": rss[0]["rss_before_model_mb"],
        "file_mb": os.path.getsize(model) / 1e6,
    }
    if profile:
        prof = profile_ops(model, threads)
        share = prof["category_share"]
        out["profile"] = prof
        mm = share.get("matmul", 0.0)
        if mm > 0:
            # GEMM part alone: its FLOPs over its share of the (interleaved, median) bare time.
            out["matmul_achieved_gflops"] = kinds["matmul"] / 1e6 / (mm * bare_ms)
            out["matmul_fraction_of_peak"] = out["matmul_achieved_gflops"] / peak_med
            out["matmul_fraction_of_peak_cpu"] = (kinds["matmul"] / 1e6 / (mm * out["bare_cpu_ms_per_frame"])
                                                  / out["peak_gflops_per_cpu_s"])
        if share.get("conv", 0.0) > 0:
            out["conv_achieved_gflops"] = kinds["conv"] / 1e6 / (share["conv"] * bare_ms)
    if ov.get("input_rect"):
        from ..recording import Intrinsics

        g = GEOMETRY
        intr = Intrinsics.from_fov(g["width"], g["height"], g["hfov_deg"])
        x0, _y0, x1, _y1 = ov["input_rect"]
        # Metres on the mattress per model pixel: camera pixels per model pixel × metres per camera pixel.
        out["bed_cm_per_pixel"] = 100.0 * (x1 - x0) / hw[1] * g["distance_m"] / intr.fx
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
    w.add_argument("--provider", default="cpu")
    w.add_argument("--in-flight", type=int, default=1)
    pk = sub.add_parser("peak")
    pk.add_argument("--threads", type=int, default=2)
    c = sub.add_parser("compare")
    c.add_argument("models", nargs="+")
    c.add_argument("--threads", type=int, default=2)
    c.add_argument("--frames", type=int, default=10)
    c.add_argument("--size", required=True, help="HEIGHTxWIDTH of the input")
    c.add_argument("--repeat", type=int, default=1)
    c.add_argument("--peak-repeat", type=int, default=1)
    args = p.parse_args(argv)
    if args.cmd == "compare":
        h, w = (int(v) for v in args.size.lower().split("x"))
        print(json.dumps(compare_worker(args.models, args.threads, args.frames, h, w, args.repeat, args.peak_repeat)))
    elif args.cmd == "worker":
        roi = tuple(int(v) for v in args.roi.split(",")) if args.roi else None
        print(json.dumps(worker(args.mode, args.model, args.threads, args.frames, roi, args.provider,
                                args.in_flight)))
    else:
        print(json.dumps({"ort_matmul_gflops": matmul_peak_gflops(args.threads),
                          "numpy_matmul_gflops": numpy_peak_gflops()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
