"""Simulator speed figures: `python -m appliance.sim.benchmark [--json]` prints ms per frame.

Figures (best of several repeats, wall and process CPU time, so other processes on a shared machine
inflate them less):
full render of a still person (bare / under a blanket), a whole simulated frame of a quiet night (script,
incremental render, truth, noise), the same with the grey/IR image, and the depth-noise models alone (legacy;
envelope at one level and at four levels from the same draws), at 160x120 and 320x240.
`--rooms`: the legacy vs drawn bedroom (`room="random"`) per frame, over whole recordings at 160x120.
"""

import argparse
import json
import time

import numpy as np


def _best(fn, repeats, clock=time.perf_counter):
    out = []
    for _ in range(repeats):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return 1000.0 * min(out)


def measure(res, repeats=15, frames=80):
    """Dict of ms-per-frame figures at resolution `res` (width, height)."""
    from .generate import Simulation
    out = {}
    for blanket in (False, True):
        sim = Simulation("quiet", seed=1, duration_s=60, res=res, blanket=blanket, posture="supine")
        _, prims, bf = sim.scene_at(3.0)
        key = "blanket" if blanket else "bare"
        fn = lambda sim=sim, prims=prims, bf=bf: sim.renderer.render(prims, bf, incremental=False)
        out[f"full_render_{key}_ms"] = _best(fn, repeats)
        out[f"full_render_{key}_cpu_ms"] = _best(fn, repeats, time.process_time)
    for gray in (False, True):
        sim = Simulation("quiet", seed=1, duration_s=frames / 10.0 + 1, res=res, blanket=True, gray=gray)

        def run(sim=sim):
            for _ in sim.frames():
                pass
        t0, c0 = time.perf_counter(), time.process_time()
        run()
        name = "sim_frame_gray" if gray else "sim_frame"
        out[f"{name}_ms"] = 1000.0 * (time.perf_counter() - t0) / sim.n_frames
        out[f"{name}_cpu_ms"] = 1000.0 * (time.process_time() - c0) / sim.n_frames
    # The depth-noise models alone, on rendered frames: legacy, and the envelope at one and at four levels
    # (0, 0.5, 1, 1.5 from the same draws, as simulate_levels writes them).
    clean = [f.clean for f in Simulation("quiet", seed=1, duration_s=frames / 10.0, res=res, clean=True).frames()]
    for name, kw in (("noise_legacy", {}), ("noise_envelope", {"noise_level": 1.0}),
                     ("noise_envelope_4_levels", {"noise_level": (0.0, 0.5, 1.0, 1.5)})):
        def apply(kw=kw):
            nz = Simulation("quiet", seed=1, duration_s=1.0, res=res, **kw).noise
            for i, c in enumerate(clean):
                nz.apply(c, i / 10.0)
        out[f"{name}_ms"] = _best(apply, max(3, repeats // 3)) / len(clean)
        out[f"{name}_cpu_ms"] = _best(apply, max(3, repeats // 3), time.process_time) / len(clean)
    return out


def rooms(res=(160, 120), seeds=4, cases=(("quiet", 20.0, 10.0), ("hypermotor", 90.0, 4.0))):
    """Legacy vs drawn bedroom (`room="random"`): process CPU ms per frame over whole recordings (every
    placement x `seeds`, the two rooms run alternately so the machine's load hits both alike), and the
    median / range of the per-recording ratio."""
    from .generate import Simulation
    out = {}
    for scen, dur, fps in cases:
        cpu = {"legacy": 0.0, "random": 0.0}
        n = 0
        ratios = []
        for seed in range(seeds):
            for pl in ("foot", "side", "corner", "ceiling"):
                per = {}
                for room in ("legacy", "random"):
                    sim = Simulation(scen, seed=seed, duration_s=dur, fps=fps, placement=pl, room=room, res=res)
                    c0 = time.process_time()
                    k = sum(1 for _ in sim.frames())
                    per[room] = time.process_time() - c0
                    cpu[room] += per[room]
                n += k
                ratios.append(per["random"] / per["legacy"])
        out[scen] = {"legacy_cpu_ms": 1000.0 * cpu["legacy"] / n, "random_cpu_ms": 1000.0 * cpu["random"] / n,
                     "ratio_median": float(np.median(ratios)), "ratio_min": min(ratios), "ratio_max": max(ratios),
                     "frames": n}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--rooms", action="store_true",
                    help="only the legacy vs drawn bedroom cost at 160x120 (quiet and hypermotor, ~2 min)")
    args = ap.parse_args(argv)
    if args.rooms:
        res = rooms()
        print(json.dumps(res) if args.json else "\n".join(
            f"{k}: legacy {v['legacy_cpu_ms']:.2f} ms, drawn {v['random_cpu_ms']:.2f} ms CPU/frame, per recording "
            f"x{v['ratio_median']:.2f} ({v['ratio_min']:.2f}-{v['ratio_max']:.2f}), {v['frames']} frames"
            for k, v in res.items()))
        return 0
    res = {f"{w}x{h}": measure((w, h)) for w, h in ((160, 120), (320, 240))}
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(k, "  ".join(f"{name}={val:.2f}" for name, val in v.items()))
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
