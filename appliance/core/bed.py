"""Bed calibration: pick the mattress among the scene's planes, refit it, and measure the bed rectangle.

A bedroom seen from a bedside camera holds several planes: the floor, one to three walls, the mattress, the
pillow top, sometimes a night-stand. `choose_bed_plane` uses physics, not "the biggest plane":
- the camera is mounted upright (image "down" has a non-negative component along gravity, roll within
  ±45°) and looks down at the bed, so the up direction in the camera frame lies in the {-y, -z} quadrant;
  a horizontal plane's camera-facing normal therefore has a small image roll (|roll| <= 60°) whenever the
  camera is not looking straight down (tilt < 8°, where roll is undefined). Walls fail this: a side wall's normal is ±x (roll ±90°), the wall
  facing the camera has roll 180°.
  A camera looking steeply down (tilt < 40°, a ceiling mount) may be rotated any way about its axis, so
  there the roll is not tested;
- the camera is aimed at the bed: the orientation family whose planes hold most of the image centre is the
  horizontal one (the floor beside the bed is parallel, so it also points to the right family);
- the floor is parallel to the mattress and farther from the camera (0.3–0.7 m below it): among the
  parallel horizontal planes large enough to be a mattress, the bed is the nearest to the camera;
- a pillow, night-stand or torso is parallel too but much smaller than a mattress (area floor
  `min_bed_area_m2`, measured on the plane from the pixel footprints, so it does not depend on the camera
  distance);
- a technician-measured camera-to-mattress distance along the optical axis is a strong prior: the plane
  whose intersection with the optical axis lies closest to it (within 25 %) wins outright;
- a bed is level: a choice without the floor under it loses to a smaller plane (half the area floor) that
  has it (a plane slicing obliquely through bed, blanket and wall can be large).

The bed rectangle (the mattress's extent in its plane) is appliance/core/bedrect.py's.
"""

import dataclasses
import math

import cv2
import numpy as np

from .bedrect import (
    align_to_outline,
    BedRect,
    bed_outline,
    bed_rectangle,
    complete_rect,
    extend_across_bed,
    extend_along_bed,
    refine_direction,
)
from .geometry import FailedFit, _check_depth, _check_intrinsics, pixel_rays, valid_points
from .ransac import extract_planes, lstsq_plane
from .rotation import angle_between_deg, rotation_to_gravity, tilt_roll_deg
from .structure import structure_mask

MAX_ROLL_DEG = 60.0          # image roll allowed: ±45° mount tolerance plus pitch/roll coupling and noise
STRAIGHT_DOWN_DEG = 8.0      # below this tilt the image roll of gravity is undefined and not tested
STEEP_DEG = 40.0             # a camera this close to looking straight down may be rotated any way (ceiling)
MIN_REGION_SHARE = 0.25      # a calibration's flat mattress region holds at least this share of min_bed_area_m2
PARALLEL_DEG = 12.0          # planes within this angle belong to one orientation family
DISTANCE_PRIOR_TOL = 0.25    # relative tolerance on the technician distance


