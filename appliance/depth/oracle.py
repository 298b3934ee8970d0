"""A geometry oracle: an ONNX "depth model" whose output is a known function of its input, for tests and benches.

A random-weights network outputs a near-constant map, so it cannot tell a correct image -> depth path from a
shifted, flipped or mis-scaled one. The oracle can: a caller writes the inverse depth w = 1/z (1/m) of a scene
into the colour channels of a camera frame (`encode`), and the graph decodes w from the model input with the
real layout (1, 3, H, W) RGB, the manifest's ImageNet normalisation and its input size. Whatever the depth
stage does to the frame (dark-border crop, bed crop, letterbox, resize), the depth it returns must then be the
scene's depth along the rays its intrinsics name.

Encoding (per pixel, uint8)
---------------------------
w is mapped linearly to a level y in [Y0, Y1]. R holds y rounded (coarse, +-0.5 level); G, B hold
C + A·sin(2πy/P), C + A·cos(2πy/P) (fine phase). On a plane w is linear in the pixel coordinates, so y is;
a resize is a symmetric weighted average, which keeps the phase of a linear-phase signal exactly (it only
shrinks its amplitude), so the phase survives the crop and resize to well below one level, and R (good to
+-1 level after two roundings, under half a period) picks the period. On the test bedroom (1.6-4 m) the depth
came back within 0.5 mm through every crop (tests/test_depth_oracle.py), where one 8-bit channel would give
~2 mm per level at 3 m. Across a depth edge a resize mixes two planes and the decode is meaningless there;
callers compare away from edges.
"""

import os

import numpy as np

from . import manifest as manifest_mod
from .export import DYNAMIC_DIMS

W0, W1 = 0.2, 0.8        # 1/m: the inverse-depth range encoded (1.25 .. 5 m)
Y0, Y1 = 30.0, 250.0     # coarse levels in R (>= 30 keeps the content above the dark-border threshold)
PERIOD = 4.0             # levels per turn of the fine phase
AMPLITUDE, CENTRE = 100.0, 140.0
W_FLOOR = 1e-3           # 1/m: decoded w is clamped here (black bars, padding decode to nonsense, not to 1/0)


