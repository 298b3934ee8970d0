"""`--optimize` passes (export.py and graph_opt.py) on tiny DAV2 graphs exported by our own exporter.

Each pass keeps the output and the residual stream (compare_outputs), fuses exactly the blocks it should, leaves
a graph it does not match byte for byte alone, and the optimised graph quantises, loads and runs.
"""

import os

import numpy as np
import pytest

from appliance import cli
from appliance.depth import export, flops, graph_opt
from appliance.depth.session import DepthEstimator
from appliance.recording import Intrinsics

H, W = 42, 56
BLOCKS = export.ARCHITECTURES["tiny"]["num_hidden_layers"]
HEADS = export.ARCHITECTURES["tiny"]["num_attention_heads"]
HIDDEN = export.ARCHITECTURES["tiny"]["hidden_size"]


def _spiky_model(seed=5):
    """Tiny random DAV2 whose weights make every fused piece matter: distinct non-zero Q/K/V biases (a swapped
    concatenation shows), LayerScale != 1, and Q/K weights large enough for peaked attention (a wrong scale
    or head split changes the residual stream by far more than 1e-5; near-uniform softmax would hide it)."""
    import torch

    model = export.build_random_model("tiny", "relative", seed=seed)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.backbone.named_parameters():
            if name.endswith("bias") and p.ndim == 1 and "norm" not in name:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
            elif "lambda1" in name or "lambda2" in name or "layer_scale" in name:
                p.copy_(torch.rand(p.shape, generator=gen) + 0.3)
            elif any(k in name for k in ("q_proj.weight", "k_proj.weight", "query.weight", "key.weight")):
                p.copy_(torch.randn(p.shape, generator=gen) * 0.4)
    return model


@pytest.fixture(scope="module")
def graphs(tmp_path_factory):
    d = tmp_path_factory.mktemp("optimize")
    model = _spiky_model()
    paths = {"fixed": os.fspath(d / "fixed.onnx"), "dynamic": os.fspath(d / "dynamic.onnx")}
    export.export_onnx(model, paths["fixed"], H, W, dynamic=False)
    export.export_onnx(model, paths["dynamic"], H, W, dynamic=True)
    return paths


def _load(path):
    import onnx

    return onnx.load(path)


def _ops(model):
    return [n.op_type for n in model.graph.node]


def _save(model, path):
    import onnx

    onnx.save(model, os.fspath(path))
    return os.fspath(path)


def _check(src, dst, dynamic):
    sizes = [(70, 42), (28, 84)] if dynamic else [None]
    return max(export.compare_outputs(src, dst, seed=s, size=sz) for s in (1, 2) for sz in sizes)


def test_the_attention_actually_matters_in_the_test_model(graphs, tmp_path):
    # Guard for every check below: breaking the attention's scale changes the residual stream far beyond 1e-5.
    from onnx import numpy_helper

    m = _load(graphs["fixed"])
    inits = {i.name: i for i in m.graph.initializer}
    producer = {o: n for n in m.graph.node for o in n.output}
    softmax = next(n for n in m.graph.node if n.op_type == "Softmax")
    node = producer[softmax.input[0]]
    while node.op_type != "Mul":  # back past the mask's Add
        node = producer[node.input[0]]
    name = next(i for i in node.input if i in inits)
    inits[name].CopyFrom(numpy_helper.from_array(numpy_helper.to_array(inits[name]) * 1.5, name))
    assert export.compare_outputs(graphs["fixed"], _save(m, tmp_path / "bad.onnx")) > 1e-3


@pytest.mark.parametrize("kind", ["fixed", "dynamic"])
def test_each_pass_alone_keeps_output_and_residual_stream(graphs, tmp_path, kind):
    src = graphs[kind]
    for name, run in (("layer_scale", export.fold_layer_scale), ("zero_adds", export.drop_zero_adds),
                      ("attention", lambda m: graph_opt.fuse_attention(m, "Attention")),
                      ("mha", lambda m: graph_opt.fuse_attention(m, "MultiHeadAttention"))):
        m = _load(src)
        n = run(m)
        assert n == (2 * BLOCKS if name == "layer_scale" else BLOCKS), name
        assert _check(src, _save(m, tmp_path / f"{name}.onnx"), kind == "dynamic") < 1e-5, name