@dataclasses.dataclass(frozen=True)
class BedCalibration:
    """Everything the per-frame core needs about the bed, found once at calibration.

    Attributes
    ----------
    normal : ndarray (3,) float64, unit bed normal in the camera frame, toward the camera (up).
    d : float, metres: ``height = normal · p + d``; equals the camera's height above the mattress.
    R : ndarray (3, 3), gravity alignment (Rodrigues, eqs. 5-8): ``R @ normal == (0, -1, 0)``.
    rect : BedRect.
    tilt_deg, roll_deg : float, degrees (see `rotation.tilt_roll_deg`).
    inlier_ratio : float, mattress-plane pixels / valid pixels.
    rmse_m : float, metres, RMS distance of the mattress pixels to the plane.
    scale_source : str, "metric" or "distance:<m>".
    depth_scale : float, factor applied to incoming depth (1.0 for "metric"; from the technician distance).
    mattress_mask : ndarray (H, W) bool, pixels of the mattress plane at calibration.
    image_shape : (H, W).
    normal_source : "floor" (the bed's normal is the floor's: a level bed, see `_bed_from_floor`) or
        "mattress" (fitted to the mattress pixels alone, when no floor is in view).
    structure_mask : ndarray (H, W) bool or None, pixels that showed something standing at the bed's long
        sides at calibration (a wall, a headboard's post, a bedside table): never body (`structure_mask`).
    """

    normal: np.ndarray
    d: float
    R: np.ndarray
    rect: BedRect
    tilt_deg: float
    roll_deg: float
    inlier_ratio: float
    rmse_m: float
    scale_source: str
    depth_scale: float
    mattress_mask: np.ndarray
    image_shape: tuple
    normal_source: str = "mattress"
    structure_mask: np.ndarray = None

    def __bool__(self):
        return True

    @property
    def camera_height_above_bed_m(self):
        return float(self.d)

    def to_dict(self):
        """JSON-ready summary (the `nocturne calibrate` output)."""
        r = self.rect
        return {
            "plane_normal": [round(float(v), 6) for v in self.normal],
            "plane_d_m": round(float(self.d), 5),
            "tilt_deg": round(float(self.tilt_deg), 3),
            "roll_deg": round(float(self.roll_deg), 3),
            "camera_height_above_bed_m": round(float(self.d), 5),
            "inlier_ratio": round(float(self.inlier_ratio), 4),
            "rmse_m": round(float(self.rmse_m), 5),
            "scale_source": self.scale_source,
            "normal_source": self.normal_source,
            "depth_scale": round(float(self.depth_scale), 6),
            "bed": {"centre_m": [round(float(v), 4) for v in r.centre],
                    "e_len": [round(float(v), 5) for v in r.e_len],
                    "e_wid": [round(float(v), 5) for v in r.e_wid],
                    "length_m": round(2 * r.half_length, 4), "width_m": round(2 * r.half_width, 4)},
            "rotation_to_gravity": [[round(float(v), 6) for v in row] for row in self.R],
        }


def median_depth(frames):
    """Per-pixel median of a few depth frames (K, H, W) -> (H, W) float32, NaN where no frame is valid.

    Why: a calibration from one frame inherits that frame's noise and anything moving in it; the median of a
    few frames is robust to a moving limb and to a glitch frame.
    """
    a = np.asarray(frames, dtype=np.float32)
    if a.ndim == 2:
        return np.where(a > 0, a, np.float32(np.nan))
    if a.ndim != 3 or len(a) == 0:
        raise ValueError(f"`frames` must have shape (K, H, W) with K >= 1, got {a.shape}")
    a = np.where(a > 0, a, np.float32(np.nan))
    if len(a) == 1:
        return a[0]
    with np.errstate(all="ignore"):
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(a, axis=0).astype(np.float32)


def footprint_coef(normal, intrinsics, rays=None):
    """Per-pixel factor c with ``area_on_plane = z² · c`` (m²) for a pixel of depth z seen on the plane.

    A pixel subtends ``z² / (fx fy)`` m² at depth z perpendicular to the optical axis; projected onto a plane
    of normal n the footprint is ``z² / (fx fy |n · ray|)`` for the unit-z ray (derivation: the perpendicular
    area ``L² Ω`` with ``L = z |ray|``, ``Ω = 1/(fx fy |ray|³)``, divided by ``|n · ray| / |ray|``).
    """
    rays = pixel_rays(intrinsics) if rays is None else rays
    nr = np.abs(rays @ np.asarray(normal, dtype=np.float32))
    return (1.0 / (intrinsics.fx * intrinsics.fy * np.maximum(nr, 1e-3))).astype(np.float32)


def region_area_m2(z, region, normal, intrinsics, rays=None, scale=1.0):
    """Area (m²) on the plane of normal `normal` of the pixels of `region` (H, W bool) seen at depth `z`
    (metres, times `scale`)."""
    zr = z[region] * np.float32(scale)
    return float(np.sum(zr * zr * footprint_coef(normal, intrinsics, rays)[region]))


def _family(planes, i):
    return [j for j in range(len(planes)) if angle_between_deg(planes[i].normal, planes[j].normal) < PARALLEL_DEG]