def encode(w):
    """Inverse depth (H, W) in 1/m (within W0..W1) -> RGB uint8 (H, W, 3) frame for the oracle model."""
    w = np.asarray(w, dtype=np.float64)
    if np.any(~np.isfinite(w)) or w.min() < W0 or w.max() > W1:
        raise ValueError(f"inverse depth must lie in [{W0}, {W1}] 1/m, got [{np.nanmin(w):.4g}, {np.nanmax(w):.4g}]")
    y = Y0 + (w - W0) / (W1 - W0) * (Y1 - Y0)
    phase = 2 * np.pi * y / PERIOD
    img = np.stack([np.round(y), np.round(CENTRE + AMPLITUDE * np.sin(phase)),
                    np.round(CENTRE + AMPLITUDE * np.cos(phase))], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def level_step_inverse_m():
    """1/m per coarse level (the resolution of R alone, what the phase refines)."""
    return (W1 - W0) / (Y1 - Y0)


def build_graph(kind="metric", hw=(266, 266), dynamic=True, scale=1.0, shift=0.0, mean=manifest_mod.IMAGENET_MEAN,
                std=manifest_mod.IMAGENET_STD, mix=None):
    """The oracle as an onnx.ModelProto (opset 18).

    kind : "metric" (output z = 1/w, metres) or "relative" (output scale·w + shift, an affine disparity that
        the stage must calibrate).
    hw : (H, W) of the graph when not `dynamic`; dynamic graphs get the exporter's symbolic sides.
    mix : optional invertible (2, 2) matrix: the fine-phase levels (G, B) pass through MatMul(mix) then
        MatMul(mix⁻¹) before the decode: the identity in fp32, but two weight matrices an int8 quantiser
        quantises, so a quantised oracle's depth error follows from its int8 steps (R, which picks the
        period, stays exact).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if kind not in manifest_mod.KINDS:
        raise ValueError(f"`kind` must be one of {manifest_mod.KINDS}, got {kind!r}")

    def const(name, value):
        return numpy_helper.from_array(np.asarray(value, dtype=np.float32), name)

    n = helper.make_node
    inits = [const("std255", (255 * np.asarray(std)).reshape(1, 3, 1, 1)),
             const("mean255", (255 * np.asarray(mean)).reshape(1, 3, 1, 1)),
             const("centre", CENTRE), const("period", PERIOD), const("inv_period", 1 / PERIOD),
             const("two_pi", 2 * np.pi), const("pi", np.pi), const("minus_pi", -np.pi), const("zero", 0.0),
             const("tiny", 1e-12), const("k", level_step_inverse_m()), const("y0", Y0), const("w0", W0),
             const("w_floor", W_FLOOR), const("scale", scale), const("shift", shift),
             numpy_helper.from_array(np.array([1], np.int64), "axis1")]
    nodes = [
        # Undo the normalisation: levels 0..255 per channel (what make_input started from).
        n("Mul", ["pixel_values", "std255"], ["e0"]), n("Add", ["e0", "mean255"], ["e"]),
        n("Split", ["e"], ["r", "g0", "b0"], axis=1, num_outputs=3),
        n("Sub", ["g", "centre"], ["sn"]), n("Sub", ["b", "centre"], ["cs"]),
        # atan2(sn, cs) in (-pi, pi] from Atan (ONNX has no Atan2).
        n("Abs", ["cs"], ["acs"]), n("Max", ["acs", "tiny"], ["acs1"]), n("Div", ["sn", "acs1"], ["ratio"]),
        n("Atan", ["ratio"], ["a_right"]),
        n("Sub", ["pi", "a_right"], ["a_up"]), n("Sub", ["minus_pi", "a_right"], ["a_down"]),
        n("Less", ["sn", "zero"], ["below"]), n("Where", ["below", "a_down", "a_up"], ["a_left"]),
        n("Less", ["cs", "zero"], ["left"]), n("Where", ["left", "a_left", "a_right"], ["phi"]),
        # Fine level within the period, then the period from the coarse level.
        n("Div", ["phi", "two_pi"], ["turns"]), n("Mul", ["turns", "period"], ["fine"]),
        n("Sub", ["r", "fine"], ["rest"]), n("Mul", ["rest", "inv_period"], ["rest_p"]), n("Round", ["rest_p"], ["turn"]),
        n("Mul", ["turn", "period"], ["whole"]), n("Add", ["whole", "fine"], ["y"]),
        n("Sub", ["y", "y0"], ["y1"]), n("Mul", ["y1", "k"], ["w1"]), n("Add", ["w1", "w0"], ["w2"]),
        n("Max", ["w2", "w_floor"], ["w"]), n("Squeeze", ["w", "axis1"], ["inv_depth"]),
    ]
    if mix is None:
        nodes[3:3] = [n("Identity", ["g0"], ["g"]), n("Identity", ["b0"], ["b"])]
    else:
        m = np.asarray(mix, dtype=np.float64).reshape(2, 2)
        inits += [const("mix", m), const("unmix", np.linalg.inv(m))]
        nodes[3:3] = [n("Concat", ["g0", "b0"], ["gb"], axis=1), n("Transpose", ["gb"], ["gb_hwc"], perm=[0, 2, 3, 1]),
                      n("MatMul", ["gb_hwc", "mix"], ["mixed"]), n("MatMul", ["mixed", "unmix"], ["unmixed"]),
                      n("Transpose", ["unmixed"], ["gb_out"], perm=[0, 3, 1, 2]),
                      n("Split", ["gb_out"], ["g", "b"], axis=1, num_outputs=2)]
    if kind == "metric":
        nodes.append(n("Reciprocal", ["inv_depth"], ["predicted_depth"]))
    else:
        nodes += [n("Mul", ["inv_depth", "scale"], ["d0"]), n("Add", ["d0", "shift"], ["predicted_depth"])]
    dims = list(DYNAMIC_DIMS) if dynamic else [int(hw[0]), int(hw[1])]
    graph = helper.make_graph(
        nodes, "nocturne-geometry-oracle",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, *dims])],
        [helper.make_tensor_value_info("predicted_depth", TensorProto.FLOAT, [1, *dims])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], producer_name="nocturne-oracle")
    onnx.checker.check_model(model)
    return model


def write_model(path, kind="metric", hw=(266, 266), dynamic=True, scale=1.0, shift=0.0, mix=None):
    """Save the oracle and its manifest (as `nocturne model export` would); returns the Manifest."""
    import onnx

    path = os.fspath(path)
    onnx.save(build_graph(kind, hw, dynamic, scale, shift, mix=mix), path)
    return manifest_mod.write_manifest(path, kind=kind, input_height=hw[0], input_width=hw[1], dynamic_size=dynamic,
                                       max_depth_m=20.0 if kind == "metric" else 0.0, source="oracle")
