"""Vectorised analytic ray intersection: boxes, ellipsoids, capsules, the room's inside, a height field.

Every function takes ray origins `o` (3,) or (N, 3) and UNIT directions `d` (N, 3), all in metres in one
frame, and returns the ray length `t` (N,) of the first hit in front of the origin, `inf` where there is
none. The caller turns ray length into depth along the optical axis (`t * cos` of the ray's angle).
"""

import cv2
import numpy as np

_EPS = 1e-9


def ray_aabb(o, d, lo, hi):
    """First hit of rays from outside with the axis-aligned box [lo, hi] (3,) each; inf on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < _EPS, _EPS, d)
        t0 = (np.asarray(lo) - o) * inv
        t1 = (np.asarray(hi) - o) * inv
    tmin = np.minimum(t0, t1).max(axis=-1)
    tmax = np.maximum(t0, t1).min(axis=-1)
    hit = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0.0)
    return np.where(hit, tmin, np.inf)


def ray_aabb_span(o, d, lo, hi):
    """(t_in, t_out) of rays through the box [lo, hi]; t_in clipped at 0; t_out < t_in on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < _EPS, _EPS, d)
        t0 = (np.asarray(lo) - o) * inv
        t1 = (np.asarray(hi) - o) * inv
    return np.maximum(np.minimum(t0, t1).max(axis=-1), 0.0), np.maximum(t0, t1).min(axis=-1)


