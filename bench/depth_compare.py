"""Depth-model comparisons for bench.depth: graphs of one network side by side, and where an inference's time goes.

`compare_models` times several graphs of the same network (plain and `--optimize`, spinning workers) in
rounds interleaved with the matmul peak, in one fresh process (`python -m bench.depth_compare compare ...`);
`profile_ops` splits one inference's kernel time by op type with onnxruntime's profiler; `add_profile` adds
that split to a `nocturne bench depth` result.
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from appliance.depth.benchmark import SETTLE_S, _run_json_worker, interleaved_orders
from appliance.depth.flops import count_flops, flops_by_kind, numpy_peak_run, op_category, peak_session


def profile_ops(model, threads=2, frames=5):
    """Where one inference's time goes: onnxruntime's profiler over `frames` runs of the stage's session.

    Returns {"ms": {op type: ms per frame}, "category_share": {category: share of kernel time},
    "category_ms": {...}}. Categories as in op_category; profiling adds a little time to every kernel, so
    use the shares, not the absolute times.
    """
    import onnxruntime as ort

    from appliance.depth.manifest import read_manifest
    from appliance.depth.session import fix_malloc_threshold, session_options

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

    from appliance.depth.session import session_options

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
    from appliance.depth.session import fix_malloc_threshold

    fix_malloc_threshold()
    runs = {}
    for i, model in enumerate(models):
        sess, feed = _session_for(model, threads, height, width)
        runs[f"m{i}"] = (lambda s, f: (lambda: s.run(None, f)))(sess, feed)
    peak_run, peak_flops = peak_session(threads)
    np_run, _ = numpy_peak_run()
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
            from appliance.errors import ModelError

            raise ModelError(f"{models[0]}: {unknown} MatMul/Conv nodes of unknown shape; give a fixed-size graph "
                             f"as models[0] for the FLOP count")
    cmd = [sys.executable, "-m", "bench.depth_compare", "compare", "--threads", str(threads), "--frames",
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


def add_profile(out, model, threads):
    """Add onnxruntime's per-op profile of `model` to `out` (a `benchmark.bench_model` result), with the
    GEMM and convolution parts' own GFLOP/s over their share of the bare session's time."""
    prof = profile_ops(model, threads)
    share = prof["category_share"]
    out["profile"] = prof
    w, h = (int(v) for v in out["input"].split("x"))
    kinds = flops_by_kind(model, (h, w))
    bare_ms, peak_med = out["bare_ms_per_frame"], out["peak_gflops"]
    mm = share.get("matmul", 0.0)
    if mm > 0:
        # GEMM part alone: its FLOPs over its share of the (interleaved, median) bare time.
        out["matmul_achieved_gflops"] = kinds["matmul"] / 1e6 / (mm * bare_ms)
        out["matmul_fraction_of_peak"] = out["matmul_achieved_gflops"] / peak_med
        out["matmul_fraction_of_peak_cpu"] = (kinds["matmul"] / 1e6 / (mm * out["bare_cpu_ms_per_frame"])
                                              / out["peak_gflops_per_cpu_s"])
    if share.get("conv", 0.0) > 0:
        out["conv_achieved_gflops"] = kinds["conv"] / 1e6 / (share["conv"] * bare_ms)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m bench.depth_compare")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compare")
    c.add_argument("models", nargs="+")
    c.add_argument("--threads", type=int, default=2)
    c.add_argument("--frames", type=int, default=10)
    c.add_argument("--size", required=True, help="HEIGHTxWIDTH of the input")
    c.add_argument("--repeat", type=int, default=1)
    c.add_argument("--peak-repeat", type=int, default=1)
    args = p.parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    print(json.dumps(compare_worker(args.models, args.threads, args.frames, h, w, args.repeat, args.peak_repeat)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
