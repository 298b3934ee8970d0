"""Pinhole camera of the simulated bedroom: placements, aim, pitch/roll/yaw offsets, rays, bed-plane truth.

World frame: metres, z up, floor at z = 0, bed centred at x = y = 0 with its long axis along y (head
at +y). Camera frame: OpenCV (x right, y down, z along the optical axis). `R_wc` maps world vectors to
camera vectors: p_cam = R_wc (p_world - position).
"""

import dataclasses
import itertools
import math

import numpy as np

from ..errors import SimulationError
from ..recording import Intrinsics
from .rotations import rot_x, rot_y, rot_z  # noqa: F401 (also imported from here)

# Nominal mounts (position, aim point) for a bed whose mattress top is at `top` m. Why these: a bedside
# camera is usually on a shelf or wall at the foot or side, ~1.3–1.5 m above the mattress, or on the ceiling.
PLACEMENTS = {
    "foot": ((0.0, -2.2, 1.95), (0.0, 0.05, 0.55)),
    "side": ((-1.75, 0.05, 1.85), (0.0, 0.05, 0.55)),
    "corner": ((-1.7, -2.3, 2.3), (0.0, 0.05, 0.55)),
    "ceiling": ((0.0, 0.05, 2.5), (0.0, 0.05, 0.5)),
}
DEFAULT_HFOV_DEG = 70.0


def look_at(position, target):
    """World->camera rotation (3, 3) of a camera at `position` looking at `target`, image up ≈ world up.

    Straight down (the ceiling mount) the image's up is taken as world +y (toward the bed head).
    """
    f = np.asarray(target, float) - np.asarray(position, float)
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(f, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    return np.stack([x, y, f])


@dataclasses.dataclass(frozen=True)
class Camera:
    """A posed pinhole camera: `position` (3,) world m, `R_wc` (3, 3) world->camera, `intrinsics`."""

    position: np.ndarray
    R_wc: np.ndarray
    intrinsics: Intrinsics

    @property
    def R_cw(self):
        return self.R_wc.T

    def rays(self):
        """(unit world directions (H, W, 3), cos factor (H, W)): depth along z = ray length * cos."""
        k = self.intrinsics
        u = np.arange(k.width, dtype=float)
        v = np.arange(k.height, dtype=float)
        uu, vv = np.meshgrid((u - k.cx) / k.fx, (v - k.cy) / k.fy)
        dc = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        norm = np.linalg.norm(dc, axis=-1)
        dw = (dc / norm[..., None]) @ self.R_wc   # row vector times R_wc == R_cw @ column vector
        return dw, 1.0 / norm

    def to_camera(self, p):
        """World points (..., 3) -> camera frame (..., 3)."""
        return (np.asarray(p) - self.position) @ self.R_wc.T

    def pixel_bbox(self, center, radius, margin=1):
        """Conservative pixel window (v0, v1, u0, u1) holding the image of a sphere; None if not in view."""
        k = self.intrinsics
        x, y, z = self.to_camera(center)
        if z - radius <= 0.02:
            return 0, k.height, 0, k.width
        zs = (z - radius, z + radius)
        us = [k.fx * (x + sx) / zz + k.cx for sx in (-radius, radius) for zz in zs]
        vs = [k.fy * (y + sy) / zz + k.cy for sy in (-radius, radius) for zz in zs]
        u0, u1 = int(math.floor(min(us))) - margin, int(math.ceil(max(us))) + 1 + margin
        v0, v1 = int(math.floor(min(vs))) - margin, int(math.ceil(max(vs))) + 1 + margin
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, k.width), min(v1, k.height)
        if u0 >= u1 or v0 >= v1:
            return None
        return v0, v1, u0, u1

    def bed_plane(self, top_z):
        """Plane of the mattress top (world z = top_z) in camera coordinates: (n (3,), d).

        n is the unit world-up direction in the camera frame (points toward a camera above the bed), and
        n·p + d is the height above the mattress top for a camera-frame point p.
        """
        n = self.R_wc @ np.array([0.0, 0.0, 1.0])
        d = float(self.position[2] - top_z)
        return n, d

    def truth(self, top_z):
        """JSON-ready pose and plane."""
        n, d = self.bed_plane(top_z)
        # Tilt of the optical axis below the horizontal and roll of the image about it (both in degrees).
        zc = self.R_wc[2]
        xc = self.R_wc[0]
        pitch = math.degrees(math.asin(max(-1.0, min(1.0, -zc[2]))))
        roll = math.degrees(math.asin(max(-1.0, min(1.0, xc[2]))))
        return {"position": [float(v) for v in self.position], "R_wc": self.R_wc.tolist(),
                "plane_normal": [float(v) for v in n], "plane_d": d, "camera_height_above_bed_m": d,
                "optical_axis_pitch_down_deg": pitch, "image_roll_deg": roll}


