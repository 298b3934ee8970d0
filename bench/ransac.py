"""Plane-fit accuracy and speed: appliance.core.fit_plane_ransac vs Open3D's PointCloud.segment_plane.

Same clouds for both (a 2.4 x 2.4 m plane with 5 mm Gaussian noise plus 30 % uniform outliers in a box
around it), same inlier threshold (2 cm), same confidence (0.999; Open3D also at its default 0.99999999),
same threads: each thread count runs in a fresh subprocess with OMP_NUM_THREADS, OPENBLAS_NUM_THREADS and
MKL_NUM_THREADS pinned (numpy's BLAS and Open3D's OpenMP both read them at start-up). Printed: median ms
per fit over repeats and the normal-angle / offset error vs the true plane, mean and worst over clouds.

Target: at least Open3D's accuracy and >= 3x its speed at 100k points, same threads.

Run: python -m bench.ransac [--threads 1,2] [--sizes 20000,100000,300000] [--clouds 5]
Needs open3d (`pip install .[bench]`; its wheel also needs the system library libusb-1.0-0).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def make_cloud(n, outlier_frac, seed, noise=0.005):
    import numpy as np
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=3)
    normal[1] = -abs(normal[1]) - 1.0
    normal /= np.linalg.norm(normal)
    d = 1.5 + rng.uniform(0, 1)
    a = np.cross(normal, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    n_in = round(n * (1 - outlier_frac))
    uv = rng.uniform(-1.2, 1.2, (n_in, 2))
    pts = -d * normal + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, noise, (n_in, 1)) * normal
    out = -d * normal + rng.uniform(-1.5, 1.5, (n - n_in, 3))
    allp = np.vstack([pts, out])[rng.permutation(n)]
    return allp, normal, d


def _angle(n1, n2):
    import numpy as np
    c = abs(float(np.dot(n1, n2)) / (np.linalg.norm(n1) * np.linalg.norm(n2)))
    return float(np.degrees(np.arccos(min(1.0, c))))


def worker(args):
    import numpy as np
    import open3d as o3d

    from appliance.core import fit_plane_ransac

    res = []
    for n in args.sizes:
        clouds = [make_cloud(n, args.outliers, seed) for seed in range(args.clouds)]
        row = {"n": n}
        for name in ("ours", "open3d", "open3d_default_p"):
            times, cpus, ang, doff = [], [], [], []
            for ci, (pts, normal, d) in enumerate(clouds):
                if name == "ours":
                    p32 = pts.astype(np.float32)   # the core works on float32 clouds

                    def fit(seed, p32=p32):
                        f = fit_plane_ransac(p32, 0.02, confidence=0.999, rng=seed)
                        return f.normal, f.d
                else:
                    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
                    prob = 0.999 if name == "open3d" else 0.99999999

                    def fit(seed, pc=pc, prob=prob):
                        o3d.utility.random.seed(seed)
                        model, _ = pc.segment_plane(0.02, 3, 1000, prob)
                        m = np.asarray(model, float)
                        nn = np.linalg.norm(m[:3])
                        return m[:3] / nn, m[3] / nn
                fit(0)
                for r in range(args.repeats):
                    t0, c0 = time.perf_counter(), time.process_time()
                    nrm, dd = fit(r + 1)
                    times.append(time.perf_counter() - t0)
                    cpus.append(time.process_time() - c0)
                    ang.append(_angle(nrm, normal))
                    sgn = 1.0 if np.dot(nrm, normal) > 0 else -1.0
                    doff.append(abs(sgn * dd - d))
            row[name] = {"ms": 1e3 * float(np.median(times)), "cpu_ms": 1e3 * float(np.median(cpus)), "angle_mean_deg": float(np.mean(ang)),
                         "angle_max_deg": float(np.max(ang)), "d_err_mean_mm": 1e3 * float(np.mean(doff)),
                         "d_err_max_mm": 1e3 * float(np.max(doff))}
        res.append(row)
    print(json.dumps(res))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--sizes", default="20000,100000,300000")
    ap.add_argument("--clouds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--outliers", type=float, default=0.3)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.sizes = [int(s) for s in str(args.sizes).split(",")]
    if args.worker:
        worker(args)
        return 0
    print(f"plane fit, {int(100 * args.outliers)} % outliers, 5 mm noise, threshold 2 cm, {args.clouds} clouds x "
          f"{args.repeats} repeats; ms = median wall time per fit, cpu = median CPU time of the process (all its "
          f"threads) per fit; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for th in [int(t) for t in args.threads.split(",")]:
        env = dict(os.environ, OMP_NUM_THREADS=str(th), OPENBLAS_NUM_THREADS=str(th), MKL_NUM_THREADS=str(th),
                   PYTHONPATH=str(ROOT))
        cmd = [sys.executable, "-m", "bench.ransac", "--worker", "--sizes", ",".join(map(str, args.sizes)), "--clouds",
               str(args.clouds), "--repeats", str(args.repeats), "--outliers", str(args.outliers)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800, check=False)
        if out.returncode != 0:
            print(out.stderr[-2000:])
            return 1
        rows = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"\n== {th} thread(s) (OMP/OpenBLAS/MKL pinned)")
        print(f"{'points':>8} | {'ours ms':>8} {'cpu':>7} {'err deg':>8} {'max':>6} {'d mm':>6} | {'o3d ms':>8} "
              f"{'cpu':>7} {'err deg':>8} {'max':>6} {'d mm':>6} | {'o3d(p=1-1e-8) ms':>16} {'err deg':>8} | "
              f"{'speed-up wall':>13} {'cpu':>5}")
        for r in rows:
            o, a, b = r["ours"], r["open3d"], r["open3d_default_p"]
            print(f"{r['n']:>8} | {o['ms']:8.2f} {o['cpu_ms']:7.2f} {o['angle_mean_deg']:8.4f} "
                  f"{o['angle_max_deg']:6.3f} {o['d_err_mean_mm']:6.2f} | {a['ms']:8.2f} {a['cpu_ms']:7.2f} "
                  f"{a['angle_mean_deg']:8.4f} {a['angle_max_deg']:6.3f} {a['d_err_mean_mm']:6.2f} | "
                  f"{b['ms']:16.2f} {b['angle_mean_deg']:8.4f} | {a['ms'] / o['ms']:12.1f}x "
                  f"{a['cpu_ms'] / o['cpu_ms']:4.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
