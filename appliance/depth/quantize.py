"""int8 quantisation of an exported depth model: dynamic (weights only) and static QDQ with calibration frames.

On this x86 box without VNNI int8 is not faster than fp32 (the issue measured 1655 vs 1637 ms at 518²),
but it shrinks the file about 3× and is faster on ARM dot-product and VNNI CPUs, which is where a small
appliance is likely to run.
"""

import os

import numpy as np

from . import manifest as manifest_mod
from . import preprocess


def quantize_dynamic_model(in_path, out_path):
    """Weights of MatMul/Gemm to int8, activations quantised at run time.

    Only the transformer's matrix products: they hold ~90 % of DAV2-S's weights and FLOPs; ConvInteger on the
    small DPT convolutions is slower than fp32 Conv in onnxruntime's CPU kernels.
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(os.fspath(in_path), os.fspath(out_path), weight_type=QuantType.QInt8,
                     per_channel=True, op_types_to_quantize=["MatMul", "Gemm"])


def calibration_frames(n, height=480, width=640, seed=0):
    """`n` synthetic bedroom-like RGB frames (uint8, (height, width, 3)) for static-quantisation ranges.

    Dark room, a lit rectangle (the bed), a few blobs (pillow, body), sensor noise: enough to span the
    activation ranges a night scene produces. Quantisation needs ranges, not realistic depth. A renderer
    from appliance.sim can replace this when it can draw grey frames.
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    frames = []
    for _ in range(int(n)):
        base = rng.uniform(10, 60) + rng.uniform(-20, 20) * (xx / width) + rng.uniform(-20, 20) * (yy / height)
        img = np.repeat(base[:, :, None], 3, axis=2)
        x0, y0 = rng.integers(0, width // 3), rng.integers(0, height // 3)
        x1, y1 = x0 + rng.integers(width // 3, width // 2), y0 + rng.integers(height // 4, height // 2)
        img[y0:y1, x0:x1] += rng.uniform(40, 120, size=3)
        for _ in range(3):
            cx, cy, r = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(20, 80)
            img += (rng.uniform(20, 80, size=3) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))[:, :, None])
        img += rng.normal(0, 4, size=img.shape)
        frames.append(np.clip(img, 0, 255).astype(np.uint8))
    return frames


class _Reader:
    """onnxruntime CalibrationDataReader over frames pre-processed exactly as the runtime does."""

    def __init__(self, frames, height, width, input_name):
        self._tensors = []
        for f in frames:
            rect = preprocess.fit_rect_to_aspect(preprocess.Rect(0, 0, f.shape[1], f.shape[0]), width / height,
                                                 preprocess.Rect(0, 0, f.shape[1], f.shape[0]))
            self._tensors.append(preprocess.make_input(f, rect, height, width, manifest_mod.IMAGENET_MEAN,
                                                       manifest_mod.IMAGENET_STD))
        self._name = input_name
        self._i = 0

    def get_next(self):
        if self._i >= len(self._tensors):
            return None
        self._i += 1
        return {self._name: self._tensors[self._i - 1]}

    def rewind(self):
        self._i = 0


def quantize_static_model(in_path, out_path, frames, height, width, work_dir, input_name="pixel_values"):
    """Static int8 in QDQ format (portable: every runtime that reads QDQ can fuse it), per-channel weights.

    Activation ranges by MinMax over the calibration frames. `work_dir` receives the pre-processed model
    (shape inference) and onnxruntime's augmented calibration graph.
    """
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    prepped = os.path.join(work_dir, "prepped.onnx")
    try:
        quant_pre_process(os.fspath(in_path), prepped, skip_symbolic_shape=False)
    except Exception:  # noqa: BLE001
        # Symbolic shape inference chokes on some exporter outputs; plain ONNX shape inference suffices for
        # fixed-size graphs.
        quant_pre_process(os.fspath(in_path), prepped, skip_symbolic_shape=True)
    quantize_static(prepped, os.fspath(out_path), _Reader(frames, height, width, input_name),
                    quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    per_channel=True, calibrate_method=CalibrationMethod.MinMax,
                    op_types_to_quantize=["MatMul", "Gemm", "Conv"],
                    extra_options={"CalibTensorRangeSymmetric": False})
