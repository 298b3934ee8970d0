"""The bed rectangle: the mattress's extent in its plane, from the flat level and what lies on it.

`calibrate` (bed.py) finds the mattress plane and its flat level; this module turns them into a `BedRect`:
the flat level's minimum-area rectangle (`bed_rectangle`) gives the bed's direction, the outline of
everything lying on the mattress (`bed_outline`: sleeper, pillow, blanket) its length and width
(`extend_along_bed`, `extend_across_bed`) and, turned to the whole outline's long sides, its direction
(`refine_direction`); the ends the camera cannot see are completed to the technician's size or a standard
mattress (`complete_rect`). Measured against the simulator's truth for every
camera placement by bench/bed_fit.py.
"""

import dataclasses
import math

import cv2
import numpy as np

from .geometry import FailedFit, facing_cosine, plan_connected, plan_pieces

# The bed's outline (see `bed_outline`): what lies on a mattress stays within this band of heights above
# the fitted level. Low end: the bare mattress is ~3 cm below a blanket the level may have been fitted to
# (plus depth noise); the floor is >= 0.25 m down. High end: a lying adult's hip under a blanket is
# ~0.35 m; a headboard's top (~0.45 m) and a sitting person are above.
BAND_LOW_M, BAND_HIGH_M = -0.05, 0.40
UP_FACING_COS = 0.5          # surfaces within 60° of the bed normal: mattress, blanket, pillow, body tops
OUTLINE_CELL_M = 0.025       # plan-view grid of the outline (a night-stand 13 cm from the bed stays apart)
# Without a technician-entered size, an end of the bed that the camera cannot see (out of the image, or
# hidden behind what lies on the bed) is extended to a standard mattress (EU single 90 x 200 cm; US twin
# 99 x 191 cm): a bed is never shorter than a lying person, and the regions are thirds of the whole bed.
DEFAULT_BED_LENGTH_M, DEFAULT_BED_WIDTH_M = 2.0, 0.9
PROBE_OUT_M = 0.08           # edge probes lie this far outside the rectangle (past a blanket's drape)


@dataclasses.dataclass(frozen=True)
class BedRect:
    """The mattress rectangle, in the bed plane.

    Attributes
    ----------
    centre : ndarray (3,) float64, metres, camera frame, on the plane.
    e_len : ndarray (3,), unit, along the bed's long side; oriented away from the camera along the optical
        axis (``e_len[2] >= 0``), so region 0 is the end nearer the camera. When the bed lies across the
        view (``|e_len[2]| < ACROSS_VIEW``: a side or ceiling camera) neither end is nearer and that sign
        would flip with a fraction of a degree of fit noise; then e_len points to the image's left or top,
        whichever its larger image component is (``orient_e_len``), as the simulator's truth does.
    e_wid : ndarray (3,), unit, ``normal x e_len`` (across the bed).
    half_length, half_width : float, metres.
    """

    centre: np.ndarray
    e_len: np.ndarray
    e_wid: np.ndarray
    half_length: float
    half_width: float


ACROSS_VIEW = 0.1            # |e_len[2]| below this: the bed lies across the view (within ~6°)


def orient_e_len(e_len):
    """The sign convention of `BedRect.e_len` (see there): (3,) -> (3,) float64."""
    e = np.asarray(e_len, dtype=np.float64)
    if abs(e[2]) >= ACROSS_VIEW:
        return e if e[2] >= 0 else -e
    k = 0 if abs(e[0]) >= abs(e[1]) else 1
    return e if e[k] <= 0 else -e


def _plane_basis(n):
    """In-plane orthonormal (a, b): a = the optical axis projected on the plane (x when looking straight
    down), b = n x a."""
    a = np.array([0.0, 0.0, 1.0]) - n[2] * n
    if np.linalg.norm(a) < 1e-6:
        a = np.array([1.0, 0.0, 0.0]) - n[0] * n
    a /= np.linalg.norm(a)
    return a, np.cross(n, a)