def choose_bed_plane(planes, points, intrinsics, flat_index, camera_to_mattress_m=0.0,
                     min_bed_area_m2=0.6, pixel_step=1):
    """Index of the mattress among extracted planes, by physics (see the module docstring).

    Parameters
    ----------
    planes : list of PlaneFit over `points` (from `extract_planes`), normals toward the camera.
    points : ndarray (N, 3) float, metres, camera frame.
    intrinsics : Intrinsics of the image the points come from.
    flat_index : ndarray (N,) int, pixel index of each point in the (H, W) image (footprint areas).
    camera_to_mattress_m : float >= 0, technician distance along the optical axis (0: none).
    min_bed_area_m2 : float > 0, least visible mattress area on the plane.
    pixel_step : int, the decimation step of `points` (each point stands for step² pixels).

    Returns
    -------
    (index, why) : int and a short text, or FailedFit naming what was missing.
    """
    if camera_to_mattress_m < 0:
        raise ValueError(f"`camera_to_mattress_m` must be >= 0, got {camera_to_mattress_m}")
    if not min_bed_area_m2 > 0:
        raise ValueError(f"`min_bed_area_m2` must be > 0, got {min_bed_area_m2}")
    if not planes:
        return FailedFit("no plane found in the scene")
    rays = pixel_rays(intrinsics).reshape(-1, 3)
    z = points[:, 2].astype(np.float64)
    u = (flat_index % intrinsics.width).astype(np.float64)
    v = (flat_index // intrinsics.width).astype(np.float64)
    central = (np.abs(u - intrinsics.cx) < 0.25 * intrinsics.width) & (np.abs(v - intrinsics.cy) < 0.25 * intrinsics.height)
    cand = []
    info = {}
    for i, pl in enumerate(planes):
        tilt, roll = tilt_roll_deg(pl.normal)
        sel = pl.inliers
        coef = 1.0 / (intrinsics.fx * intrinsics.fy * np.maximum(np.abs(rays[flat_index[sel]] @ pl.normal), 1e-3))
        area = float(np.sum(z[sel] ** 2 * coef)) * pixel_step ** 2
        upright = tilt < STRAIGHT_DOWN_DEG or abs(roll) <= MAX_ROLL_DEG
        # A steeply looking-down camera (ceiling mount) may be rotated any way about its axis.
        steep = tilt < STEEP_DEG
        info[i] = {"tilt": tilt, "roll": roll, "area": area, "upright": upright,
                   "central": int(np.count_nonzero(sel & central))}
        if upright or steep:
            cand.append(i)
    if not cand:
        return FailedFit("no horizontal plane compatible with an upright camera (all planes look like walls)")
    if camera_to_mattress_m > 0:
        best, best_err = None, math.inf
        for i in cand:
            nz = planes[i].normal[2]
            if nz >= -1e-3:
                continue
            zc = -planes[i].d / nz          # where the optical axis meets the plane
            err = abs(zc - camera_to_mattress_m) / camera_to_mattress_m
            if err < best_err:
                best, best_err = i, err
        if best is not None and best_err <= DISTANCE_PRIOR_TOL:
            return best, f"plane meets the optical axis within {100 * best_err:.0f} % of the technician distance"
    big = [i for i in cand if info[i]["area"] >= min_bed_area_m2]
    if not big:
        return FailedFit(f"no horizontal plane of >= {min_bed_area_m2} m² (largest "
                         f"{max(info[i]['area'] for i in cand):.2f} m²)")
    # Strongest evidence: the bed-over-floor signature, a mattress-sized plane with a parallel plane
    # (the floor, >= 0.3 m² visible) 0.2-0.9 m farther from the camera. Walls have no parallel partner
    # that close. Orientation alone cannot tell a wall seen by a camera pitched 17° below the horizon from
    # a bed seen by a ceiling camera rotated 180°; this signature can.
    def over_floor(i):
        return any(0.2 <= planes[j].d - planes[i].d <= 0.9 and info[j]["area"] >= 0.3
                   for j in _family(planes, i) if j != i)

    paired = [i for i in big if over_floor(i)]
    if paired:
        bed = max(paired, key=lambda i: info[i]["central"] + 1e-9 * info[i]["area"])
        family = [j for j in _family(planes, bed) if j in big]
    else:
        # Otherwise the horizontal family is the orientation the camera is aimed at: the technician points
        # it at the bed, so the bed (or the floor beside it, which is parallel) fills the image centre.
        # Upright candidates come first: without the floor as a witness, a plane that would make the camera
        # upside down (a ceiling mount rotated 180°) loses to one that keeps it upright; a camera aimed
        # too high sees the wall in its centre, but that wall would put the camera upside down.
        pool = [i for i in big if info[i]["upright"]] or big
        lead = max(pool, key=lambda i: info[i]["central"] + 1e-9 * info[i]["area"])
        family = [j for j in _family(planes, lead) if j in big]
        bed = min(family, key=lambda j: planes[j].d)
        # A bed is level: the choice should have the floor under it. If it has none, but a smaller plane
        # does (half the area floor: a blanket over a sleeper can leave a side view only ~0.5 m² of flat
        # mattress), that one is the bed; the other was a plane slicing obliquely through bed, blanket and
        # wall (large, but 20-30° off the floor).
        # (A choice parallel to such a plane is the floor under it: `calibrate` then finds the bed's level
        # above it, and it stands.)
        small = [i for i in cand if info[i]["area"] >= 0.5 * min_bed_area_m2 and over_floor(i)
                 and angle_between_deg(planes[i].normal, planes[bed].normal) >= PARALLEL_DEG]
        if small and _floor_partner(planes, bed, len(points)) is None:
            paired = small
            bed = max(small, key=lambda i: info[i]["central"] + 1e-9 * info[i]["area"])
            family = [j for j in _family(planes, bed) if j in big]
    others = [j for j in family if j != bed]
    why = (f"mattress-sized plane with the floor {min(planes[j].d for j in _family(planes, bed) if j != bed) - planes[bed].d:.2f} m below"
           if paired else f"nearest of {len(family)} parallel horizontal plane(s) of >= {min_bed_area_m2} m² "
           "facing the image centre")
    if others and not paired:
        why += f"; the next (floor?) is {min(planes[j].d for j in others) - planes[bed].d:.2f} m farther"
    return bed, why


def _mattress_components(mask, points=None, min_fraction=0.25, max_offset_m=1.2):
    """Union of the connected components of `mask` that belong to the mattress.

    The largest component, plus every other one with >= `min_fraction` of its pixels whose 3-D centroid
    lies within `max_offset_m` of the largest one's. Why a union: a person lying across the bed can cut the
    visible mattress in two; both halves are bed. Why an opening first and the distance test: where a wall
    crosses the mattress plane its pixels are inliers too, in long thin bands (1-2 px) that touch the
    mattress at the head wall; a 3x3 opening cuts them off, and the kept components are grown back by one
    pixel within the inliers so the mattress edge is not lost.

    Parameters
    ----------
    mask : ndarray (H, W) bool, plane inliers.
    points : ndarray (H, W, 3) metres, optional; without it the distance test is skipped.
    """
    k3 = np.ones((3, 3), np.uint8)
    m8 = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, k3)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m8, connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, dtype=bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    big = int(np.argmax(areas)) + 1
    keep = [big]
    if points is not None:
        ok = mask & np.all(np.isfinite(points), axis=-1)
        flat_lab = lab[ok]
        pts = points[ok].astype(np.float64)
        cnt = np.bincount(flat_lab, minlength=n).astype(np.float64)
        cen = np.stack([np.bincount(flat_lab, weights=pts[:, j], minlength=n) for j in range(3)], axis=1)
        cen /= np.maximum(cnt, 1)[:, None]
    for i in range(1, n):
        if i == big or areas[i - 1] < min_fraction * areas[big - 1]:
            continue
        if points is not None and np.linalg.norm(cen[i] - cen[big]) > max_offset_m:
            continue
        keep.append(i)
    grown = cv2.dilate(np.isin(lab, keep).astype(np.uint8), k3)
    return grown.astype(bool) & mask


