"""The simulated bedroom (room, bed, pillow, blanket) and the depth renderer that ray-casts it.

World frame: metres, z up, floor z = 0, bed centred at x = y = 0, long axis along y, head at +y against
the head wall. Static geometry is rendered once per camera pose and cached; per frame only the moving
primitives (people, pet) and the blanket are cast, each inside the pixel window of its bounding sphere.
"""

import dataclasses

import cv2
import numpy as np

from . import raycast
from .body import Prim

# Labels in the label image.
L_ROOM, L_MATTRESS, L_PILLOW, L_PATIENT, L_BLANKET, L_BLANKET_BODY, L_CAREGIVER, L_PET, L_FURNITURE = range(9)
BODY_LABELS = (L_PATIENT, L_BLANKET_BODY)


@dataclasses.dataclass(frozen=True)
class Bedroom:
    """Room and bed dimensions (m)."""

    room_lo: tuple = (-2.0, -2.8, 0.0)
    room_hi: tuple = (2.0, 1.1, 2.6)
    bed_width: float = 0.92
    bed_length: float = 2.0
    mattress_top: float = 0.5
    mattress_thickness: float = 0.2
    blanket_top_y: float = 0.42        # head-end edge of the blanket (just below the shoulders)
    blanket_thickness: float = 0.025

    @property
    def bed_lo(self):
        return np.array([-self.bed_width / 2, -self.bed_length / 2])

    @property
    def bed_hi(self):
        return np.array([self.bed_width / 2, self.bed_length / 2])

    def static_boxes(self):
        """(lo, hi, label) axis-aligned boxes: mattress, bed base, headboard, a bedside table."""
        w, L, top = self.bed_width / 2, self.bed_length / 2, self.mattress_top
        mb = top - self.mattress_thickness
        return [
            ((-w, -L, mb), (w, L, top), L_MATTRESS),
            ((-w - 0.03, -L - 0.04, 0.08), (w + 0.03, L + 0.02, mb), L_FURNITURE),
            ((-w - 0.04, L, 0.0), (w + 0.04, L + 0.06, top + 0.45), L_FURNITURE),
            ((w + 0.15, L - 0.45, 0.0), (w + 0.6, L - 0.02, top + 0.05), L_FURNITURE),
        ]

    def pillow(self):
        from .body import ellipsoid
        return ellipsoid((0.0, self.bed_length / 2 - 0.24, self.mattress_top + 0.015), np.eye(3),
                         (0.30, 0.16, 0.065), L_PILLOW, "pillow")

    def in_bed(self, x, y):
        lo, hi = self.bed_lo, self.bed_hi
        return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])


@dataclasses.dataclass
class BlanketField:
    """Blanket height field z(x, y) on a square grid; `covers` marks cells with the body beneath."""

    z: np.ndarray
    covers: np.ndarray
    x0: float
    y0: float
    cell: float
    zlo: float