def bed_outline(points, normal, d, region, intrinsics):
    """The bed as seen from above: the flat mattress region plus what lies on it (two (H, W) bool masks).

    Why: the flat level the plane is fitted to is only part of the mattress. A blanket 2-3 cm thick
    makes the covered part one level and the bare head end another, and the fit keeps one of them; the
    sleeper, the pillow and the blanket over the body cover the rest. From the side or a corner the body
    also hides the mattress behind it. The bed's extent is the mattress *with* its load: every pixel
    within the band of heights a lying person, pillow and blanket occupy above the mattress
    (`BAND_LOW_M`..`BAND_HIGH_M`), on a surface facing up (so the headboard's face, walls, the bed's side
    faces and a night-stand's sides drop out), and connected on the floor plan to the flat region
    (`plan_connected`: a night-stand top 13 cm from the bed is not bed).

    Parameters
    ----------
    points : ndarray (H, W, 3) float32, metres, camera frame (depth_scale applied); NaN invalid.
    normal, d : the bed plane (normal unit, toward the camera), metres.
    region : ndarray (H, W) bool, the flat mattress pixels (always part of the outline).
    intrinsics : Intrinsics of the image (the plan-view sample spacing).

    Returns
    -------
    outline : ndarray (H, W) bool.
    flat : ndarray (H, W) bool, the part of `region` that is bed (its main piece on the plan).
    """
    n = np.asarray(normal, dtype=np.float64)
    h = points @ n.astype(np.float32) + np.float32(d)
    with np.errstate(invalid="ignore"):
        band = (h > BAND_LOW_M) & (h < BAND_HIGH_M) & (facing_cosine(points, n) > UP_FACING_COS)
    band |= region
    p = points[band].astype(np.float64)
    a, b = _plane_basis(n)
    uv = np.stack([p @ a, p @ b], axis=1)
    # Sample spacing on the plane along the grazing direction: z |ray|² / (f |n · ray|) for ray = p / z.
    # The closing must bridge it, or a bed seen at a grazing angle falls apart into strips of samples.
    z = p[:, 2]
    ray = p / z[:, None]
    spacing = z * np.sum(ray * ray, axis=1) / (min(intrinsics.fx, intrinsics.fy) * np.maximum(np.abs(ray @ n), 1e-3))
    radius = 1 if np.percentile(spacing, 90) <= 2 * OUTLINE_CELL_M else 2
    # The bed is the piece holding most of the flat level: a night-stand top at mattress height that the
    # plane threshold took into the flat region is a piece of its own, 10-20 cm away on the plan.
    pieces = plan_pieces(uv, OUTLINE_CELL_M, radius, 1)
    seed = region[band]
    counts = np.bincount(pieces[seed], minlength=1)
    counts[0] = 0
    flat = region.copy()
    if counts.max() >= 0.5 * np.count_nonzero(seed):
        flat[band] = seed & (pieces == np.argmax(counts))
    keep = plan_connected(uv, flat[band], OUTLINE_CELL_M, radius)
    out = np.zeros(region.shape, bool)
    out[band] = keep
    return out, flat


ALIGN_MIN_ASPECT = 1.2       # the outline's rectangle must be this elongated to say which way the bed lies
ALIGN_AGREE_DEG = 45.0       # the flat level turned by more than this from the outline is across the bed
RAISED_M = 0.08              # outline points this high are what lies on the bed (a sleeper, a pillow)