def make_camera(placement="foot", res=(160, 120), tilt_deg=0.0, roll_deg=0.0, yaw_deg=0.0,
                hfov_deg=DEFAULT_HFOV_DEG, position=None, target=None):
    """Build a camera at a named placement (or an explicit `position`/`target`), then offset its attitude.

    Parameters
    ----------
    placement : one of PLACEMENTS ('foot', 'side', 'corner', 'ceiling').
    res : (width, height) pixels.
    tilt_deg : extra pitch about the camera x axis (positive: optical axis further down).
    roll_deg : extra roll about the optical axis (positive: image turns clockwise as seen by the camera).
    yaw_deg : extra yaw about the camera y axis (positive: aim to the right).
    """
    if placement not in PLACEMENTS and position is None:
        raise SimulationError(f"placement {placement!r} unknown; allowed: {', '.join(PLACEMENTS)}")
    w, h = (int(res[0]), int(res[1]))
    if not (8 <= w <= 4096 and 8 <= h <= 4096):
        raise SimulationError(f"resolution {w}x{h} out of range (8..4096 per side)")
    pos0, tgt0 = PLACEMENTS.get(placement, (None, None))
    pos = np.asarray(position if position is not None else pos0, float)
    tgt = np.asarray(target if target is not None else tgt0, float)
    R = look_at(pos, tgt)
    R = attitude_offset(tilt_deg, roll_deg, yaw_deg) @ R
    return Camera(pos, R, Intrinsics.from_fov(w, h, hfov_deg))


def attitude_offset(tilt_deg=0.0, roll_deg=0.0, yaw_deg=0.0):
    """Camera-frame rotation applied after the nominal aim (R_wc' = offset @ R_wc)."""
    # Pitching the axis down: camera-frame vectors rotate about x so the new z has a larger +y (down).
    return rot_z(math.radians(roll_deg)) @ rot_x(math.radians(tilt_deg)) @ rot_y(-math.radians(yaw_deg))


def bumped(camera, dpitch_deg, dyaw_deg, droll_deg):
    """The same camera after a knock: its attitude turned by the given offsets, position unchanged."""
    return Camera(camera.position, attitude_offset(dpitch_deg, droll_deg, dyaw_deg) @ camera.R_wc,
                  camera.intrinsics)


# Drawn mounts (room="random"): which corner a 'corner' camera is in, with weights (why: a foot corner is
# the common shelf / wall spot; a head corner above a bedside table happens too).
CORNERS = {"foot-left": 0.375, "foot-right": 0.375, "head-left": 0.125, "head-right": 0.125}