class Blanket:
    """Blanket over the bed: smoothed max(mattress, body top) + thickness; its overhang hangs as thin
    static boxes along the sides and the foot (so the marched height field stays a thin slab: fast)."""

    def __init__(self, room, cell=0.02, rng=None):
        rng = np.random.default_rng(rng)
        self.room = room
        self.cell = cell
        self.x0 = -room.bed_width / 2
        self.y0 = -room.bed_length / 2
        nx = int(round(room.bed_width / cell)) + 1
        ny = int(round((room.blanket_top_y - self.y0) / cell)) + 1
        self.xs = self.x0 + cell * np.arange(nx)
        self.ys = self.y0 + cell * np.arange(ny)
        gx, gy = np.meshgrid(self.xs, self.ys)
        # Folds: a fixed low-pass random relief (±~8 mm), so an empty blanket is not a perfect plane.
        folds = cv2.GaussianBlur(rng.standard_normal((ny, nx)), (0, 0), 3.0)
        self.folds = 0.006 * np.clip(folds / (folds.std() + 1e-9), -2.0, 2.0)
        self.origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 5.0)], axis=1)
        self.down = np.tile(np.array([0.0, 0.0, -1.0]), (gx.size, 1))

    def drape_boxes(self):
        """(lo, hi, label) boxes of the blanket hanging over the two sides and the foot of the mattress."""
        r = self.room
        w, L, top, th = r.bed_width / 2, r.bed_length / 2, r.mattress_top, r.blanket_thickness
        g, zb, zt, yt = 0.02, top - 0.28, top + th * 0.6, r.blanket_top_y
        return [((w, -L - g, zb), (w + g, yt, zt), L_BLANKET), ((-w - g, -L - g, zb), (-w, yt, zt), L_BLANKET),
                ((-w - g, -L - g, zb), (w + g, -L, zt), L_BLANKET)]

    def field(self, prims):
        """Blanket height field over the patient primitives `prims` (list of Prim)."""
        room = self.room
        top = room.mattress_top
        ny, nx = len(self.ys), len(self.xs)
        body = np.full(ny * nx, -np.inf)
        for p in prims:
            # Only cells under the primitive's bounding sphere are cast.
            cx, cy, r = p.bcenter[0], p.bcenter[1], p.bradius
            i0, i1 = np.searchsorted(self.xs, [cx - r, cx + r])
            j0, j1 = np.searchsorted(self.ys, [cy - r, cy + r])
            if i0 >= i1 or j0 >= j1:
                continue
            idx = (np.arange(j0, j1)[:, None] * nx + np.arange(i0, i1)[None, :]).ravel()
            t = _cast(p, self.origins[idx], self.down[idx])
            body[idx] = np.maximum(body[idx], 5.0 - t)
        body = body.reshape(ny, nx)
        # The blanket lies on the lap when the person sits up: it cannot tent higher than this.
        body = np.minimum(body, top + 0.30)
        covers = body > top + 0.01
        base = np.maximum(body, top).astype(np.float32)
        # Max filter first so smoothing does not let limbs poke through, then a ~4 cm drape.
        base = cv2.dilate(base, np.ones((3, 3), np.uint8))
        sm = cv2.GaussianBlur(base, (0, 0), 2.0, borderType=cv2.BORDER_REPLICATE).astype(float)
        z = np.maximum(sm, top) + room.blanket_thickness + self.folds
        return BlanketField(z, covers, self.x0, self.y0, self.cell, float(z.min()) - 1e-3)


def _cast(p, o, d):
    if p.kind == "ellipsoid":
        return raycast.ray_ellipsoid(o, d, p.a, p.b, p.c)
    return raycast.ray_capsule(o, d, p.a, p.b, p.c)


