"""Plane fitting: vectorised MSAC with batched hypotheses, adaptive trial count and least-squares refinement.

Why this shape: a Python loop over hypotheses costs microseconds of interpreter time each, so hypotheses
are drawn in batches (K minimal triples at once) and scored together as one (m, 3) @ (3, K) product on a
random subset of m points (preselection). Only the best few of each batch are scored on every point. The
trial count adapts to the best full-scored inlier ratio ``w``: ``k = log(1 - confidence) / log(1 - w³)``
(the probability that at least one all-inlier triple was drawn reaches `confidence`). The MSAC cost
(sum of ``min(r², t²)``) prefers the tighter of two planes with the same inlier count, which plain RANSAC
cannot tell apart. The winner is refined by least squares (the smallest principal axis of the inliers,
via a 3x3 eigen-decomposition in float64) and inliers are re-selected until they stop changing
(local optimisation); that refit, not the minimal sample, sets the accuracy.
"""

import dataclasses
import math

import numpy as np

from .geometry import FailedFit


@dataclasses.dataclass(frozen=True)
class PlaneFit:
    """A plane ``normal · p + d = 0`` fitted to a cloud.

    Attributes
    ----------
    normal : ndarray (3,) float64, unit; oriented toward the origin (the camera), so ``d >= 0`` and the
        signed distance ``normal · p + d`` is positive on the camera's side.
    d : float, metres (distance of the origin from the plane).
    inliers : ndarray (N,) bool, points within the threshold of the final plane.
    rmse_m : float, metres, RMS distance of the inliers to the plane.
    inlier_ratio : float in [0, 1], inliers / N.
    trials : int, hypotheses drawn.
    """

    normal: np.ndarray
    d: float
    inliers: np.ndarray
    rmse_m: float
    inlier_ratio: float
    trials: int

    def __bool__(self):
        return True

    def signed_distance(self, points):
        """Signed distance (N,) in metres of `points` (N, 3) to the plane, positive toward the camera."""
        return np.asarray(points, dtype=np.float64) @ self.normal + self.d


def _as_points(points):
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"`points` must have shape (N, 3), got {p.shape}")
    if p.dtype != np.float32 and p.dtype != np.float64:
        p = p.astype(np.float64)
    return p


def lstsq_plane(points, weights=None):
    """Least-squares plane through points: the normal is the smallest principal axis (total least squares).

    Parameters
    ----------
    points : ndarray (N, 3), metres, N >= 3.
    weights : ndarray (N,) >= 0, optional.

    Returns
    -------
    normal : ndarray (3,) float64, unit, oriented so that ``d >= 0``.
    d : float, metres.
    Or FailedFit when fewer than 3 points or the points are collinear.
    """
    p = _as_points(points)
    if len(p) < 3:
        return FailedFit(f"least-squares plane needs >= 3 points, got {len(p)}")
    if weights is None:
        mu = p.mean(axis=0, dtype=np.float64)
        x = p - mu
        cov = x.T @ x if x.dtype == np.float64 else (x.astype(np.float64).T @ x.astype(np.float64))
    else:
        w = np.asarray(weights, dtype=np.float64)
        sw = w.sum()
        if not sw > 0:
            return FailedFit("all weights are zero")
        mu = (w @ p) / sw
        x = p.astype(np.float64) - mu
        cov = (x * w[:, None]).T @ x
    evals, evecs = np.linalg.eigh(cov)
    if evals[1] <= 1e-12 * max(evals[2], 1e-300):
        return FailedFit("points are collinear")
    n = evecs[:, 0]
    d = -float(n @ mu)
    if d < 0:
        n, d = -n, -d
    return n / np.linalg.norm(n), d


def required_trials(inlier_ratio, confidence, sample_size=3):
    """Trials after which an all-inlier minimal sample has been drawn with probability `confidence`."""
    w = min(max(float(inlier_ratio), 0.0), 1.0)
    if w >= 1.0:
        return 1
    p_good = w ** sample_size
    if p_good <= 0.0:
        return math.inf
    return math.ceil(math.log(1.0 - confidence) / math.log1p(-p_good))


