"""Lift 2-D optical flow into vertical speed in the gravity-aligned bed frame, with the latest depth keyframe.

A single view sees 2 of the 3 components of a point's velocity: motion along the viewing ray is invisible.
What the detector needs is the vertical (gravity) component, so we ask, for every pixel, how the image
would move if its 3-D point moved straight up by one metre — the *vertical sensitivity* j (pixels per
metre, from the projection Jacobian at the keyframe's point) — and take the least-squares vertical speed
that explains the observed flow: vz = (j·f) / (j·j). Over a region the estimate is Σ j·f / Σ j·j, which
weighs each pixel by how well it sees vertical motion. Where the ray is nearly vertical (a camera straight
above the bed) j is small and vertical motion shows only as a slight zoom: such pixels are dropped and the
quality figure says so; the depth keyframes still measure height there, and a region the flow barely sees
takes its speed from them too (`fused_speeds`).

For pure vertical motion the estimate is unbiased; horizontal motion leaks into it only through the part
of the horizontal image motion parallel to j (for an oblique camera, motion toward or away from it).
That leak is a limit of one view, not of this estimator: a ray looking down at β below the horizon is
r = cos β·a − sin β·n (a the horizontal direction it points to), motion along r does not move the image,
so J·a = tan β · J·n — horizontal motion along a moves every pixel's image exactly as vertical motion of
tan β times its speed would. A clonic jerk flexes elbows, shoulders, hips and knees: limbs swing in arcs,
with horizontal motion in step with the vertical, and from a foot camera much of it lies along a
(bench/motion.py part a2 measures it: the "single-view limit" rows).
"""

import dataclasses

import numpy as np

from ..vocab import N_REGIONS