class Renderer:
    """Depth (z along the optical axis, m) and label images of the bedroom seen by one `Camera`."""

    def __init__(self, room, camera, extra_boxes=()):
        self.room = room
        self.extra_boxes = list(extra_boxes)
        self.set_camera(camera)

    def set_camera(self, camera):
        """(Re)compute rays and the static background for `camera` (e.g. after a camera bump)."""
        self.camera = camera
        dirs, cos = camera.rays()
        self.dirs = dirs
        self.cos = cos
        h, w = cos.shape
        d = dirs.reshape(-1, 3)
        o = camera.position
        t, face = raycast.ray_room(o, d, np.array(self.room.room_lo), np.array(self.room.room_hi))
        lab = np.full(t.shape, L_ROOM, np.uint8)
        for lo, hi, label in self.room.static_boxes() + self.extra_boxes:
            tb = raycast.ray_aabb(o, d, np.array(lo), np.array(hi))
            closer = tb < t
            t = np.where(closer, tb, t)
            lab[closer] = label
        pil = self.room.pillow()
        tp = _cast(pil, o, d)
        closer = tp < t
        t = np.where(closer, tp, t)
        lab[closer] = L_PILLOW
        self.static_t = t.reshape(h, w)
        self.static_label = lab.reshape(h, w)

    def render(self, prims, blanket=None):
        """Cast moving primitives and an optional `BlanketField` over the cached background.

        Returns
        -------
        depth : ndarray (H, W) float32, metres along the optical axis (no invalid pixels: it is a room).
        label : ndarray (H, W) uint8, one of the L_* labels.
        """
        t = self.static_t.copy()
        lab = self.static_label.copy()
        o = self.camera.position
        for p in prims:
            box = self.camera.pixel_bbox(p.bcenter, p.bradius)
            if box is None:
                continue
            v0, v1, u0, u1 = box
            sub = self.dirs[v0:v1, u0:u1].reshape(-1, 3)
            tp = _cast(p, o, sub).reshape(v1 - v0, u1 - u0)
            tt = t[v0:v1, u0:u1]
            closer = tp < tt
            tt[closer] = tp[closer]
            lab[v0:v1, u0:u1][closer] = p.label
        if blanket is not None:
            self._blanket(blanket, t, lab)
        return (t * self.cos).astype(np.float32), lab

    def _blanket(self, bf, t, lab):
        ny, nx = bf.z.shape
        xs = (bf.x0, bf.x0 + (nx - 1) * bf.cell)
        ys = (bf.y0, bf.y0 + (ny - 1) * bf.cell)
        zs = (bf.zlo, float(bf.z.max()))
        corners = np.array([[x, y, z] for x in xs for y in ys for z in zs])
        pc = self.camera.to_camera(corners)
        k = self.camera.intrinsics
        if np.all(pc[:, 2] > 0.05):
            u = k.fx * pc[:, 0] / pc[:, 2] + k.cx
            v = k.fy * pc[:, 1] / pc[:, 2] + k.cy
            u0, u1 = max(int(u.min()) - 1, 0), min(int(np.ceil(u.max())) + 2, k.width)
            v0, v1 = max(int(v.min()) - 1, 0), min(int(np.ceil(v.max())) + 2, k.height)
            if u0 >= u1 or v0 >= v1:
                return
        else:
            v0, v1, u0, u1 = 0, k.height, 0, k.width
        sub = self.dirs[v0:v1, u0:u1].reshape(-1, 3)
        tb = raycast.ray_heightfield(self.camera.position, sub, bf.z, bf.x0, bf.y0, bf.cell, bf.zlo)
        tb = tb.reshape(v1 - v0, u1 - u0)
        tt = t[v0:v1, u0:u1]
        closer = tb < tt
        tt[closer] = tb[closer]
        # Blanket pixels with the body underneath count as body (that is what a detector sees).
        p = self.camera.position + self.dirs[v0:v1, u0:u1] * np.where(closer, tb, 0.0)[..., None]
        ix = np.clip(np.round((p[..., 0] - bf.x0) / bf.cell).astype(int), 0, nx - 1)
        iy = np.clip(np.round((p[..., 1] - bf.y0) / bf.cell).astype(int), 0, ny - 1)
        cov = bf.covers[iy, ix]
        sl = lab[v0:v1, u0:u1]
        sl[closer] = np.where(cov[closer], L_BLANKET_BODY, L_BLANKET)

    def heights(self, depth):
        """World points' height above the mattress top (H, W) m, and whether they lie over the bed."""
        p = self.camera.position + self.dirs * (depth / self.cos)[..., None]
        return p[..., 2] - self.room.mattress_top, self.room.in_bed(p[..., 0], p[..., 1])


def body_height_p95(renderer, depth, label):
    """95th-percentile height above the mattress of visible body pixels over the bed, None if none."""
    h, over = renderer.heights(depth)
    m = np.isin(label, BODY_LABELS) & over
    if not m.any():
        return None
    return float(np.percentile(h[m], 95))


__all__ = ["Bedroom", "Blanket", "BlanketField", "Renderer", "Prim", "body_height_p95"]
