#!/usr/bin/env python3
"""Procedural synthetic stereo scenes for training ESMStereo demo weights.

A scene is a slanted, textured background plane plus a set of textured
foreground surfaces (polygons, ellipses, rings, rectangles / tilted planes),
each with its own planar (optionally bulged) disparity field defined in
left-image coordinates.  Both views are rendered from the same surface
description:

  * left view:   pixel (x, y) sees surface point (x, y) of every surface whose
                 shape contains it; the surface with the largest disparity
                 (nearest) wins (z-buffer).
  * right view:  pixel (xr, y) sees surface point (xl, y) with
                 xl - d(xl, y) = xr, solved per surface by fixed-point
                 iteration (|dd/dx| <= 0.5, so it contracts); same z-buffer.

Textures are looked up in surface coordinates, so a non-occluded left pixel x
and the right pixel x - d show the same texture point (left(x) ~ right(x - d)).
The ground truth is the left z-buffer disparity (float32, in 0..192 px).

Everything is procedural (noise, stripes, checkers, blobs, colour gradients,
random polygons, flat colours).  No image file is ever read.

Augmentation (as in the reference SceneFlow training loader, reimplemented):
brightness / gamma / contrast / saturation drawn independently for each view,
plus sensor noise and a slight blur (also independent per view), and, with
probability 0.5, a rectangle of the right image replaced by its mean colour
(asymmetric occlusion).

    sample(seed, H, W) -> (left uint8 HxWx3, right uint8 HxWx3, disp float32 HxW)

Deterministic from `seed` (numpy PCG64).  CLI:

    python3 tools/synth_stereo.py --preview OUT.png [--seed S] [--H 256 --W 512] [-n 3]
    python3 tools/synth_stereo.py --check   [--seed S] [-n 20]   # geometry self-check
    python3 tools/synth_stereo.py --bench   [-n 20]              # ms per sample
"""

import argparse
import time

import numpy as np

MAX_DISP = 192.0
TEX = 256          # side of the square texture tiles of foreground surfaces


# --------------------------------------------------------------------------
# textures: float32 [T, T, 3] in [0, 1]; sampled with wrap-around bilinear
# --------------------------------------------------------------------------