@pytest.mark.parametrize("kind", ["fixed", "dynamic"])
def test_optimize_graph_fuses_every_block_and_keeps_the_numbers(graphs, tmp_path, kind):
    src, out = graphs[kind], os.fspath(tmp_path / "opt.onnx")
    stats = export.optimize_graph(src, out, HEADS, HIDDEN, os.fspath(tmp_path))
    assert stats["layer_scale_folded"] == 2 * BLOCKS
    assert stats["zero_adds_removed"] == BLOCKS  # the mask: folded (fixed) or computed (dynamic) zeros
    assert stats["gelu_fused"] == BLOCKS
    assert stats["attention_fused"] == BLOCKS
    assert stats["max_rel_diff"] < 1e-5
    ops = _ops(_load(out))
    assert ops.count("Attention") == BLOCKS
    for gone in ("Softmax", "Where", "Erf", "Range"):
        assert gone not in ops
    before = _ops(_load(src))
    # Per block: 3 Reshape + 4 Transpose around Q/K/V/AV; the MatMul count drops by 5 (Q, K, V, QKᵀ, AV).
    assert before.count("Transpose") - ops.count("Transpose") == 4 * BLOCKS
    assert before.count("MatMul") - ops.count("MatMul") == 5 * BLOCKS
    assert _check(src, out, kind == "dynamic") < 1e-5


def test_fused_graph_counts_the_same_flops(graphs, tmp_path):
    m = _load(graphs["fixed"])
    graph_opt.fuse_attention(m, "Attention")
    att = _save(m, tmp_path / "att.onnx")
    m = _load(graphs["fixed"])
    graph_opt.fuse_attention(m, "MultiHeadAttention")
    mha = _save(m, tmp_path / "mha.onnx")
    ref = flops.count_flops(graphs["fixed"])
    assert ref[1] == 0 and ref[0] > 0
    assert flops.count_flops(att) == ref
    assert flops.count_flops(mha) == ref


def test_a_nonzero_mask_is_neither_dropped_nor_fused(graphs):
    from onnx import numpy_helper

    for kind in ("fixed", "dynamic"):
        m = _load(graphs[kind])
        inits = {i.name: i for i in m.graph.initializer}
        # The mask: a folded zero initializer (fixed size) or Where(cond, zeros, -max) computed (dynamic).
        # Make its zeros 0.25, a real additive bias.
        producer = {o: n for n in m.graph.node for o in n.output}
        zeros = [n.input[1] for n in m.graph.node if n.op_type == "Where"] or [
            i for sm in m.graph.node if sm.op_type == "Softmax" for i in producer[sm.input[0]].input if i in inits]
        assert len(zeros) >= 1, kind
        for z in set(zeros):
            assert np.all(numpy_helper.to_array(inits[z]) == 0)
            inits[z].CopyFrom(numpy_helper.from_array(numpy_helper.to_array(inits[z]) + 0.25, z))
        before = m.SerializeToString()
        assert graph_opt.fuse_attention(m, "Attention") == 0
        assert export.drop_zero_adds(m) == 0
        assert m.SerializeToString() == before, kind


def test_a_mask_over_a_range_that_may_go_negative_is_not_proven_zero(graphs):
    # Where(arange(start, n) >= 0, 0, -max) is all zeros only because start >= 0: change start to -1.
    from onnx import numpy_helper

    m = _load(graphs["dynamic"])
    inits = {i.name: i for i in m.graph.initializer}
    rng = next(n for n in m.graph.node if n.op_type == "Range")
    start = rng.input[0]
    new = numpy_helper.from_array(numpy_helper.to_array(inits[start]) - 1, "start_minus_one")
    m.graph.initializer.append(new)
    rng.input[0] = new.name
    before = m.SerializeToString()
    mask = next(n for n in m.graph.node if n.op_type == "Where").output[0]
    assert not graph_opt.provably_zero(graph_opt._Graph(m.graph), mask)
    assert graph_opt.fuse_attention(m, "Attention") == 0
    assert m.SerializeToString() == before
    m2 = _load(graphs["dynamic"])
    mask2 = next(n for n in m2.graph.node if n.op_type == "Where").output[0]
    assert graph_opt.provably_zero(graph_opt._Graph(m2.graph), mask2)


