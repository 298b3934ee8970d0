"""FLOPs of an ONNX graph (by op kind) and this machine's measured matmul peak, for the depth benchmark.

Counting needs the `onnx` package (export or bench extra); the peak needs only the runtime.
"""

import math
import os
import time

import numpy as np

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


def peak_session(threads, m=2048, k=1024, n=1024):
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


def numpy_peak_run(m=2048, k=1024, n=1024):
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    return (lambda: a @ b), 2.0 * m * k * n


def matmul_peak_gflops(threads, m=2048, k=1024, n=1024, repeats=15):
    """Best GFLOP/s of one large fp32 MatMul in onnxruntime (same MLAS kernels as the model) at `threads`."""
    run, flops = peak_session(threads, m, k, n)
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