def _fft_noise(rng, h, w, beta, channels=1):
    """Smooth noise with a 1/f^beta amplitude spectrum, scaled to [0, 1]."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    amp = (f ** -beta).astype(np.float32)
    amp[0, 0] = 0.0
    out = np.empty((h, w, channels), np.float32)
    for c in range(channels):
        spec = np.fft.rfft2(rng.standard_normal((h, w)).astype(np.float32)) * amp
        n = np.fft.irfft2(spec, s=(h, w)).astype(np.float32)
        lo, hi = np.percentile(n, [1.0, 99.0])
        out[..., c] = np.clip((n - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    return out


def _palette(rng, k):
    cols = rng.uniform(0.0, 1.0, (k, 3)).astype(np.float32)
    # make sure the palette has some contrast
    if np.ptp(cols.mean(1)) < 0.25:
        cols[0] = cols[0] * 0.35
        cols[-1] = 0.65 + cols[-1] * 0.35
    return cols


def _colourise(rng, s, k=None):
    """Map a scalar field s in [0,1] (HxW) through a random piecewise-linear palette."""
    k = k or int(rng.integers(2, 5))
    cols = _palette(rng, k)
    t = np.clip(s, 0.0, 1.0) * (k - 1)
    i = np.minimum(t.astype(np.int32), k - 2)
    f = (t - i)[..., None]
    return cols[i] * (1.0 - f) + cols[i + 1] * f


def _grid(t):
    y, x = np.mgrid[0:t, 0:t].astype(np.float32)
    return x, y


def _soft(v, sharp):
    """Soft square wave from a sine value: sharp -> large gives hard edges."""
    return 0.5 + 0.5 * np.tanh(sharp * v)


def _tex_noise(rng, t):
    beta = rng.uniform(0.6, 2.0)
    if rng.random() < 0.5:
        return _colourise(rng, _fft_noise(rng, t, t, beta)[..., 0])
    return _fft_noise(rng, t, t, beta, 3)


def _tex_stripes(rng, t):
    x, y = _grid(t)
    th = rng.uniform(0, np.pi)
    period = rng.uniform(6.0, 40.0)
    u = (np.cos(th) * x + np.sin(th) * y)
    if rng.random() < 0.5:        # wobbly stripes
        u = u + rng.uniform(2, 12) * (_fft_noise(rng, t, t, 2.5)[..., 0] - 0.5)
    s = _soft(np.sin(2 * np.pi * u / period + rng.uniform(0, 6.3)), rng.uniform(1.0, 8.0))
    return _colourise(rng, s, 2)


def _tex_checkers(rng, t):
    x, y = _grid(t)
    th = rng.uniform(0, np.pi)
    u = np.cos(th) * x + np.sin(th) * y
    v = -np.sin(th) * x + np.cos(th) * y
    pu, pv = rng.uniform(8.0, 48.0, 2)
    s = _soft(np.sin(2 * np.pi * u / pu) * np.sin(2 * np.pi * v / pv), rng.uniform(2.0, 12.0))
    return _colourise(rng, s, 2)


def _tex_blobs(rng, t):
    n = _fft_noise(rng, t, t, rng.uniform(1.8, 3.0))[..., 0]
    k = int(rng.integers(2, 5))
    levels = np.sort(rng.uniform(0.2, 0.8, k - 1))
    idx = np.searchsorted(levels, n)
    cols = _palette(rng, k)
    out = cols[idx]
    return out * (0.85 + 0.3 * _fft_noise(rng, t, t, 1.2))


def _tex_gradient(rng, t):
    x, y = _grid(t)
    th = rng.uniform(0, 2 * np.pi)
    s = (np.cos(th) * x + np.sin(th) * y) / t
    s = (s - s.min()) / max(np.ptp(s), 1e-6)
    out = _colourise(rng, s, int(rng.integers(2, 4)))
    return out * (0.8 + 0.4 * _fft_noise(rng, t, t, rng.uniform(1.0, 2.0)))


def _tex_polygons(rng, t):
    x, y = _grid(t)
    out = _colourise(rng, _fft_noise(rng, t, t, 2.0)[..., 0])
    for _ in range(int(rng.integers(6, 20))):
        cx, cy = rng.uniform(0, t, 2)
        r = rng.uniform(6, 50)
        m = _shape_mask(rng, _random_shape(rng), x - cx, y - cy, r)
        out[m] = rng.uniform(0, 1, 3)
    return out


def _tex_flat(rng, t):
    c = rng.uniform(0, 1, 3).astype(np.float32)
    return c * (0.97 + 0.06 * _fft_noise(rng, t, t, 1.0))


_TEXTURES = [(_tex_noise, 0.28), (_tex_stripes, 0.12), (_tex_checkers, 0.1),
             (_tex_blobs, 0.15), (_tex_gradient, 0.1), (_tex_polygons, 0.2),
             (_tex_flat, 0.05)]


def random_texture(rng, t=TEX):
    fns, ps = zip(*_TEXTURES)
    fn = fns[rng.choice(len(fns), p=np.array(ps) / sum(ps))]
    tex = fn(rng, t).astype(np.float32)
    # a little fine grain everywhere (real surfaces are rarely perfectly flat)
    grain = rng.uniform(0.0, 0.06)
    tex = tex + grain * (rng.random((t, t, 1), dtype=np.float32) - 0.5)
    return np.clip(tex, 0.0, 1.0)


def sample_texture(tex, u, v):
    """Bilinear lookup with wrap-around; u, v float arrays of equal shape."""
    th, tw = tex.shape[:2]
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu = (u - u0)[..., None].astype(np.float32)
    fv = (v - v0)[..., None].astype(np.float32)
    x0 = u0.astype(np.int64) % tw
    y0 = v0.astype(np.int64) % th
    x1 = (x0 + 1) % tw
    y1 = (y0 + 1) % th
    top = tex[y0, x0] * (1 - fu) + tex[y0, x1] * fu
    bot = tex[y1, x0] * (1 - fu) + tex[y1, x1] * fu
    return top * (1 - fv) + bot * fv


# --------------------------------------------------------------------------
# shapes (in a local frame: p, q relative to the centre, r = size in px)
# --------------------------------------------------------------------------

def _random_shape(rng):
    kind = rng.choice(['ellipse', 'rect', 'star', 'convex', 'ring'],
                      p=[0.25, 0.22, 0.23, 0.2, 0.1])
    sh = {'kind': kind, 'theta': rng.uniform(0, np.pi),
          'aspect': float(np.exp(rng.uniform(-1.0, 1.0)))}
    if kind == 'rect' and rng.random() < 0.25:                  # thin bar
        sh['aspect'] = float(rng.uniform(4.0, 12.0))
    if kind in ('star', 'convex'):
        n = int(rng.integers(3, 12))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(0.35, 1.0, n) if kind == 'star' else np.ones(n)
        sh['poly'] = np.stack([np.cos(ang) * rad, np.sin(ang) * rad], 1)
    if kind == 'ring':
        sh['inner'] = rng.uniform(0.3, 0.7)
    return sh


def _shape_mask(rng, sh, dx, dy, r):
    c, s = np.cos(sh['theta']), np.sin(sh['theta'])
    a = np.sqrt(sh['aspect'])
    p = (c * dx + s * dy) / (r * a)
    q = (-s * dx + c * dy) * a / r
    k = sh['kind']
    if k == 'ellipse':
        return p * p + q * q <= 1.0
    if k == 'ring':
        rr = p * p + q * q
        return (rr <= 1.0) & (rr >= sh['inner'] ** 2)
    if k == 'rect':
        return (np.abs(p) <= 1.0) & (np.abs(q) <= 1.0)
    poly = sh['poly']
    inside = np.zeros(p.shape, bool)
    xj, yj = poly[-1]
    for xi, yi in poly:
        if yi != yj:
            cross = ((yi > q) != (yj > q)) & (p < (xj - xi) * (q - yi) / (yj - yi) + xi)
            inside ^= cross
        xj, yj = xi, yi
    return inside


# --------------------------------------------------------------------------
# surfaces
# --------------------------------------------------------------------------

class Surface:
    """Disparity field d(x, y) = clip(d0 + gx*(x-cx) + gy*(y-cy) + bulge, lo, hi)."""

    def __init__(self, cx, cy, d0, gx, gy, bulge, r, shape, tex, tex_map, shade,
                 lo=0.25, hi=MAX_DISP - 0.5):
        self.cx, self.cy, self.d0, self.gx, self.gy = cx, cy, d0, gx, gy
        self.bulge, self.r, self.shape, self.tex = bulge, r, shape, tex
        self.tex_map, self.shade, self.lo, self.hi = tex_map, shade, lo, hi

    def disp(self, x, y):
        dx = x - self.cx
        dy = y - self.cy
        d = self.d0 + self.gx * dx + self.gy * dy
        if self.bulge:
            rr = (dx * dx + dy * dy) / (self.r * self.r)
            d = d + self.bulge * np.maximum(1.0 - rr, 0.0)
        return np.clip(d, self.lo, self.hi)

    def mask(self, x, y):
        if self.shape is None:
            return np.ones(np.broadcast(x, y).shape, bool)
        return _shape_mask(None, self.shape, x - self.cx, y - self.cy, self.r)

    def colour(self, x, y):
        a, b, c, d, ou, ov = self.tex_map
        dx = x - self.cx
        dy = y - self.cy
        col = sample_texture(self.tex, a * dx + b * dy + ou, c * dx + d * dy + ov)
        sx, sy, s0 = self.shade            # view-independent shading gradient
        g = s0 + sx * dx / self.r + sy * dy / self.r
        return col * np.clip(g, 0.3, 1.6)[..., None]


def _tex_map(rng, kmin, kmax):
    th = rng.uniform(0, 2 * np.pi)
    k = np.exp(rng.uniform(np.log(kmin), np.log(kmax)))       # texels per pixel
    an = np.exp(rng.uniform(-0.3, 0.3))                        # anisotropy
    c, s = np.cos(th), np.sin(th)
    return (k * an * c, k * an * s, -k / an * s, k / an * c,
            rng.uniform(0, TEX), rng.uniform(0, TEX))


def make_scene(rng, H, W):
    """Background plane + foreground surfaces, all in left-image coordinates."""
    surfaces = []
    # ---- background: a large slanted plane, far away
    d0 = MAX_DISP * rng.uniform(0.0, 0.22) ** 1.3 * 2.0 + 0.5
    gx = rng.uniform(-0.08, 0.08)
    gy = rng.uniform(-0.05, 0.12) if rng.random() < 0.7 else rng.uniform(-0.2, 0.3)
    bg_tex = random_texture(rng, 2 * TEX)
    surfaces.append(Surface(W / 2, H / 2, d0, gx, gy, 0.0, max(H, W), None, bg_tex,
                            _tex_map(rng, 0.4, 1.2),
                            (rng.uniform(-.2, .2), rng.uniform(-.2, .2), rng.uniform(0.8, 1.1))))
    bg = surfaces[0]
    # ---- a pool of textures shared by the foreground surfaces
    pool = [random_texture(rng) for _ in range(int(rng.integers(4, 8)))]
    n_obj = int(rng.integers(6, 22))
    scale = np.sqrt(H * W / (256.0 * 512.0))
    for _ in range(n_obj):
        r = float(np.exp(rng.uniform(np.log(10.0), np.log(110.0)))) * scale
        cx = rng.uniform(-0.1 * W, 1.15 * W)   # disparity shifts things left in R
        cy = rng.uniform(-0.1 * H, 1.1 * H)
        d_bg = float(bg.disp(np.float32(cx), np.float32(cy)))
        lo = min(d_bg + 1.0, MAX_DISP - 4.0)
        d = lo + (MAX_DISP - 2.0 - lo) * rng.random() ** 1.7
        gx = rng.uniform(-0.25, 0.25) if rng.random() < 0.6 else 0.0
        gy = rng.uniform(-0.25, 0.25) if rng.random() < 0.6 else 0.0
        bulge = 0.0
        if rng.random() < 0.2:       # a curved (dome / bowl) surface
            bulge = float(rng.uniform(-0.2, 0.2) * r)
        shape = _random_shape(rng)
        tex = pool[int(rng.integers(len(pool)))]
        kmax = min(1.6, 0.9 * TEX / (2.0 * r * np.sqrt(shape['aspect'] if shape['aspect'] > 1 else 1 / shape['aspect'])))
        kmax = max(kmax, 0.3)
        surfaces.append(Surface(cx, cy, d, gx, gy, bulge, r, shape, tex,
                                _tex_map(rng, min(0.3, kmax), kmax),
                                (rng.uniform(-.3, .3), rng.uniform(-.3, .3), rng.uniform(0.6, 1.2))))
    return surfaces


def _bbox(s, H, W):
    if s.shape is None:
        return 0, H, 0, W
    ext = s.r * max(np.sqrt(s.shape['aspect']), 1.0 / np.sqrt(s.shape['aspect'])) + 2
    y0, y1 = int(max(0, np.floor(s.cy - ext))), int(min(H, np.ceil(s.cy + ext) + 1))
    x0, x1 = int(np.floor(s.cx - ext)), int(np.ceil(s.cx + ext) + 1)
    return y0, y1, x0, x1


def render(surfaces, H, W):
    """Z-buffer render of both views; returns float images [0,1] and left disparity."""
    views = []
    for view in (0, 1):
        img = np.zeros((H, W, 3), np.float32)
        zb = np.full((H, W), -1.0, np.float32)
        for s in surfaces:
            y0, y1, bx0, bx1 = _bbox(s, H, W)
            if y1 <= y0:
                continue
            if view == 0:
                x0, x1 = max(0, bx0), min(W, bx1)
            else:
                # right-view columns this surface can reach: xr = xl - d(xl)
                yy, xx = np.mgrid[y0:y1:4, bx0:bx1:4].astype(np.float32)
                dd = s.disp(xx, yy)
                dmin, dmax = float(dd.min()), float(dd.max())
                if s.bulge:
                    dmax += abs(s.bulge)
                    dmin -= abs(s.bulge)
                x0 = max(0, int(np.floor(bx0 - dmax)) - 2)
                x1 = min(W, int(np.ceil(bx1 - dmin)) + 2)
            if x1 <= x0:
                continue
            ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
            if view == 0:
                xl = xs
                d = s.disp(xl, ys)
            else:
                xl = xs + s.disp(xs, ys)
                for _ in range(12):            # contraction: |dd/dx| <= 0.5
                    xl = xs + s.disp(xl, ys)
                d = s.disp(xl, ys)
            m = s.mask(xl, ys) & (d > zb[y0:y1, x0:x1])
            if not m.any():
                continue
            zsub = zb[y0:y1, x0:x1]
            zsub[m] = d[m]
            isub = img[y0:y1, x0:x1]
            isub[m] = s.colour(xl[m], ys[m])
        views.append((img, zb))
    return views[0][0], views[1][0], views[0][1]


# --------------------------------------------------------------------------
# photometric augmentation (per view, independent draws)
# --------------------------------------------------------------------------

_GREY = np.array([0.299, 0.587, 0.114], np.float32)


def _blur(img, sigma):
    r = 2
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2).astype(np.float32)
    k /= k.sum()
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode='edge')
    h = sum(k[i] * p[:, i:i + img.shape[1]] for i in range(2 * r + 1))
    return sum(k[i] * h[i:i + img.shape[0]] for i in range(2 * r + 1))


def photometric(rng, img):
    """img float [0,1] -> float [0,1]; the reference's four jitters plus noise/blur."""
    brightness = rng.uniform(0.5, 2.0)
    gamma = rng.uniform(0.8, 1.2)
    contrast = rng.uniform(0.8, 1.2)
    saturation = rng.uniform(0.0, 1.4)
    img = np.clip(img * brightness, 0.0, 1.0)
    img = img ** gamma
    mean_grey = float((img @ _GREY).mean())
    img = np.clip(contrast * img + (1.0 - contrast) * mean_grey, 0.0, 1.0)
    grey = (img @ _GREY)[..., None]
    img = np.clip(saturation * img + (1.0 - saturation) * grey, 0.0, 1.0)
    if rng.random() < 0.5:
        img = _blur(img, rng.uniform(0.3, 1.0))
    sigma = rng.uniform(0.0, 4.0) / 255.0
    img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img, 0.0, 1.0)


