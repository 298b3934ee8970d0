"""Depth-model manifest: the `FILE.json` beside `FILE.onnx` (kind, input size, normalisation, SHA-256), checked at start-up."""

import dataclasses
import hashlib
import json
import math
import os

from ..errors import ModelError

FORMAT = "nocturne-depth-model/1"
KINDS = ("relative", "metric")
PRECISIONS = ("fp32", "int8-dynamic", "int8-static")
INT8_SCHEMES = ("u8s8-reduce-range", "u8s8", "u8u8")  # see quantize.SCHEMES
PATCH = 14  # ViT-S/14 patch: the model's input sides must be multiples of it
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class Manifest:
    """What the runtime must know about one exported model file.

    kind : "relative" (output is affine-invariant disparity, needs a calibrated scale) or "metric"
        (output is depth in metres).
    input_height, input_width : pixels, multiples of 14: the size the whole camera view is run at (the graph's
        fixed size, or the default size of a dynamic-size graph).
    dynamic_size : True when the graph's input sides are symbolic (export.DYNAMIC_DIMS): the bed crop then
        runs at its own size (fewer tokens). Absent in manifests written before this field: False.
    mean, std : per-channel RGB normalisation applied after scaling 0..255 to 0..1.
    sha256, size_bytes : of the .onnx file, checked before it is loaded.
    int8_scheme, int8_scheme_reason : how an int8 model was quantised (quantize.SCHEMES) and why; '' for fp32
        and in manifests written before these fields (their int8 models are full-range u8s8).
    """

    kind: str
    input_height: int
    input_width: int
    sha256: str
    size_bytes: int
    mean: tuple = IMAGENET_MEAN
    std: tuple = IMAGENET_STD
    input_name: str = "pixel_values"
    output_name: str = "predicted_depth"
    precision: str = "fp32"
    opset: int = 18
    source: str = ""
    max_depth_m: float = 0.0
    dynamic_size: bool = False
    int8_scheme: str = ""
    int8_scheme_reason: str = ""
    format: str = FORMAT

    def to_json(self):
        d = dataclasses.asdict(self)
        d["mean"] = list(self.mean)
        d["std"] = list(self.std)
        d["output_units"] = "m" if self.kind == "metric" else "disparity"
        return d


def manifest_path(model_path):
    """`FILE.onnx` -> `FILE.json`."""
    root, _ = os.path.splitext(os.fspath(model_path))
    return root + ".json"