def align_to_outline(rect, points, normal, d):
    """The flat level's rectangle turned to the direction the whole bed outline shows, when they disagree.

    Why: the flat level is often a piece of the bed lying across it -- the bare head end of a wide bed
    above the pillows, or the strip between a sleeper and a wall -- and its minimum-area rectangle then has
    its long side across the bed; the later steps only stretch and turn by a few degrees, so the bed came out
    square and turned by 90 degrees. The outline (mattress with its load: sleeper, pillow, blanket) is the
    whole bed, and its long side is the bed's when it is clearly elongated. When it is nearly square (a king
    size bed seen whole) the sleeper says it: a lying person's long axis runs along the bed.

    Parameters
    ----------
    rect : BedRect of the flat level (`bed_rectangle`).
    points : ndarray (N, 3) metres, camera frame, the outline's points (`bed_outline`).
    normal, d : the bed plane.

    Returns
    -------
    BedRect: `rect` itself, or the bounding rectangle of its corners in the new direction.
    """
    n = np.asarray(normal, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 50:
        return rect
    out = bed_rectangle(p, n, d)
    if not out:
        return rect
    agree = math.cos(math.radians(ALIGN_AGREE_DEG))
    if out.half_length >= ALIGN_MIN_ASPECT * out.half_width:
        e = out.e_len
    else:
        h = p @ n + d
        raised = p[h > RAISED_M]
        if len(raised) < 50:
            return rect
        q = raised - np.outer(raised @ n + d, n)
        q -= q.mean(axis=0)
        w, v = np.linalg.eigh(q.T @ q)
        if not w[2] >= 4.0 * w[1]:     # axis ratio >= 2: elongated enough to be a lying body
            return rect
        e = v[:, 2] - (v[:, 2] @ n) * n
        e /= np.linalg.norm(e)
    if abs(float(e @ rect.e_len)) >= agree:
        return rect
    e_len = orient_e_len(e)
    e_wid = np.cross(n, e_len)
    corners = np.array([rect.centre + a * rect.half_length * rect.e_len + b * rect.half_width * rect.e_wid
                        for a in (-1, 1) for b in (-1, 1)]) - rect.centre
    sl, sw = corners @ e_len, corners @ e_wid
    return BedRect(centre=rect.centre + 0.5 * (sl.max() + sl.min()) * e_len + 0.5 * (sw.max() + sw.min()) * e_wid,
                   e_len=e_len, e_wid=e_wid, half_length=0.5 * float(sl.max() - sl.min()),
                   half_width=0.5 * float(sw.max() - sw.min()))


def extend_along_bed(rect, points, margin_m=0.05):
    """The flat region's rectangle stretched along the bed to the outline points lying across it.

    Why: the flat region gives the bed's direction but only part of its length (a blanket or the bare
    head end is a different level; the sleeper and pillow cover the rest). The outline (`bed_outline`)
    gives the length; taken whole it would also reach what stands beside the bed at mattress height (a
    night-stand, or the ramp a depth network smears between the sleeper's head and the furniture behind),
    so only outline points within the rectangle's width (plus `margin_m`) count. The width is
    `extend_across_bed`'s job, a far long side hidden behind the sleeper `complete_rect`'s.

    Parameters
    ----------
    rect : BedRect of the flat region.
    points : ndarray (N, 3) metres, camera frame, the outline's points.
    margin_m : float, metres.
    """
    p = np.asarray(points, dtype=np.float64) - rect.centre
    sel = np.abs(p @ rect.e_wid) <= rect.half_width + margin_m
    if np.count_nonzero(sel) < 20:
        return rect
    s = p[sel] @ rect.e_len
    # The outermost 0.5 % are trimmed, as in `bed_rectangle`.
    lo, hi = np.percentile(s, [0.5, 99.5])
    lo, hi = min(float(lo), -rect.half_length), max(float(hi), rect.half_length)
    return BedRect(centre=rect.centre + 0.5 * (lo + hi) * rect.e_len, e_len=rect.e_len, e_wid=rect.e_wid,
                   half_length=0.5 * (hi - lo), half_width=rect.half_width)


COVER_CELL_M = (0.02, 0.10)  # (across, along) cells of the cover profile
MIN_COVER = 0.3              # share of the bed's length a strip across must be covered to be bed


def extend_across_bed(rect, points):
    """The rectangle widened to the strips along the bed that the outline covers over most of its length.

    Why: the flat level can be one strip beside the sleeper (the body and the blanket on it are not flat),
    so its width is not the bed's. Across the bed, the outline's strips (2 cm wide, along the whole
    length) are bed while each is covered over >= `MIN_COVER` of the length (the sleeper's body covers
    ~85 %, the mattress and blanket all of it); the first strip outward that is not ends the bed. What
    stands beside the bed at mattress height is short along it (a night-stand: ~0.4 m of 2 m) and apart
    (the floor between, or only the few points a depth network smears across the gap): it is not taken in.

    Parameters
    ----------
    rect : BedRect (its length already stretched along the bed, `extend_along_bed`).
    points : ndarray (N, 3) metres, camera frame, the outline's points.
    """
    p = np.asarray(points, dtype=np.float64) - rect.centre
    s_len, s_wid = p @ rect.e_len, p @ rect.e_wid
    sel = (np.abs(s_len) <= rect.half_length) & (np.abs(s_wid) <= 2.0)
    if np.count_nonzero(sel) < 20:
        return rect
    cw, cl = COVER_CELL_M
    n_len = max(1, math.ceil(2 * rect.half_length / cl))
    iw = np.floor((s_wid[sel] + 2.0) / cw).astype(np.int64)
    il = np.clip(np.floor((s_len[sel] + rect.half_length) / cl).astype(np.int64), 0, n_len - 1)
    n_wid = math.ceil(4.0 / cw) + 1
    occ = np.zeros((n_wid, n_len), bool)
    occ[iw, il] = True
    cover = occ.mean(axis=1)
    lo = int(np.floor((2.0 - rect.half_width) / cw))
    hi = int(np.floor((2.0 + rect.half_width) / cw))
    while lo > 0 and cover[lo - 1] >= MIN_COVER:
        lo -= 1
    while hi < n_wid - 1 and cover[hi + 1] >= MIN_COVER:
        hi += 1
    w_lo = min(lo * cw - 2.0, -rect.half_width)
    w_hi = max((hi + 1) * cw - 2.0, rect.half_width)
    return BedRect(centre=rect.centre + 0.5 * (w_lo + w_hi) * rect.e_wid, e_len=rect.e_len, e_wid=rect.e_wid,
                   half_length=rect.half_length, half_width=0.5 * (w_hi - w_lo))


def refine_direction(rect, points, normal, d, margin_m=0.05, max_turn_deg=10.0):
    """`rect` turned about its centre to the direction of the rectangle of the outline points inside it
    (plus `margin_m`), when that is within `max_turn_deg`; its size and centre are kept (they came from the
    outline already, and the margin would otherwise widen it at every call).

    Why: the direction came from the flat level, often a part of the bed (the blanket's 1.4 m, a strip
    beside the sleeper) whose short or ragged edges leave the angle a few degrees off; the whole bed's
    outline has two full-length long sides. Only points inside the rectangle count, so nothing beside the
    bed turns it.
    """
    p = np.asarray(points, dtype=np.float64)
    q = p - rect.centre
    inside = (np.abs(q @ rect.e_len) <= rect.half_length + margin_m) & \
        (np.abs(q @ rect.e_wid) <= rect.half_width + margin_m)
    if np.count_nonzero(inside) < 20:
        return rect
    new = bed_rectangle(p[inside], normal, d)
    if not new or abs(float(new.e_len @ rect.e_len)) < math.cos(math.radians(max_turn_deg)):
        return rect
    return dataclasses.replace(rect, e_len=new.e_len, e_wid=new.e_wid)


def _edge_open(rect, points, normal, d, intrinsics, axis, sign):
    """Whether the camera cannot see where the bed ends on one side of `rect` (True: the bed may go on).

    Probes on the plane `PROBE_OUT_M` beyond the edge vote, each by what its pixel shows: outside the image,
    or the bed's own level there (the outline missed it), or something nearer that lies inside the
    rectangle (the sleeper seen in front of the far edge) -> open; the floor (farther than the probe), or
    something nearer standing at or beyond the edge (a headboard, a wall, furniture) -> closed.
    """
    n = np.asarray(normal, dtype=np.float64)
    if axis == 0:
        e, h, e2, h2 = rect.e_len, rect.half_length, rect.e_wid, rect.half_width
    else:
        e, h, e2, h2 = rect.e_wid, rect.half_width, rect.e_len, rect.half_length
    votes = [0, 0]
    for t in np.linspace(-0.8 * h2, 0.8 * h2, 9):
        q = rect.centre + sign * (h + PROBE_OUT_M) * e + t * e2
        if q[2] <= 0.05:
            votes[1] += 1
            continue
        u = round(intrinsics.fx * q[0] / q[2] + intrinsics.cx)
        v = round(intrinsics.fy * q[1] / q[2] + intrinsics.cy)
        if not (0 <= u < intrinsics.width and 0 <= v < intrinsics.height):
            votes[1] += 1
            continue
        m = points[v, u].astype(np.float64)
        if not np.all(np.isfinite(m)):
            continue
        if m[2] > q[2] + 0.03:
            votes[0] += 1
        elif m[2] >= q[2] - 0.03:
            votes[1] += 1
        else:
            beyond = sign * ((m - (m @ n + d) * n - rect.centre) @ e) - h
            votes[0 if beyond >= -0.03 else 1] += 1
    return votes[1] > votes[0]


def complete_rect(rect, points, normal, d, intrinsics, bed_length_m=0.0, bed_width_m=0.0):
    """The whole mattress from its visible outline: known sizes, or unseen ends extended.

    For each axis, the target size is the technician's (`bed_length_m` / `bed_width_m` > 0); without it,
    the visible size, raised to a standard mattress (`DEFAULT_BED_LENGTH_M`, `DEFAULT_BED_WIDTH_M`) when an
    end is not seen (`_edge_open`). The rectangle grows or shrinks on the open side and keeps a closed
    (seen) end in place; with both ends open or both closed it keeps its centre.

    Parameters
    ----------
    rect : BedRect of the outline (`extend_along_bed`, `extend_across_bed`, `refine_direction`).
    points : ndarray (H, W, 3) float32, metres, camera frame (depth_scale applied); NaN invalid.
    normal, d : the bed plane.
    intrinsics : Intrinsics of the image.
    bed_length_m, bed_width_m : float, metres, 0 for unknown.

    Returns
    -------
    BedRect.
    """
    if 0 < bed_length_m < bed_width_m:
        # Entered the wrong way round: the length of a bed is its longer side.
        bed_length_m, bed_width_m = bed_width_m, bed_length_m
    centre = np.asarray(rect.centre, dtype=np.float64)
    halves = [rect.half_length, rect.half_width]
    for axis, (known, default) in enumerate(((bed_length_m, DEFAULT_BED_LENGTH_M),
                                             (bed_width_m, DEFAULT_BED_WIDTH_M))):
        lo = _edge_open(rect, points, normal, d, intrinsics, axis, -1)
        hi = _edge_open(rect, points, normal, d, intrinsics, axis, +1)
        h = halves[axis]
        if known > 0:
            target = known / 2
        elif (lo or hi) and 2 * h < default:
            target = default / 2
        else:
            continue
        shift = (target - h) * (1.0 if hi and not lo else -1.0 if lo and not hi else 0.0)
        centre = centre + shift * (rect.e_len if axis == 0 else rect.e_wid)
        halves[axis] = float(target)
    if halves[1] > halves[0]:
        # A known width above the fitted length means the fit took the bed's width for its length.
        e_len = orient_e_len(rect.e_wid)
        return BedRect(centre=centre, e_len=e_len, e_wid=np.cross(normal, e_len), half_length=halves[1],
                       half_width=halves[0])
    return BedRect(centre=centre, e_len=rect.e_len, e_wid=rect.e_wid, half_length=halves[0],
                   half_width=halves[1])


def bed_rectangle(points, normal, d):
    """Minimum-area rectangle of mattress points in the bed plane.

    Parameters
    ----------
    points : ndarray (N, 3), metres, camera frame, mattress pixels (N >= 3).
    normal, d : the bed plane (normal unit, toward the camera).

    Returns
    -------
    BedRect, or FailedFit when fewer than 3 points.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 3:
        return FailedFit(f"bed rectangle needs >= 3 mattress points, got {len(p)}")
    n = np.asarray(normal, dtype=np.float64)
    a, b = _plane_basis(n)
    proj = p - np.outer(p @ n + d, n)
    uv = np.stack([proj @ a, proj @ b], axis=1)
    # Trim the outermost 0.5 % on each axis: stray inliers (a blanket edge, depth bleeding) should not
    # stretch the rectangle.
    lo, hi = np.percentile(uv, [0.5, 99.5], axis=0)
    keep = np.all((uv >= lo) & (uv <= hi), axis=1)
    (cu, cv), (w, h), ang = cv2.minAreaRect(uv[keep].astype(np.float32))
    ang = math.radians(ang)
    ax1 = np.array([math.cos(ang), math.sin(ang)])
    ax2 = np.array([-math.sin(ang), math.cos(ang)])
    if h > w:
        ax1, ax2, w, h = ax2, ax1, h, w
    e_len = orient_e_len(ax1[0] * a + ax1[1] * b)
    e_wid = np.cross(n, e_len)
    centre = cu * a + cv * b - d * n
    return BedRect(centre=centre, e_len=e_len, e_wid=e_wid, half_length=float(w) / 2, half_width=float(h) / 2)