def calibrate(depth, intrinsics, plane_threshold_m=0.02, min_inlier_ratio=0.003, camera_to_mattress_m=0.0,
              max_points=20000, min_bed_area_m2=0.6, rng=None, bed_length_m=0.0, bed_width_m=0.0):
    """Find the bed plane, its gravity rotation and rectangle in one (median) depth frame.

    Parameters
    ----------
    depth : ndarray (H, W) float, metres along the optical axis; NaN/<= 0 invalid. Ideally the per-pixel
        median of a few frames (`median_depth`).
    intrinsics : Intrinsics matching `depth`.
    plane_threshold_m : float > 0, metres, inlier distance to a plane (the planes are found at twice it).
    min_inlier_ratio : float in (0, 1], least share of valid pixels on the mattress plane.
    camera_to_mattress_m : float >= 0, technician distance at the image centre along the optical axis
        (0: depth is taken as metric). When given, depth is rescaled so that the chosen plane meets the
        optical axis at exactly this distance (``depth_scale``; the plane normal is scale-invariant).
    max_points : int, the plane extraction runs on at most about this many pixels (regular decimation).
    min_bed_area_m2 : float, least visible mattress area.
    rng : None, int or Generator.
    bed_length_m, bed_width_m : float >= 0, metres, the mattress size if the technician measured it (0:
        unknown). It then replaces the visible extent (see `complete_rect`).

    Returns
    -------
    BedCalibration, or FailedFit (reason) when no plane qualifies as the bed. A chosen plane whose flat
    mattress region is under `MIN_REGION_SHARE` x `min_bed_area_m2` is not the bed: the choice is made again
    without it (up to three planes tried).
    """
    _check_intrinsics(intrinsics)
    depth = _check_depth(depth, intrinsics)
    if not (np.isfinite(plane_threshold_m) and plane_threshold_m > 0):
        raise ValueError(f"`plane_threshold_m` must be > 0, got {plane_threshold_m}")
    if not 0 < min_inlier_ratio <= 1:
        raise ValueError(f"`min_inlier_ratio` must be in (0, 1], got {min_inlier_ratio}")
    if not (np.isfinite(camera_to_mattress_m) and camera_to_mattress_m >= 0):
        raise ValueError(f"`camera_to_mattress_m` must be >= 0, got {camera_to_mattress_m}")
    for name, v in (("bed_length_m", bed_length_m), ("bed_width_m", bed_width_m)):
        if not (np.isfinite(v) and 0 <= v <= 4.0):
            raise ValueError(f"`{name}` must be 0 (unknown) or a size in metres up to 4, got {v}")
    size = (float(bed_length_m), float(bed_width_m), intrinsics)
    rng = np.random.default_rng(rng)
    # Monocular depth is not flat to 2 cm over a 2 m mattress (spatially smooth errors of ~1 cm, a blanket
    # 2-3 cm thick over most of it): finding the planes at twice the threshold keeps the mattress one plane
    # (the floor is 0.3-0.7 m away, the pillow top ~8 cm); the least-squares refit then uses the residuals'
    # own spread (3 robust sigmas), so the final plane is as tight as the data allows.
    thr = 1.0 * float(plane_threshold_m)
    z = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(z) & (z > 0)
    n_valid = int(np.count_nonzero(valid))
    if n_valid < 100:
        return FailedFit(f"only {n_valid} valid depth pixels")
    step = max(1, math.ceil(math.sqrt(n_valid / max_points)))
    pts, flat = valid_points(z, intrinsics, step=step)
    # Up to 8 planes: a wide lens sees floor, ceiling and three walls before the (smaller) mattress.
    planes = extract_planes(pts, thr, max_planes=8, min_inliers=max(50, len(pts) // 100), rng=rng)
    first_area = None
    for _ in range(3):
        cal, bed_i = _fit_bed(planes, pts, flat, z, valid, n_valid, step, thr, intrinsics, min_inlier_ratio,
                              camera_to_mattress_m, min_bed_area_m2, size)
        if not cal:
            return cal
        area = region_area_m2(z, cal.mattress_mask, cal.normal, intrinsics, scale=cal.depth_scale)
        if area >= MIN_REGION_SHARE * min_bed_area_m2:
            return cal
        # The chosen plane's flat region is smaller than any visible mattress: it was not the bed (under
        # depth noise, a plane slicing obliquely through body, blanket and wall above the mattress can pair
        # with the mattress as its "floor"). Choose again without it.
        first_area = area if first_area is None else first_area
        planes = planes[:bed_i] + planes[bed_i + 1:]
        if not planes:
            break
    return FailedFit(f"the bed plane's flat region is only {first_area:.2f} m², below "
                     f"{MIN_REGION_SHARE * min_bed_area_m2:.2f} m² (no plane found holds a mattress)")


def _fit_bed(planes, pts, flat, z, valid, n_valid, step, thr, intrinsics, min_inlier_ratio, camera_to_mattress_m,
             min_bed_area_m2, size):
    """`calibrate` on one set of extracted planes: (BedCalibration or FailedFit, index of the chosen plane)."""
    choice = choose_bed_plane(planes, pts, intrinsics, flat, camera_to_mattress_m, min_bed_area_m2,
                              pixel_step=step)
    if not choice:
        return choice, None
    bed_i, _why = choice
    n, d = planes[bed_i].normal, planes[bed_i].d
    rays = pixel_rays(intrinsics)
    zz = np.where(valid, z, np.float32(np.nan))
    pts_full = rays * zz[..., None]
    floor = _floor_partner(planes, bed_i, len(pts))
    cand = None
    if floor is None:
        # Is the chosen plane itself the floor, with the bed a flat level 0.25-0.9 m above it that the
        # plane extraction missed (a small bed in a wide view, a blanket breaking it up)?
        above = pts @ n + d
        lvl = above[(above > 0.25) & (above < 0.9)]
        if lvl.size:
            counts, _ = np.histogram(lvl, bins=np.arange(0.25, 0.9 + 1e-9, 0.01))
            counts = np.convolve(counts, [1, 1], mode="same")
            if counts.max() >= max(30, 0.003 * len(pts)):
                floor, cand = bed_i, (above > 0.25) & (above < 0.9)
    if floor is not None:
        fit = _bed_from_floor(planes, bed_i, floor, pts, flat, zz, rays, thr, pts_full, cand,
                              min_area_m2=0.25 * min_bed_area_m2 if cand is not None else 0.0,
                              intrinsics=intrinsics)
        if fit:
            n, d, region = fit
            return _finish(z, zz, rays, n, d, region, n_valid, min_inlier_ratio, camera_to_mattress_m,
                           "floor", size), bed_i

    # Refit on every full-resolution pixel of the plane's spatially coherent region, so the floor/wall
    # pixels that happen to cross the plane (thin bands) do not tilt it.
    # The fit uses the region's interior (one pixel in from its edges, where the bed's side faces and the
    # body's flanks graze the plane) and, within it, a threshold from the residuals' own spread (3 robust
    # sigmas, never above the RANSAC threshold): exact data then fits exactly, noisy data keeps its inliers.
    k3 = np.ones((3, 3), np.uint8)
    for _ in range(4):
        h = zz * (rays @ n.astype(np.float32)) + np.float32(d)
        inl = valid & (np.abs(h) < thr)
        region = _mattress_components(inl, pts_full)
        if np.count_nonzero(region) < 3:
            return FailedFit("bed plane has no coherent mattress region"), bed_i
        core = cv2.erode(region.astype(np.uint8), k3).astype(bool)
        if np.count_nonzero(core) < 50:
            core = region
        hr = h[core]
        sigma = 1.4826 * float(np.median(np.abs(hr - np.median(hr))))
        tight = core & (np.abs(h - np.median(hr)) <= min(thr, max(3.0 * sigma, 1e-4)))
        if np.count_nonzero(tight) < 3:
            tight = core
        fit = lstsq_plane(rays[tight] * zz[tight][:, None])
        if not fit:
            return FailedFit(f"mattress refit failed: {fit.reason}"), bed_i
        n, d = fit
    h = zz * (rays @ n.astype(np.float32)) + np.float32(d)
    region = _mattress_components(valid & (np.abs(h) < thr), pts_full)
    return _finish(z, zz, rays, n, d, region, n_valid, min_inlier_ratio, camera_to_mattress_m, "mattress",
                   size), bed_i


def _floor_partner(planes, bed_i, n_points):
    """Index of the floor under the bed among `planes` (parallel, 0.2-0.9 m farther, >= 2 % of the
    points), or None."""
    best = None
    for j, pl in enumerate(planes):
        if j == bed_i or np.count_nonzero(pl.inliers) < 0.02 * n_points:
            continue
        parallel = angle_between_deg(pl.normal, planes[bed_i].normal) < PARALLEL_DEG
        if parallel and 0.2 <= pl.d - planes[bed_i].d <= 0.9 and \
                (best is None or np.count_nonzero(pl.inliers) > np.count_nonzero(planes[best].inliers)):
            best = j
    return best


def _bed_from_floor(planes, bed_i, floor_j, pts, flat, zz, rays, thr, pts_full, cand_points=None,
                    min_area_m2=0.3, intrinsics=None):
    """Bed plane with the floor's normal: (n, d, region) or FailedFit.

    Why: a bed is level, so its normal is the floor's, and the floor is a large, bare plane whose normal
    the depth noise barely tilts, while the mattress is small and mostly covered (blanket, body, pillow):
    a plane fitted to it alone can tilt by several degrees across a blanket draped over a body. With the
    normal fixed, only the mattress level is left to find: the mode of the heights above the floor within
    the bed candidate's region, refined to the median of the flat pixels at that level.

    `cand_points`, optional (N,) bool over `pts`, marks where to look for the bed when the bed candidate
    turned out to be the floor itself.
    """
    fl = planes[floor_j]
    fp = pts[fl.inliers]
    n, d_floor = fl.normal, fl.d
    for _ in range(2):
        # Within 3 robust sigmas of the floor: the walls' and furniture's bands along it do not tilt it.
        r = fp @ n + d_floor
        med = np.median(r)
        sigma = 1.4826 * float(np.median(np.abs(r - med)))
        fit = lstsq_plane(fp[np.abs(r - med) <= max(3.0 * sigma, 1e-4)])
        if not fit:
            return fit
        n_new, d_new = fit
        n, d_floor = (n_new, d_new) if n_new @ n > 0 else (-n_new, -d_new)
    nr = rays @ n.astype(np.float32)
    above_floor = zz * nr + np.float32(d_floor)
    cand = np.zeros(zz.shape, bool)
    cand.ravel()[flat[planes[bed_i].inliers if cand_points is None else cand_points]] = True
    cand = cv2.dilate(cand.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    hb = above_floor[cand]
    hb = hb[np.isfinite(hb) & (hb > 0.15) & (hb < 1.2)]
    if hb.size < 50:
        return FailedFit("too few pixels above the floor in the bed region")
    # The mattress (or the blanket on it) is the flat level: the mode of the heights above the floor in
    # the bed region (side faces and the body spread over many heights, a flat top piles into one bin).
    counts, edges = np.histogram(hb, bins=np.arange(0.15, 1.2 + 1e-9, 0.01))
    counts = np.convolve(counts, [1, 2, 1], mode="same")
    level = float(edges[int(np.argmax(counts))] + 0.005)
    d = d_floor - level
    region = None
    for _ in range(3):
        h = zz * nr + np.float32(d)
        region = _mattress_components(np.isfinite(h) & (np.abs(h) < thr), pts_full)
        if np.count_nonzero(region) < 20:
            region = np.isfinite(h) & (np.abs(h) < thr) & cand   # too small to survive the opening
        if np.count_nonzero(region) < 20:
            return FailedFit("no flat mattress level above the floor")
        d -= float(np.median(h[region]))
    if intrinsics is not None and min_area_m2 > 0:
        # Above a plane first taken for the bed, the level must be mattress-sized (its visible flat part),
        # so a night-stand or shelf top above a mistaken "floor" is not taken for the bed.
        area = region_area_m2(zz, region, n, intrinsics, rays)
        if area < min_area_m2:
            return FailedFit(f"the flat level above the floor is only {area:.2f} m²")
    return n, float(d), region


def _finish(z, zz, rays, n, d, region, n_valid, min_inlier_ratio, camera_to_mattress_m, normal_source, size):
    """Ratio, rmse, technician scale, rectangle and rotation of a fitted bed plane -> BedCalibration.

    `size` is (bed_length_m, bed_width_m, intrinsics) for `complete_rect`."""
    k3 = np.ones((3, 3), np.uint8)
    h = zz * (rays @ n.astype(np.float32)) + np.float32(d)
    ratio = float(np.count_nonzero(region)) / n_valid
    if ratio < min_inlier_ratio:
        return FailedFit(f"the bed plane holds {100 * ratio:.1f} % of the valid pixels, below "
                         f"min_inlier_ratio {100 * min_inlier_ratio:.1f} %")
    # RMSE over the region's interior: its one-pixel rim grazes the bed's side faces and the body's flanks.
    core = cv2.erode(region.astype(np.uint8), k3).astype(bool)
    core = core if np.count_nonzero(core) >= 50 else region
    rmse = float(np.sqrt(np.mean(h[core].astype(np.float64) ** 2)))
    scale, source = 1.0, "metric"
    if camera_to_mattress_m > 0:
        if n[2] > -1e-3:
            return FailedFit("the optical axis does not meet the bed plane; the technician distance cannot "
                             "set the scale")
        scale = camera_to_mattress_m / (-d / n[2])
        source = f"distance:{camera_to_mattress_m:g}"
        d = d * scale
        rmse *= scale
    pts = rays * (zz * np.float32(scale))[..., None]
    outline, flat = bed_outline(pts, n, d, region, size[2])
    rect = bed_rectangle(pts[flat], n, d)
    if not rect:
        return rect
    outline = pts[outline]
    rect = align_to_outline(rect, outline, n, d)
    rect = extend_along_bed(extend_across_bed(extend_along_bed(rect, outline), outline), outline)
    rect = refine_direction(rect, outline, n, d)
    rect = complete_rect(rect, pts, n, d, size[2], size[0], size[1])
    tilt, roll = tilt_roll_deg(n)
    return BedCalibration(normal=n, d=float(d), R=rotation_to_gravity(n), rect=rect, tilt_deg=tilt,
                          roll_deg=roll, inlier_ratio=ratio, rmse_m=rmse, scale_source=source,
                          depth_scale=float(scale), mattress_mask=region, image_shape=z.shape,
                          normal_source=normal_source, structure_mask=structure_mask(pts, n, d, rect))


def refit_calibration(cal, normal, d):
    """The same calibration on a slightly different plane (normal, d): rotation, tilt, roll and the bed
    rectangle follow (rescaled by d / cal.d and projected onto the new plane); mask, ratio, rmse kept.

    Parameters
    ----------
    cal : BedCalibration.
    normal : array-like (3,), unit-normalised here; flipped toward the camera if needed.
    d : float, metres, in the calibration's (depth_scale-corrected) units.
    """
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    if n @ cal.normal < 0:
        n, d = -n, -d
    r = cal.rect
    # A different offset d means the first calibration's depth scale was off by d / cal.d: every length
    # measured with it (the rectangle) scales by the same factor, then moves onto the new plane.
    s = float(d) / cal.d if cal.d > 0 else 1.0
    centre = r.centre * s
    centre = centre - (n @ centre + d) * n
    e_len = r.e_len - (r.e_len @ n) * n
    e_len /= np.linalg.norm(e_len)
    rect = BedRect(centre=centre, e_len=e_len, e_wid=np.cross(n, e_len), half_length=r.half_length * s,
                   half_width=r.half_width * s)
    tilt, roll = tilt_roll_deg(n)
    return dataclasses.replace(cal, normal=n, d=float(d), R=rotation_to_gravity(n), rect=rect, tilt_deg=tilt,
                               roll_deg=roll)