def vertical_sensitivity(depth, fx, fy, cx, cy, normal):
    """Image motion (pixels per metre) of each pixel's point when it moves by +1 m along `normal` (up).

    Parameters
    ----------
    depth : ndarray (h, w) float32, metres along the optical axis on the flow grid (NaN invalid).
    fx, fy, cx, cy : float, intrinsics of the flow grid in its pixels.
    normal : (3,) unit up vector in the camera frame (the bed normal, toward the camera).

    Returns
    -------
    ndarray (h, w, 2) float32: (du/dh, dv/dh), pixels per metre; NaN where depth is invalid.
    """
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2:
        raise ValueError(f"`depth` must be (h, w), got shape {depth.shape}")
    n = np.asarray(normal, np.float64)
    if n.shape != (3,) or not np.isfinite(n).all() or abs(np.linalg.norm(n) - 1) > 1e-3:
        raise ValueError(f"`normal` must be a unit 3-vector, got {normal!r}")
    h, w = depth.shape
    xh = (np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    yh = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    with np.errstate(divide="ignore", invalid="ignore"):   # depth 0 / NaN: no point, NaN sensitivity
        inv_z = np.where(depth > 0, 1.0 / depth, np.nan).astype(np.float32)
    j = np.empty((h, w, 2), np.float32)
    j[..., 0] = np.float32(fx) * (np.float32(n[0]) - np.float32(n[2]) * xh[None, :]) * inv_z
    j[..., 1] = np.float32(fy) * (np.float32(n[1]) - np.float32(n[2]) * yh[:, None]) * inv_z
    return j


def lift_flow(flow, sensitivity, min_sensitivity=20.0):
    """Per-pixel vertical speed (m/s, up positive) from flow and the vertical sensitivity.

    Parameters
    ----------
    flow : ndarray (h, w, 2) float32, pixels per second (NaN invalid).
    sensitivity : ndarray (h, w, 2) float32, pixels per metre (`vertical_sensitivity`).
    min_sensitivity : float, pixels per metre below which a pixel cannot see vertical motion (NaN there).

    Returns
    -------
    vz : ndarray (h, w) float32, m/s.
    jj : ndarray (h, w) float32, |j|² (the least-squares weight), 0 where unusable.
    """
    if flow.shape != sensitivity.shape:
        raise ValueError(f"`flow` {flow.shape} and `sensitivity` {sensitivity.shape} differ in shape")
    jj = np.einsum("hwc,hwc->hw", sensitivity, sensitivity)
    jf = np.einsum("hwc,hwc->hw", sensitivity, flow)
    usable = np.isfinite(jj) & np.isfinite(jf) & (jj >= np.float32(min_sensitivity) ** 2)
    jj = np.where(usable, jj, 0).astype(np.float32)
    vz = np.where(usable, jf / np.where(usable, jj, 1), np.nan).astype(np.float32)
    return vz, jj


@dataclasses.dataclass(frozen=True)
class LiftPlan:
    """A keyframe's usable body pixels, gathered once so each flow field costs O(body pixels), not O(grid).

    Attributes
    ----------
    shape : (h, w) of the grid.
    index : ndarray (n,) int, flat grid indices of the body pixels that can see vertical motion.
    sens : ndarray (n, 2) float32, their vertical sensitivity, px/m.
    jj : ndarray (n,) float64, |j|², the least-squares weight (> 0).
    region : ndarray (n,) int, their region 0..5.
    n_body : int, body pixels in all (usable or not; the coverage's denominator).
    region_body : ndarray (6,) int, body pixels per region (usable or not).
    """

    shape: tuple
    index: np.ndarray
    sens: np.ndarray
    jj: np.ndarray
    region: np.ndarray
    n_body: int
    region_body: np.ndarray


def lift_plan(sensitivity, region, min_sensitivity=20.0):
    """The `LiftPlan` of a keyframe: `sensitivity` (h, w, 2) px/m, `region` (h, w) int (-1 off the body)."""
    sensitivity = np.asarray(sensitivity, np.float32)
    region = np.asarray(region)
    if sensitivity.shape != (*region.shape, 2):
        raise ValueError(f"`sensitivity` {sensitivity.shape} does not match `region` {region.shape} + (2,)")
    jj = np.einsum("hwc,hwc->hw", sensitivity, sensitivity)
    body = region >= 0
    with np.errstate(invalid="ignore"):
        use = body & np.isfinite(jj) & (jj >= np.float32(min_sensitivity) ** 2)
    idx = np.flatnonzero(use)
    per_region = np.bincount(region[body].ravel().astype(np.intp), minlength=N_REGIONS)[:N_REGIONS]
    return LiftPlan(region.shape, idx, sensitivity.reshape(-1, 2)[idx], jj.ravel()[idx].astype(np.float64),
                    region.ravel()[idx].astype(np.intp), int(np.count_nonzero(body)), per_region)


def _measured(flow, plan):
    """The plan's pixels this flow field measured: (j·f, |j|², region), NaN flow dropped."""
    if flow.shape != (*plan.shape, 2):
        raise ValueError(f"`flow` {flow.shape} does not match the plan's grid {plan.shape} + (2,)")
    f = flow.reshape(-1, 2)[plan.index]
    jf = f[:, 0].astype(np.float64) * plan.sens[:, 0] + f[:, 1].astype(np.float64) * plan.sens[:, 1]
    ok = np.isfinite(jf)   # NaN flow: a pixel outside the computed box, or a gated frame
    if np.count_nonzero(ok) < jf.size:
        return jf[ok], plan.jj[ok], plan.region[ok]
    return jf, plan.jj, plan.region


def plan_speeds(flow, plan):
    """`region_speeds` with a prepared `LiftPlan`: (region_vz (6,) m/s, motion_mps, coverage).

    The flow's answer alone: a region without a measured usable pixel reports 0 (`fused_speeds` gives it the
    depth keyframes' speed instead, as the motion channel does).
    """
    return fused_speeds(flow, plan, np.zeros(N_REGIONS), float("nan"), min_share=0.0)[:3]


def fused_speeds(flow, plan, depth_vz, depth_motion, min_share=0.05):
    """Per-region vertical speed from the flow where it sees the region, from the depth keyframes elsewhere.

    Where the rays run nearly vertical (a camera above the bed) the flow cannot see vertical motion: whole
    regions have no usable pixel, and reporting 0 m/s there would say "still" about a limb nobody measured
    (a thrashing body seen from the ceiling then moved in 2 of 6 regions). Motion along the ray is what
    depth measures, so those regions take the latest keyframe's depth-difference speed instead: slower
    (keyframe rate) but the best this one camera knows.

    Parameters
    ----------
    flow : ndarray (h, w, 2) float32, px/s (NaN unmeasured).
    plan : `LiftPlan` of the keyframe.
    depth_vz : ndarray (6,) m/s, the keyframe's depth-difference region speeds (NaN unknown).
    depth_motion : float, the keyframe's body mean |vertical speed|, m/s (NaN unknown).
    min_share : float in [0, 1], share of a region's body pixels the flow must measure (usable and not
        NaN) to speak for it.

    Returns
    -------
    region_vz : ndarray (6,) float64, m/s.
    motion_mps : float, body mean |vz|: the flow's over the regions it speaks for and the keyframe's
        whole-body figure standing in for the others, weighted by body pixels (NaN when neither is known).
    coverage : float, share of body pixels the flow measured (quality figure; NaN without body).
    flow_regions : ndarray (6,) bool, the regions the flow spoke for.
    """
    depth_vz = np.asarray(depth_vz, np.float64)
    jf, jj, r = _measured(flow, plan)
    # Per region Σ j·f / Σ j·j (= Σ vz·|j|² / Σ |j|², vz = j·f / |j|²); the body's weighted mean |vz|.
    cnt = np.bincount(r, minlength=N_REGIONS)[:N_REGIONS]
    num = np.bincount(r, weights=jf, minlength=N_REGIONS)[:N_REGIONS]
    den = np.bincount(r, weights=jj, minlength=N_REGIONS)[:N_REGIONS]
    body = np.asarray(plan.region_body, np.float64)
    seen = (den > 0) & (cnt >= min_share * body)
    out = np.where(seen, num / np.where(den > 0, den, 1), depth_vz)
    coverage = jf.size / plan.n_body if plan.n_body else float("nan")
    w_flow = float(body[seen].sum() / body.sum()) if body.sum() > 0 else 0.0
    motion = float("nan")
    if seen.any():
        in_seen = seen[r]
        motion = float(np.sum(np.abs(jf[in_seen])) / np.sum(jj[in_seen]))
        if w_flow < 1.0 and np.isfinite(depth_motion):
            motion = w_flow * motion + (1.0 - w_flow) * float(depth_motion)
    elif np.isfinite(depth_motion):
        motion = float(depth_motion)
    return out, motion, coverage, seen


def region_speeds(flow, sensitivity, region, min_sensitivity=20.0):
    """Least-squares vertical speed per region and the body's mean |vertical speed|.

    Parameters
    ----------
    flow, sensitivity : ndarray (h, w, 2) float32 (see `lift_flow`).
    region : ndarray (h, w) int, region 0..5 of each body pixel, -1 elsewhere.
    min_sensitivity : float, px/m (see `lift_flow`).

    Returns
    -------
    region_vz : ndarray (6,) float64, m/s (0 where a region has no usable body pixel).
    motion_mps : float, weighted mean |vz| over the body (NaN without usable pixels).
    coverage : float in [0, 1], share of body pixels that could see vertical motion (quality figure).
    """
    if flow.shape != sensitivity.shape:
        raise ValueError(f"`flow` {flow.shape} and `sensitivity` {sensitivity.shape} differ in shape")
    return plan_speeds(flow, lift_plan(sensitivity, region, min_sensitivity))
