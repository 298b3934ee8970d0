"""A tiny analytic bedroom for the core tests (room, bed, boxes; exact depth), plus checks of the renderer.

World frame: metres, z up, floor z = 0, bed centred at the origin with its long axis along y. Independent
of appliance/sim on purpose: the core's known-answer tests need exact geometry, not a noise model.
"""

import math

import numpy as np

from appliance.recording import Intrinsics

ROOM = ((-2.0, -2.8, 0.0), (2.0, 1.1, 2.6))
MATTRESS_TOP = 0.5
BED = ((-0.46, -1.0, 0.08), (0.46, 1.0, MATTRESS_TOP))
INTR = Intrinsics.from_fov(160, 120, 70.0)


def rot_axis(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * k @ k


def look_at(position, target, tilt_deg=0.0, roll_deg=0.0):
    """World->camera rotation (rows: camera x, y, z in world coordinates), image up ~ world up,
    then pitched down by `tilt_deg` (about camera x) and rolled by `roll_deg` (about the optical axis)."""
    f = np.asarray(target, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(f, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    r_wc = np.stack([x, y, f])
    # Attitude offsets are rotations of the camera body, composed in the camera frame.
    off = rot_axis([1, 0, 0], -tilt_deg) @ rot_axis([0, 0, 1], roll_deg)
    return off.T @ r_wc


FOOT = ((0.0, -2.2, 1.95), (0.0, 0.05, 0.55))
SIDE = ((-1.75, 0.05, 1.85), (0.0, 0.05, 0.55))
CEILING = ((0.0, 0.05, 2.5), (0.0, 0.05, 0.5))


def _slab(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - o) / d
        t2 = (np.asarray(hi) - o) / d
    tn = np.nanmax(np.minimum(t1, t2), axis=-1)
    tf = np.nanmin(np.maximum(t1, t2), axis=-1)
    return tn, tf


def render(position, r_wc, boxes=(), intr=INTR, room=ROOM, bed=BED):
    """Exact depth (H, W) float32 (z along the optical axis) of the room, bed and solid boxes.

    Each ray is ``o + t · R_cw @ (x', y', 1)``; with a unit-z camera ray the parameter t is the depth z.
    """
    o = np.asarray(position, float)
    u = (np.arange(intr.width) - intr.cx) / intr.fx
    v = (np.arange(intr.height) - intr.cy) / intr.fy
    uu, vv = np.meshgrid(u, v)
    rc = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
    d = rc @ np.asarray(r_wc)           # row-vector form of R_cw @ rc
    d = np.where(np.abs(d) < 1e-12, 1e-12, d)
    # Inside the room: the exit distance.
    with np.errstate(divide="ignore"):
        t_room = np.min(np.where(d > 0, (np.asarray(room[1]) - o) / d, (np.asarray(room[0]) - o) / d), axis=-1)
    t = t_room
    for lo, hi in [bed, *boxes]:
        tn, tf = _slab(o, d, lo, hi)
        hit = (tn <= tf) & (tn > 1e-6)
        t = np.where(hit & (tn < t), tn, t)
    return t.astype(np.float32)


def plane_truth(position, r_wc, top=MATTRESS_TOP):
    """Mattress plane in the camera frame: (n toward the camera, d) with height = n·p + d."""
    return np.asarray(r_wc) @ np.array([0.0, 0.0, 1.0]), float(position[2] - top)


def test_render_mattress_points_lie_on_the_true_plane():
    pos, tgt = FOOT
    r_wc = look_at(pos, tgt)
    z = render(pos, r_wc)
    n, d = plane_truth(pos, r_wc)
    # The image centre looks at the mattress (the aim point is 5 cm above it).
    v, u = round(INTR.cy), round(INTR.cx)
    p = z[v, u] * np.array([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, 1.0])
    assert abs(n @ p + d) < 1e-4
    assert np.all(np.isfinite(z)) and np.all(z > 0)


def test_render_box_top_is_at_its_height():
    pos, tgt = CEILING
    r_wc = look_at(pos, tgt)
    z = render(pos, r_wc, boxes=[((-0.2, -0.3, 0.5), (0.2, 0.3, 0.7))])
    # Straight down at the box top: depth = camera height - box top.
    v, u = round(INTR.cy), round(INTR.cx)
    assert abs(z[v, u] - (2.5 - 0.7)) < 0.01