def fit_plane_ransac(points, residual_threshold, max_trials=2000, confidence=0.999, rng=None,
                     batch_size=64, eval_points=1024, refine_iterations=5):
    """Robust plane fit: batched MSAC, adaptive trial count, least-squares refit on the inliers.

    Parameters
    ----------
    points : ndarray (N, 3) float32/float64, metres; must be finite.
    residual_threshold : float > 0, metres: inlier distance to the plane (and the MSAC cost cap).
    max_trials : int >= 1, most hypotheses to draw.
    confidence : float in (0, 1), probability of having drawn an all-inlier triple before stopping.
    rng : None, int or numpy Generator (``np.random.default_rng(rng)``).
    batch_size : int >= 1, hypotheses drawn and preselected together.
    eval_points : int >= 3, size of the random subset the hypotheses of a batch are preselected on.
    refine_iterations : int >= 0, least-squares refit / inlier re-selection rounds (0: minimal-sample plane).

    Returns
    -------
    PlaneFit, or FailedFit when there are fewer than 3 points, every sample is degenerate, or the best
    plane has fewer than 3 inliers.
    """
    p = _as_points(points)
    if not (np.isfinite(residual_threshold) and residual_threshold > 0):
        raise ValueError(f"`residual_threshold` must be > 0, got {residual_threshold}")
    if int(max_trials) != max_trials or max_trials < 1:
        raise ValueError(f"`max_trials` must be an integer >= 1, got {max_trials}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"`batch_size` must be an integer >= 1, got {batch_size}")
    if int(eval_points) != eval_points or eval_points < 3:
        raise ValueError(f"`eval_points` must be an integer >= 3, got {eval_points}")
    if int(refine_iterations) != refine_iterations or refine_iterations < 0:
        raise ValueError(f"`refine_iterations` must be an integer >= 0, got {refine_iterations}")
    n_pts = len(p)
    if n_pts < 3:
        return FailedFit(f"plane fit needs >= 3 points, got {n_pts}")
    if not np.all(np.isfinite(p)):
        raise ValueError("`points` must be finite (drop invalid pixels before fitting)")
    rng = np.random.default_rng(rng)
    t = float(residual_threshold)
    t2 = np.float32(t * t)

    # Work in float32, transposed (3, N) so that scoring is one small GEMM over contiguous rows, and
    # centred on the centroid of a random subset (cheap; it only needs to be near the cloud so that the
    # float32 second moments of the refit do not cancel).
    m = min(int(eval_points), n_pts)
    sub_idx = rng.choice(n_pts, size=m, replace=False) if m < n_pts else np.arange(n_pts)
    mu = p[sub_idx].mean(axis=0, dtype=np.float64)
    qt = np.empty((3, n_pts), dtype=np.float32)
    np.subtract(p.T, mu[:, None].astype(p.dtype), out=qt, casting="same_kind")
    sub = np.ascontiguousarray(qt[:, sub_idx].T)
    scale2 = float(np.mean(np.sum(sub.astype(np.float64) ** 2, axis=1))) + 1e-30
    n_full = 2  # hypotheses per batch scored on every point

    best_cost, best_n, best_d = math.inf, None, 0.0
    trials, need = 0, int(max_trials)
    while trials < need:
        k = min(int(batch_size), need - trials)
        idx = rng.integers(0, n_pts, size=(k, 3))
        a, b, c = qt[:, idx[:, 0]].T, qt[:, idx[:, 1]].T, qt[:, idx[:, 2]].T
        nrm = np.cross(b - a, c - a)
        ln = np.sqrt(np.einsum("ij,ij->i", nrm, nrm))
        trials += k
        ok = ln > 1e-6 * scale2  # |cross| of a degenerate (collinear / repeated) triple is ~0
        if not np.any(ok):
            continue
        nrm = nrm[ok] / ln[ok, None]
        dd = -np.einsum("ij,ij->i", nrm, a[ok])
        r = sub @ nrm.T + dd
        cost = np.minimum(r * r, t2).sum(axis=0)
        top = np.argsort(cost)[:n_full]
        rf = nrm[top] @ qt
        rf += dd[top][:, None]
        rf *= rf
        np.minimum(rf, t2, out=rf)
        full_cost = rf.sum(axis=1, dtype=np.float64)
        j = int(np.argmin(full_cost))
        if full_cost[j] < best_cost:
            best_cost = float(full_cost[j])
            best_n, best_d = nrm[top[j]].astype(np.float64), float(dd[top[j]])
            count = int(np.count_nonzero(rf[j] < t2))
            need = int(min(max_trials, max(required_trials(count / n_pts, confidence), 1)))
    if best_n is None:
        return FailedFit("every sampled triple was degenerate (points collinear or repeated)")

    nvec, dval = best_n, best_d
    inl = _inliers(qt, nvec, dval, t)
    for _ in range(int(refine_iterations)):
        fit = _masked_lstsq(qt, inl)
        if not fit:
            break
        n_new, d_new = fit
        if n_new @ nvec < 0:  # keep the sign continuous with the hypothesis
            n_new, d_new = -n_new, -d_new
        nvec, dval = n_new, d_new
        new_inl = _inliers(qt, nvec, dval, t)
        if np.array_equal(new_inl, inl):
            break
        inl = new_inl
    count = int(np.count_nonzero(inl))
    if count < 3:
        return FailedFit(f"best plane has only {count} inliers within {t} m")
    res = (nvec.astype(np.float32) @ qt + np.float32(dval))[inl]
    rmse = float(np.sqrt(np.mean(res.astype(np.float64) ** 2)))
    # Back to the caller's frame: n·(x - mu) + dval = 0  =>  n·x + (dval - n·mu) = 0.
    d_out = dval - float(nvec @ mu)
    if d_out < 0:
        nvec, d_out = -nvec, -d_out
    return PlaneFit(normal=nvec / np.linalg.norm(nvec), d=float(d_out), inliers=inl, rmse_m=rmse,
                    inlier_ratio=count / n_pts, trials=int(trials))


def _inliers(qt, nvec, dval, t):
    r = nvec.astype(np.float32) @ qt
    r += np.float32(dval)
    return np.abs(r, out=r) < t


def _masked_lstsq(qt, mask):
    """Least-squares plane of the masked columns of `qt` (3, N) without copying them out.

    The moments are float32 GEMMs over the (already centred) cloud; the 3x3 covariance and its eigen-
    decomposition are float64. Accuracy: the float32 accumulation error is ~1e-5 relative, i.e. a normal
    error of the order of 1e-5 rad, far below what the depth noise allows.
    """
    w = mask.astype(np.float32)
    sw = float(w.sum(dtype=np.float64))
    if sw < 3:
        return FailedFit(f"least-squares plane needs >= 3 points, got {int(sw)}")
    s1 = (qt @ w).astype(np.float64)
    qw = qt * w
    s2 = (qw @ qt.T).astype(np.float64)
    m = s1 / sw
    cov = s2 / sw - np.outer(m, m)
    evals, evecs = np.linalg.eigh(cov)
    if evals[1] <= 1e-12 * max(evals[2], 1e-300):
        return FailedFit("inliers are collinear")
    n = evecs[:, 0] / np.linalg.norm(evecs[:, 0])
    return n, -float(n @ m)


def extract_planes(points, residual_threshold, max_planes=5, min_inliers=500, rng=None, **ransac_kw):
    """Sequential plane extraction: fit the dominant plane, remove its inliers, repeat.

    Parameters
    ----------
    points : ndarray (N, 3), metres, finite.
    residual_threshold : float > 0, metres.
    max_planes : int >= 1.
    min_inliers : int >= 3, a plane with fewer inliers ends the extraction.
    rng : None, int or Generator.
    **ransac_kw : passed to `fit_plane_ransac`.

    Returns
    -------
    planes : list of PlaneFit, strongest first; each ``inliers`` mask is over all N input points, and a
        point belongs to at most one plane (the first that claimed it).
    """
    p = _as_points(points)
    if int(max_planes) != max_planes or max_planes < 1:
        raise ValueError(f"`max_planes` must be an integer >= 1, got {max_planes}")
    if int(min_inliers) != min_inliers or min_inliers < 3:
        raise ValueError(f"`min_inliers` must be an integer >= 3, got {min_inliers}")
    rng = np.random.default_rng(rng)
    remaining = np.arange(len(p))
    planes = []
    for _ in range(int(max_planes)):
        if len(remaining) < min_inliers:
            break
        fit = fit_plane_ransac(p[remaining], residual_threshold, rng=rng, **ransac_kw)
        if not fit or np.count_nonzero(fit.inliers) < min_inliers:
            break
        mask = np.zeros(len(p), dtype=bool)
        mask[remaining[fit.inliers]] = True
        planes.append(dataclasses.replace(fit, inliers=mask, inlier_ratio=float(np.count_nonzero(mask)) / len(p)))
        remaining = remaining[~fit.inliers]
    return planes