def ray_room(o, d, lo, hi):
    """Exit distance of rays starting INSIDE the box [lo, hi]: where they meet a wall, floor or ceiling.

    Returns (t (N,), face (N,) int: 0/1 = x lo/hi wall, 2/3 = y lo/hi wall, 4 = floor, 5 = ceiling).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        dd = np.where(np.abs(d) < _EPS, _EPS, d)
        bound = np.where(dd > 0, np.asarray(hi), np.asarray(lo))
        ts = (bound - o) / dd
    axis = np.argmin(ts, axis=-1)
    t = np.take_along_axis(ts, axis[:, None], axis=-1)[:, 0]
    side = (np.take_along_axis(dd, axis[:, None], axis=-1)[:, 0] > 0).astype(int)
    return t, 2 * axis + side


def ray_ellipsoid(o, d, center, axes, radii):
    """First hit with an ellipsoid: `axes` (3, 3) has the local unit axes as COLUMNS, `radii` (3,) metres."""
    axes = np.asarray(axes)
    radii = np.asarray(radii)
    oc = ((np.asarray(o) - center) @ axes) / radii
    dc = (d @ axes) / radii
    a = np.einsum("ij,ij->i", dc, dc)
    b = (dc @ oc) if oc.ndim == 1 else np.einsum("ij,ij->i", dc, oc)
    c = (oc @ oc) - 1.0 if oc.ndim == 1 else np.einsum("ij,ij->i", oc, oc) - 1.0
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc > 0) & (t > 0), t, np.inf)


def ray_capsule(o, d, p0, p1, radius):
    """First hit with a capsule (segment p0–p1 (3,) swept by a sphere of `radius` m); unit `d` required."""
    o = np.asarray(o, dtype=float)
    ba = np.asarray(p1, float) - p0
    oa = o - p0
    baba = ba @ ba
    bard = d @ ba
    baoa = oa @ ba
    rdoa = d @ oa if oa.ndim == 1 else np.einsum("ij,ij->i", d, oa)
    oaoa = oa @ oa if oa.ndim == 1 else np.einsum("ij,ij->i", oa, oa)
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - radius * radius * baba
    h = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_cyl = (-b - np.sqrt(h)) / np.where(np.abs(a) < _EPS, _EPS, a)
    y = baoa + t_cyl * bard
    body = (h >= 0) & (np.abs(a) > _EPS) & (y > 0) & (y < baba) & (t_cyl > 0)
    # Caps: the sphere at whichever end the cylinder hit fell beyond; test both ends, keep the nearest.
    t = np.where(body, t_cyl, np.inf)
    for p in (p0, p1):
        oc = o - p
        bb = d @ oc if oc.ndim == 1 else np.einsum("ij,ij->i", d, oc)
        cc = (oc @ oc if oc.ndim == 1 else np.einsum("ij,ij->i", oc, oc)) - radius * radius
        hh = bb * bb - cc
        with np.errstate(invalid="ignore"):
            tc = -bb - np.sqrt(hh)
        t = np.where((hh > 0) & (tc > 0) & (tc < t), tc, t)
    return t


def bilinear(field, x0, y0, cell, x, y):
    """Sample a height field (ny, nx) with origin (x0, y0) and square `cell` at points x, y (any shape).

    Outside the grid the edge value is used.
    """
    ny, nx = field.shape
    fx = np.clip((x - x0) / cell, 0.0, nx - 1.000001)
    fy = np.clip((y - y0) / cell, 0.0, ny - 1.000001)
    ix = fx.astype(np.intp)
    iy = fy.astype(np.intp)
    ax = fx - ix
    ay = fy - iy
    f00 = field[iy, ix]
    f01 = field[iy, ix + 1]
    f10 = field[iy + 1, ix]
    f11 = field[iy + 1, ix + 1]
    return (f00 * (1 - ax) + f01 * ax) * (1 - ay) + (f10 * (1 - ax) + f11 * ax) * ay


def remap_any(img, mx, my, border=cv2.BORDER_REPLICATE):
    """cv2.remap (bilinear) at fractional pixel coordinates of any shape (remap wants < 32767 per side)."""
    shape = np.shape(mx)
    n = int(np.prod(shape))
    if len(shape) == 2 and shape[0] < 32767 and shape[1] < 32767:
        return cv2.remap(img, np.asarray(mx, np.float32), np.asarray(my, np.float32), cv2.INTER_LINEAR,
                         borderMode=border)
    cols = 1024
    rows = -(-n // cols)
    a = np.zeros(rows * cols, np.float32)
    b = np.zeros(rows * cols, np.float32)
    a[:n] = np.ravel(mx)
    b[:n] = np.ravel(my)
    out = cv2.remap(img, a.reshape(rows, cols), b.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return out.ravel()[:n].reshape(shape)


def _remap(f32, mx, my):
    """Bilinear samples of a float32 field at fractional cell coordinates."""
    return remap_any(f32, mx, my)


def ray_heightfield(o, d, field, x0, y0, cell, zlo, zhi=None, steps=32, bisect=10, chunk=8192):
    """First hit of rays from above with the surface z = field(x, y) (world z up), by marching + bisection.

    The surface exists only over the grid's rectangle and within [zlo, zhi] (zhi default: the field's
    maximum; pass a fixed bound to make each ray's result independent of the rest of the field). Rays are
    marched through the
    bounding box in `steps` equal steps (a fixed count, so a ray's result never depends on which other
    rays share the call; the blanket slab is ≤ ~0.5 m of ray, i.e. ≤ 1.6 cm steps, finer than any fold
    of a blanket smoothed over 4 cm); the first step below the surface brackets the hit, then the bracket
    is halved `bisect` times. Samples go through cv2.remap in float32 (SIMD bilinear): the ray is affine
    in the march parameter, so each sample costs a few float32 operations.
    """
    ny, nx = field.shape
    lo = np.array([x0, y0, zlo])
    hi = np.array([x0 + (nx - 1) * cell, y0 + (ny - 1) * cell, float(field.max()) + 1e-4 if zhi is None else zhi])
    t_in, t_out = ray_aabb_span(o, d, lo, hi)
    res = np.full(len(d), np.inf)
    ok = np.flatnonzero(t_out > t_in)
    if ok.size == 0:
        return res
    dd = d[ok]
    oo = np.broadcast_to(np.asarray(o, float), (len(d), 3))[ok]
    ti, span = t_in[ok], t_out[ok] - t_in[ok]
    # Entry point and per-unit-s increments, in cell units for x, y and metres for z.
    ax = ((oo[:, 0] + dd[:, 0] * ti - x0) / cell).astype(np.float32)
    ay = ((oo[:, 1] + dd[:, 1] * ti - y0) / cell).astype(np.float32)
    az = (oo[:, 2] + dd[:, 2] * ti).astype(np.float32)
    bx = (dd[:, 0] * span / cell).astype(np.float32)
    by = (dd[:, 1] * span / cell).astype(np.float32)
    bz = (dd[:, 2] * span).astype(np.float32)
    f32 = np.ascontiguousarray(field, dtype=np.float32)
    s = np.linspace(0.0, 1.0, steps + 1, dtype=np.float32)[None, :]
    k = np.zeros(len(ok), np.intp)
    anyb = np.zeros(len(ok), bool)
    for c0 in range(0, len(ok), chunk):
        c = slice(c0, c0 + chunk)
        mx = ax[c, None] + bx[c, None] * s
        my = ay[c, None] + by[c, None] * s
        below = (az[c, None] + bz[c, None] * s) <= _remap(f32, mx, my)
        anyb[c] = below.any(axis=1)
        k[c] = np.argmax(below, axis=1)
    # Entering through a side face already under the surface: the blanket's cut edge is hit at entry.
    edge = np.flatnonzero(anyb & (k == 0))
    res[ok[edge]] = ti[edge]
    sel = np.flatnonzero(anyb & (k > 0))
    if sel.size == 0:
        return res
    sa = s[0, k[sel] - 1]
    sb = s[0, k[sel]]
    ax, ay, az, bx, by, bz = (v[sel, None] for v in (ax, ay, az, bx, by, bz))
    for _ in range(bisect):
        sm = (0.5 * (sa + sb))[:, None]
        under = ((az + bz * sm) <= _remap(f32, ax + bx * sm, ay + by * sm))[:, 0]
        sb = np.where(under, sm[:, 0], sb)
        sa = np.where(under, sa, sm[:, 0])
    res[ok[sel]] = ti[sel] + span[sel] * (0.5 * (sa.astype(float) + sb))
    return res