def occlusion_patch(rng, right, H, W):
    """With p=0.5, fill a rectangle of the right view with its mean colour.
    Sizes follow the reference at 256x512 (half-height 35..100, half-width
    25..75), scaled with the crop size."""
    if rng.random() >= 0.5:
        return right
    hh = int(rng.uniform(35, 100) * H / 256.0)
    hw = int(rng.uniform(25, 75) * W / 512.0)
    hh = max(1, min(hh, (H - 1) // 2))
    hw = max(1, min(hw, (W - 1) // 2))
    cy = int(rng.uniform(hh, H - hh))
    cx = int(rng.uniform(hw, W - hw))
    right = right.copy()
    right[cy - hh:cy + hh, cx - hw:cx + hw] = right.reshape(-1, 3).mean(0)
    return right


def _to_u8(img):
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


ALIGN_CELL = 16    # ESMStereo-S builds its cost volume at 1/16 resolution


def align_surfaces(surfaces, seed, p):
    """Curriculum helper: with probability p per surface, make it fronto-parallel
    with a disparity that is a multiple of ALIGN_CELL px.  At 1/16 resolution
    such a surface shifts by a whole number of feature cells, so even randomly
    initialised features match; sub-cell shifts only match once the features
    have learned some shift invariance.  Uses its own random stream, so the
    scene (shapes, textures, augmentation) is the same for every p."""
    if p <= 0:
        return surfaces
    rng = np.random.default_rng([int(seed), 0xA11])
    top = ALIGN_CELL * int((MAX_DISP - 1) // ALIGN_CELL)
    for s in surfaces:
        if rng.random() < p:
            s.gx = s.gy = 0.0
            s.bulge = 0.0
            s.d0 = float(min(top, ALIGN_CELL * round(s.d0 / ALIGN_CELL)))
    return surfaces


def sample_clean(seed, H, W, align=0.0):
    """Un-augmented views (float [0,1]) and left disparity; for checks."""
    rng = np.random.default_rng([int(seed), 0x5EED])
    surfaces = align_surfaces(make_scene(rng, H, W), seed, align)
    left, right, disp = render(surfaces, H, W)
    return left, right, disp, rng


def sample(seed, H=256, W=512, augment=True, occlude=True, align=0.0):
    """One scene -> (left uint8 HxWx3, right uint8 HxWx3, disp float32 HxW).
    augment: photometric jitter per view; occlude: the right-view patch;
    align: probability that a surface gets a whole-cell disparity (curriculum)."""
    left, right, disp, rng = sample_clean(seed, H, W, align)
    if augment:
        left = photometric(rng, left)
        right = photometric(rng, right)
        if occlude:
            right = occlusion_patch(rng, right, H, W)
    return _to_u8(left), _to_u8(right), disp.astype(np.float32)


# --------------------------------------------------------------------------
# checks / preview
# --------------------------------------------------------------------------

def warp_right_to_left(right, disp):
    """left_hat(x) = right(x - d(x)) with linear interpolation; valid mask."""
    H, W = disp.shape
    xs = np.arange(W, dtype=np.float32)[None, :] - disp
    valid = (xs >= 0) & (xs <= W - 1)
    x0 = np.clip(np.floor(xs).astype(np.int64), 0, W - 2)
    f = np.clip(xs - x0, 0.0, 1.0)[..., None]
    rows = np.arange(H)[:, None]
    out = right[rows, x0] * (1 - f) + right[rows, x0 + 1] * f
    return out, valid


def occlusion_mask(disp_left, disp_right_zb):
    """True where the left pixel is visible in the right view (same surface)."""
    H, W = disp_left.shape
    xs = np.round(np.arange(W)[None, :] - disp_left).astype(np.int64)
    ok = (xs >= 0) & (xs < W)
    rows = np.broadcast_to(np.arange(H)[:, None], (H, W))
    dr = np.where(ok, disp_right_zb[rows, np.clip(xs, 0, W - 1)], -1)
    return ok & (np.abs(dr - disp_left) < 0.5)


def check(seeds, H, W, align=0.0):
    """Warp the clean right view onto the left with the ground truth; report the
    photometric error on pixels visible in both views (should be small; the
    residual comes from resampling textures at non-integer positions)."""
    errs, fracs = [], []
    for sd in seeds:
        rng = np.random.default_rng([int(sd), 0x5EED])
        surfaces = align_surfaces(make_scene(rng, H, W), sd, align)
        # right z-buffer: render again to get the right depth map
        left, right, disp = render(surfaces, H, W)
        zr = _right_zbuffer(surfaces, H, W)
        vis = occlusion_mask(disp, zr)
        # avoid depth edges (a 1 px margin where a neighbour is another surface)
        edge = np.zeros_like(vis)
        edge[:, 1:] |= np.abs(np.diff(disp, axis=1)) > 1.0
        edge[:, :-1] |= np.abs(np.diff(disp, axis=1)) > 1.0
        edge[1:] |= np.abs(np.diff(disp, axis=0)) > 1.0
        edge[:-1] |= np.abs(np.diff(disp, axis=0)) > 1.0
        warped, valid = warp_right_to_left(right, disp)
        m = vis & valid & ~edge
        e = np.abs(warped - left).mean(-1)[m] * 255.0
        # a wrong disparity (off by 3 px) should be far worse
        wrong, _ = warp_right_to_left(right, disp + 3.0)
        e_wrong = np.abs(wrong - left).mean(-1)[m] * 255.0
        errs.append((np.median(e), np.percentile(e, 95), np.median(e_wrong)))
        fracs.append(m.mean())
        assert disp.min() >= 0.0 and disp.max() < MAX_DISP, (disp.min(), disp.max())
    errs = np.array(errs)
    print(f"{len(seeds)} scenes {H}x{W}: checked fraction {np.mean(fracs):.3f}; "
          f"|left - warp(right, gt)| median {errs[:, 0].mean():.2f}  p95 {errs[:, 1].mean():.2f} "
          f"(grey levels); with gt+3px: median {errs[:, 2].mean():.2f}")
    return errs


def _right_zbuffer(surfaces, H, W):
    zb = np.full((H, W), -1.0, np.float32)
    for s in surfaces:
        y0, y1, bx0, bx1 = _bbox(s, H, W)
        if y1 <= y0:
            continue
        ys, xs = np.mgrid[y0:y1, 0:W].astype(np.float32)
        xl = xs + s.disp(xs, ys)
        for _ in range(12):
            xl = xs + s.disp(xl, ys)
        d = s.disp(xl, ys)
        m = s.mask(xl, ys) & (d > zb[y0:y1])
        zb[y0:y1][m] = d[m]
    return zb


def colour_disp(d):
    t = np.clip(d / MAX_DISP, 0, 1)
    # simple blue -> green -> yellow -> red ramp
    cols = np.array([[0, 0, 0.5], [0, 0.6, 1], [0.2, 1, 0.2], [1, 1, 0], [1, 0.3, 0], [0.6, 0, 0]], np.float32)
    k = len(cols) - 1
    i = np.minimum((t * k).astype(int), k - 1)
    f = (t * k - i)[..., None]
    return _to_u8(cols[i] * (1 - f) + cols[i + 1] * f)


def preview(path, seed, H, W, n, align=0.0):
    from PIL import Image
    rows = []
    for k in range(n):
        l, r, d = sample(seed + k, H, W, align=align)
        lc, rc, _, rng = sample_clean(seed + k, H, W, align)
        warped, valid = warp_right_to_left(rc, d)
        zr = _right_zbuffer(align_surfaces(make_scene(np.random.default_rng([int(seed + k), 0x5EED]), H, W),
                                           seed + k, align), H, W)
        vis = occlusion_mask(d, zr) & valid
        diff = _to_u8(np.clip(np.abs(warped - lc) * 4, 0, 1)) * vis[..., None]
        diff[~vis] = (90, 0, 90)
        rows.append(np.concatenate([np.concatenate([l, r], 1),
                                    np.concatenate([colour_disp(d), diff], 1)], 0))
    Image.fromarray(np.concatenate(rows, 0)).save(path)
    print("wrote", path, "(per scene: left | right on top, gt disparity | 4x|left - warp(right)| below; "
          "purple: left pixels not visible in the right view)")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--preview', metavar='OUT.png')
    ap.add_argument('--check', action='store_true')
    ap.add_argument('--bench', action='store_true')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--H', type=int, default=256)
    ap.add_argument('--W', type=int, default=512)
    ap.add_argument('-n', type=int, default=3)
    ap.add_argument('--align', type=float, default=0.0,
                    help='probability of whole-cell (16 px) fronto-parallel surfaces')
    a = ap.parse_args()
    if a.preview:
        preview(a.preview, a.seed, a.H, a.W, a.n, a.align)
    if a.check:
        check(range(a.seed, a.seed + a.n), a.H, a.W, a.align)
    if a.bench:
        t = time.time()
        for k in range(a.n):
            sample(a.seed + k, a.H, a.W)
        print(f"{(time.time() - t) / a.n * 1000:.1f} ms per {a.H}x{a.W} sample")


if __name__ == '__main__':
    main()