def draw_camera(room, placement, res, rng, hfov_deg=None, tilt_deg=0.0, roll_deg=0.0, yaw_deg=0.0, tries=400):
    """Draw a camera for a `DrawnBedroom`: mount point, lens and aim from `rng`, then the given offsets.

    Height 1.2-2.6 m above the floor (a ceiling mount just under the ceiling), horizontal FOV 60-110° (unless
    `hfov_deg`), aimed at the bed with a random aim point and ±10° pitch, ±12° roll, ±10° yaw. A draw is
    kept only if the camera stands clear of walls, furniture, the space a person uses above and beside
    the bed and where people walk to the door (below 2 m), sees ≥ 92 % of the mattress top inside the
    image and ≥ 75 % unhidden by furniture (55 % in a cot), and has the sleeper's head and pelvis in
    view; otherwise it is drawn again (same `rng`, so per seed).

    Returns (Camera, mount dict for truth.json).
    """
    from . import raycast
    u = rng.uniform
    w, hl, top = room.bed_width / 2, room.bed_length / 2, room.mattress_top
    (x_lo, y_lo, _), (x_hi, y_hi, ceil) = room.room_lo, room.room_hi
    wres, hres = int(res[0]), int(res[1])
    edge = w + room.frame_margin_m + (0.05 if room.cot else 0.0)
    gx, gy = np.meshgrid(np.linspace(-w + 0.02, w - 0.02, 9), np.linspace(-hl + 0.02, hl - 0.02, 15))
    grid = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)], axis=1)
    occ = room.occluders()
    pers = room.person
    person = np.array([[pers["x"], pers["y"], top + 0.1],
                       [pers["x"], pers["y"] + 0.64 * pers["scale"], top + 0.12]])
    for attempt in range(1, tries + 1):
        kind = placement
        zmax = min(2.6, ceil - 0.08)
        z = u(1.2, zmax)
        if placement == "foot":
            x = u(max(x_lo + 0.1, -w - 0.3), min(x_hi - 0.1, w + 0.3))
            y = u(y_lo + 0.06, max(y_lo + 0.06, -hl - room.frame_margin_m - 0.35))
        elif placement == "side":
            sd = room.free_side
            wall = x_hi if sd > 0 else -x_lo
            x = sd * u(edge + 0.5, wall - 0.06)
            y = u(-0.7 * hl, 0.5 * hl)
        elif placement == "corner":
            names = [k for k in CORNERS if not (k.startswith("head") and _side(k) == room.wall_side)]
            p = np.array([CORNERS[k] for k in names])
            kind = "corner-" + str(rng.choice(names, p=p / p.sum()))
            sd = _side(kind)
            x = (x_hi if sd > 0 else x_lo) - sd * u(0.06, 0.3)
            y = y_lo + u(0.06, 0.3) if "foot" in kind else y_hi - u(0.06, 0.3)
        elif placement == "ceiling":
            z = min(2.6, ceil - u(0.03, 0.12))
            x = u(-0.4, 0.4) * w
            y = u(-0.6, 0.3) * hl
        else:
            raise SimulationError(f"placement {placement!r} unknown; allowed: {', '.join(PLACEMENTS)}")
        pos = np.array([x, y, z])
        target = np.array([u(-0.15, 0.15) * 2 * w, u(-0.2, 0.2) * 2 * hl, top + u(0.0, 0.15)])
        if placement == "ceiling" and rng.random() < 0.5:
            target = np.array([x, y, top])         # straight down
        hfov = float(hfov_deg) if hfov_deg is not None else u(60.0, 110.0)
        off = {"tilt_deg": u(-10.0, 10.0), "roll_deg": u(-12.0, 12.0), "yaw_deg": u(-10.0, 10.0)}
        if placement == "ceiling" and rng.random() < 0.5:
            off["roll_deg"] += 90.0                # the bed's long axis across the image
        if not _clear(room, pos, edge, placement):
            continue
        R = attitude_offset(off["tilt_deg"], off["roll_deg"], off["yaw_deg"]) @ look_at(pos, target)
        cam = Camera(pos, R, Intrinsics.from_fov(wres, hres, hfov))
        if _in_view(cam, grid, 0.0).mean() < 0.92 or not _in_view(cam, person, 2.0).all():
            continue
        d = grid - pos
        t = np.linalg.norm(d, axis=1)
        d = d / t[:, None]
        hidden = np.zeros(len(grid), bool)
        for lo, hi in occ:
            hidden |= raycast.ray_aabb(pos, d, np.array(lo), np.array(hi)) < t - 0.01
        # A cot's slatted sides hide much of its mattress from anywhere but above: 55 % there (after half
        # the draws failed, 15 % less: a far corner of a nursery sees a cot badly, and that happens).
        need = (0.55 if room.cot else 0.75) - (0.15 if attempt > tries // 2 else 0.0)
        if (~hidden).mean() < need:
            continue
        user = attitude_offset(tilt_deg, roll_deg, yaw_deg)
        cam = Camera(pos, user @ R, cam.intrinsics)
        mount = {"placement": kind, "position": [round(float(v), 4) for v in pos],
                 "target": [round(float(v), 4) for v in target], "hfov_deg": round(hfov, 3),
                 **{k: round(v, 3) for k, v in off.items()}, "draws": attempt}
        return cam, mount
    raise SimulationError(f"no valid {placement} camera in this room after {tries} draws")


def _side(name):
    return 1 if name.endswith("right") else -1


def _clear(room, pos, edge, placement):
    """Whether a camera at `pos` is inside the room, off the furniture and out of a person's way."""
    (x_lo, y_lo, _), (x_hi, y_hi, ceil) = room.room_lo, room.room_hi
    x, y, z = pos
    if not (x_lo + 0.04 <= x <= x_hi - 0.04 and y_lo + 0.04 <= y <= y_hi - 0.04 and 1.2 - 1e-9 <= z <= ceil - 0.02):
        return False
    for lo, hi, *_ in room.boxes:
        if all(lo[i] - 0.08 <= pos[i] <= hi[i] + 0.08 for i in range(3)):
            return False
    hl = room.bed_length / 2
    # Above or right beside the bed only on the ceiling, where a kneeling adult's head is ~0.3 m below.
    if abs(x) < edge + 0.3 and y > -hl - 0.3:
        return placement == "ceiling" and z > room.mattress_top + 1.5
    # Not where people walk and stand (a caregiver beside the bed, the way to the door) below head height.
    return z >= 2.0 or _path_distance(room, x, y) >= 0.5


def _path_distance(room, x, y):
    """Floor distance (m) from (x, y) to where people stand and walk on the free side of the bed."""
    from .motions import Layout
    lay = Layout.for_room(room)
    hl = room.bed_length / 2
    sx = lay.side * lay.caregiver_x
    pts = [np.array([sx, -0.4 * hl]), np.array([sx, 0.2 * hl]), np.array(lay.door)]
    q = np.array([x, y])
    best = np.inf
    for a, b in itertools.pairwise(pts):
        ab = b - a
        u = float(np.clip(np.dot(q - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(q - (a + u * ab))))
    return best


def _in_view(cam, pts, margin_px):
    """Which world points project inside the image (with a margin) in front of the camera."""
    pc = cam.to_camera(pts)
    k = cam.intrinsics
    ok = pc[:, 2] > 0.05
    zc = np.where(ok, pc[:, 2], 1.0)
    u = k.fx * pc[:, 0] / zc + k.cx
    v = k.fy * pc[:, 1] / zc + k.cy
    return ok & (u >= margin_px) & (u <= k.width - 1 - margin_px) & (v >= margin_px) & (v <= k.height - 1 - margin_px)
