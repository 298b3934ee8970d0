"""Camera image -> metric depth: preprocess, manifest, onnxruntime session (DepthStage), metric, export, quantize.

Only `session`, `preprocess`, `metric` and `manifest` run on the appliance; `export` and `quantize` need the
workstation extra; `benchmark` (`nocturne bench depth`) needs `onnx` for its FLOP count (`flops`). Nothing is
imported here, so that `import appliance.depth.manifest` stays cheap.
"""