def sha256_file(path, chunk=1 << 20):
    """Hex SHA-256 of a file, read in 1 MiB chunks (a model is ~100 MB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def write_manifest(model_path, *, kind, input_height, input_width, precision="fp32", source="", opset=18,
                   max_depth_m=0.0, input_name="pixel_values", output_name="predicted_depth",
                   mean=IMAGENET_MEAN, std=IMAGENET_STD, dynamic_size=False, int8_scheme="", int8_scheme_reason=""):
    """Hash `model_path` and write its manifest beside it; returns the Manifest."""
    m = Manifest(kind=kind, input_height=int(input_height), input_width=int(input_width),
                 sha256=sha256_file(model_path), size_bytes=os.path.getsize(model_path),
                 mean=tuple(float(x) for x in mean), std=tuple(float(x) for x in std),
                 input_name=input_name, output_name=output_name, precision=precision, opset=int(opset),
                 source=source, max_depth_m=float(max_depth_m), dynamic_size=bool(dynamic_size),
                 int8_scheme=int8_scheme, int8_scheme_reason=int8_scheme_reason)
    _validate(m, manifest_path(model_path))
    tmp = manifest_path(model_path) + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(m.to_json(), f, indent=2, sort_keys=True)
        f.write("\n")
    os.replace(tmp, manifest_path(model_path))
    return m


def _validate(m, where):
    def bad(key, value, allowed):
        raise ModelError(f"{where}: `{key}` = {value!r} is invalid; allowed: {allowed}")

    if m.format != FORMAT:
        bad("format", m.format, f'"{FORMAT}"')
    if m.kind not in KINDS:
        bad("kind", m.kind, " | ".join(KINDS))
    if m.precision not in PRECISIONS:
        bad("precision", m.precision, " | ".join(PRECISIONS))
    for key in ("input_height", "input_width"):
        v = getattr(m, key)
        if not isinstance(v, int) or isinstance(v, bool) or v < PATCH or v % PATCH or v > 14 * 148:
            bad(key, v, f"a multiple of {PATCH} between {PATCH} and 2072")
    for key in ("mean", "std"):
        v = getattr(m, key)
        if (len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
                or (key == "std" and min(v) <= 0)):
            bad(key, list(v), "three finite numbers (std > 0)")
    if not (isinstance(m.sha256, str) and len(m.sha256) == 64
            and all(c in "0123456789abcdef" for c in m.sha256)):
        bad("sha256", m.sha256, "64 lower-case hex digits")
    if not isinstance(m.size_bytes, int) or m.size_bytes <= 0:
        bad("size_bytes", m.size_bytes, "a positive integer")
    if not isinstance(m.dynamic_size, bool):
        bad("dynamic_size", m.dynamic_size, "true | false")
    if m.int8_scheme not in ("",) + INT8_SCHEMES or (m.int8_scheme and not m.precision.startswith("int8")):
        bad("int8_scheme", m.int8_scheme, " | ".join(INT8_SCHEMES) + " for an int8 model, empty for fp32")
    if m.kind == "metric" and not (isinstance(m.max_depth_m, (int, float)) and m.max_depth_m > 0):
        bad("max_depth_m", m.max_depth_m, "> 0 for a metric model")


def read_manifest(model_path):
    """Parse and validate the manifest beside `model_path` (does not hash the model: see verify_model_file)."""
    path = manifest_path(model_path)
    if not os.path.isfile(path):
        raise ModelError(f"{path}: manifest missing for model {model_path}; re-export it with "
                         f"`nocturne model export`, which writes FILE.json beside FILE.onnx")
    try:
        with open(path, encoding="utf-8") as f:
            raw = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: manifest is not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise ModelError(f"{path}: manifest must be a JSON object, got {type(raw).__name__}")
    fields = {f.name for f in dataclasses.fields(Manifest)}
    missing = [k for k in ("kind", "input_height", "input_width", "sha256", "size_bytes", "format") if k not in raw]
    if missing:
        raise ModelError(f"{path}: manifest lacks key(s) {', '.join(missing)}")
    # Keys this version does not know (e.g. output_units, written for humans) are ignored on purpose:
    # a newer exporter may add some.
    kwargs = {k: v for k, v in raw.items() if k in fields}
    for key in ("mean", "std"):
        if key in kwargs:
            if not isinstance(kwargs[key], list):
                raise ModelError(f"{path}: `{key}` = {kwargs[key]!r} is invalid; allowed: a list of 3 numbers")
            kwargs[key] = tuple(kwargs[key])
    m = Manifest(**kwargs)
    _validate(m, path)
    return m


def verify_model_file(model_path, manifest):
    """Raise ModelError if the .onnx file is missing, truncated, padded or does not hash to the manifest's SHA-256."""
    model_path = os.fspath(model_path)
    if not os.path.isfile(model_path):
        raise ModelError(f"{model_path}: depth model file not found (set [depth] model to an exported .onnx, "
                         f"see docs/depth-model.md)")
    size = os.path.getsize(model_path)
    if size != manifest.size_bytes:
        what = "truncated" if size < manifest.size_bytes else "longer than exported"
        raise ModelError(f"{model_path}: model file {what}: {size} bytes, manifest says {manifest.size_bytes}")
    digest = sha256_file(model_path)
    if digest != manifest.sha256:
        raise ModelError(f"{model_path}: SHA-256 mismatch: file {digest}, manifest {manifest.sha256} "
                         f"(corrupt or replaced model)")