def test_a_block_whose_projection_is_used_elsewhere_is_left_alone(graphs, tmp_path):
    import onnx

    m = _load(graphs["fixed"])
    # Expose the first block's K projection as a graph output: fusing would lose it.
    producer = {o: n for n in m.graph.node for o in n.output}
    node = producer[next(n for n in m.graph.node if n.op_type == "Softmax").input[0]]
    while node.op_type != "MatMul":  # back past the mask's Add and the scale's Mul to QKᵀ
        node = producer[node.input[0]]
    k_reshape = producer[producer[node.input[1]].input[0]]
    assert k_reshape.op_type == "Reshape"
    k_proj = k_reshape.input[0]
    m.graph.output.append(onnx.helper.make_tensor_value_info(k_proj, onnx.TensorProto.FLOAT, None))
    src = _save(m, tmp_path / "exposed.onnx")
    assert graph_opt.fuse_attention(m, "Attention") == BLOCKS - 1
    assert k_proj in {i for n in m.graph.node for i in n.output}
    assert _check(src, _save(m, tmp_path / "fused.onnx"), False) < 1e-5


def test_a_graph_without_attention_is_untouched():
    from onnx import TensorProto, helper

    g = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"]), helper.make_node("Softmax", ["y"], ["z"], axis=-1),
         helper.make_node("MatMul", ["z", "x"], ["o"])], "plain",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 4])],
        [helper.make_tensor_value_info("o", TensorProto.FLOAT, [4, 4])],
        [helper.make_tensor("w", TensorProto.FLOAT, [4, 4], np.eye(4, dtype=np.float32).ravel().tolist())])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    before = m.SerializeToString()
    assert graph_opt.fuse_attention(m, "Attention") == 0
    assert m.SerializeToString() == before


@pytest.mark.parametrize("quant", ["dynamic", "static"])
def test_optimize_then_quantize_exports_loads_and_runs(tmp_path, quant):
    out = tmp_path / f"tiny-opt-{quant}.onnx"
    extra = ["--calibration-frames", "2"] if quant == "static" else []
    rc = cli.main(["model", "export", "--random-weights", "--config", "tiny", "--size", f"{W}x{H}", "--optimize",
                   "--quantize", quant, "--out", os.fspath(out), *extra])
    assert rc == 0
    ops = _ops(_load(os.fspath(out)))
    # Dynamic int8 quantises MatMul weights: attention stays unfused there, so its projections are int8 too.
    assert ops.count("Attention") == (0 if quant == "dynamic" else BLOCKS)
    assert any(op in ops for op in ("MatMulInteger", "DynamicQuantizeLinear", "QuantizeLinear"))
    cam = Intrinsics.from_fov(320, 240, 70.0)
    frame = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
    est = DepthEstimator(os.fspath(out), threads=1)
    values = est.infer(frame, cam).values
    assert values.shape == (H, W) and np.isfinite(values).all() and (values > 0).all()


def test_dynamic_graph_counts_the_flops_of_the_fixed_one(graphs, tmp_path):
    # bench/depth.py counts FLOPs of a dynamic-size graph at a given size (one onnxruntime run for shapes).
    fixed = flops.count_flops(graphs["fixed"])
    assert flops.count_flops(graphs["dynamic"], size=(H, W)) == fixed
    m = _load(graphs["dynamic"])
    assert graph_opt.fuse_attention(m, "Attention") == BLOCKS
    assert flops.count_flops(_save(m, tmp_path / "dyn-att.onnx"), size=(H, W)) == fixed
    # Another size gives another count: the shapes really come from that size.
    assert flops.count_flops(graphs["dynamic"], size=(2 * H, W))[0] > fixed[0]
