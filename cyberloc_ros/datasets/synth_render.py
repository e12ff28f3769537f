"""Appearance of the synthetic street per session (textures, light) and image formation (mono8).

Textures are procedural (numpy + OpenCV drawing, seeded): facades with windows, shop fronts,
signs and posters; asphalt with markings, curbs and pavers; parked cars; a sky panorama. Per
session they change the way seasons do: lighting (day sun and shadows, overcast, dusk, night
with lit windows, street lamps and headlights), snow, re-textured shop fronts and one long
construction stretch per reference session (scaffolding, hoarding, a truck ahead; in a sunlit
session also the sun glare of :func:`glare`, which burns out the view down the street). Light
that does not move with the vehicle is baked into the session's textures; an image is the
traced surface's texture value, times the headlights, through a camera response (gain,
gamma, vignetting, noise).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.datasets import synth_scene as sc
from cyberloc_ros.datasets.synth_scene import Scene, SessionPlan, rng_stream

__all__ = ["LIGHTING", "Lighting", "SessionLook", "Texture", "build_look", "glare", "render_image"]

TEXEL_M = 0.03
CAR_TEXEL_M = 0.02
FACADE_TEX_HEIGHT_M = 20.0
_R_LOOK, _R_BUILDING, _R_GROUND, _R_CARTEX, _R_SKY, _R_NOISE = 101, 102, 103, 104, 105, 106


@dataclass(frozen=True, kw_only=True)
class Lighting:
    """Light and camera response of one condition (radiance in 0..255 units of albedo)."""

    ambient: float
    sun: float = 0.0
    sky_horizon: float = 200.0
    sky_zenith: float = 170.0
    clouds: float = 0.0
    lit_windows: float = 0.0
    lamps: float = 0.0
    headlights: float = 0.0
    gain: float = 1.0
    gamma: float = 1.0
    read_noise: float = 1.0
    shot_noise: float = 0.05
    exposure_ms: float = 1.0
    emission: float = 1.0
    snow: bool = False
    flakes: int = 0


LIGHTING: dict[str, Lighting] = {
    "day": Lighting(ambient=0.55, sun=0.62, sky_horizon=205, sky_zenith=168, clouds=30, gain=1.2,
                    read_noise=1.0, shot_noise=0.06, exposure_ms=0.35),
    "overcast": Lighting(ambient=0.92, sky_horizon=232, sky_zenith=220, clouds=10, gain=1.0,
                         read_noise=1.2, shot_noise=0.08, exposure_ms=1.6),
    "dusk": Lighting(ambient=0.28, sky_horizon=165, sky_zenith=80, clouds=14, lit_windows=0.2, lamps=0.3,
                     headlights=1.2, gain=1.6, gamma=1.15, read_noise=2.5, shot_noise=0.18, exposure_ms=7.5,
                     emission=0.7),
    "night": Lighting(ambient=0.035, sky_horizon=12, sky_zenith=3, clouds=3, lit_windows=0.3, lamps=0.5,
                      headlights=1.8, gain=1.35, gamma=1.25, read_noise=3.0, shot_noise=0.3, exposure_ms=19.0,
                      emission=0.5),
    "snow": Lighting(ambient=0.9, sky_horizon=226, sky_zenith=212, clouds=8, gain=0.95, read_noise=1.3,
                     shot_noise=0.08, exposure_ms=0.9, snow=True, flakes=160),
}


def _noise(shape: tuple[int, int], cell_px: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth N(0, ~1) noise with features of about `cell_px` pixels."""
    h, w = shape
    gh, gw = max(2, int(h / cell_px) + 2), max(2, int(w / cell_px) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)


class Texture:
    """A mip-mapped single-channel texture addressed in metres, sampled bilinearly per pixel."""

    def __init__(self, image: np.ndarray, texel_m: float, levels: int = 6) -> None:
        img = np.ascontiguousarray(np.clip(image, 0, 255).astype(np.uint8))
        pyr = [img]
        while len(pyr) < levels and min(pyr[-1].shape) >= 4:
            pyr.append(cv2.pyrDown(pyr[-1]))
        self.texel_m = float(texel_m)
        self.levels = len(pyr)
        self.heights = np.array([p.shape[0] for p in pyr], np.int64)
        self.widths = np.array([p.shape[1] for p in pyr], np.int64)
        self.offsets = np.concatenate([[0], np.cumsum(self.heights * self.widths)[:-1]]).astype(np.int64)
        self.flat = np.concatenate([p.ravel() for p in pyr])

    def sample(self, x_m: np.ndarray, y_m: np.ndarray, footprint_m: np.ndarray | float) -> np.ndarray:
        """Values at (x, y) metres (x along columns, y along rows) filtered for a pixel footprint."""
        fp = np.maximum(np.asarray(footprint_m, np.float32) / self.texel_m, 1.0)
        lv = np.clip(np.floor(np.log2(fp)).astype(np.int64), 0, self.levels - 1)
        scale = np.ldexp(np.float32(1.0), -lv).astype(np.float32)
        xf = np.asarray(x_m, np.float32) / np.float32(self.texel_m) * scale - 0.5
        yf = np.asarray(y_m, np.float32) / np.float32(self.texel_m) * scale - 0.5
        w, h, off = self.widths[lv], self.heights[lv], self.offsets[lv]
        x0 = np.floor(xf)
        y0 = np.floor(yf)
        ax = (xf - x0).astype(np.float32)
        ay = (yf - y0).astype(np.float32)
        x0 = np.clip(x0.astype(np.int64), 0, w - 2)
        y0 = np.clip(y0.astype(np.int64), 0, h - 2)
        i00 = off + y0 * w + x0
        f = self.flat
        top = f[i00] * (1 - ax) + f[i00 + 1] * ax
        bot = f[i00 + w] * (1 - ax) + f[i00 + w + 1] * ax
        return (top * (1 - ay) + bot * ay).astype(np.float32)


# ----------------------------------------------------------------------------- facades

_SHOP_WORDS = ("BAECKEREI", "APOTHEKE", "CAFE", "FRISEUR", "KIOSK", "PIZZERIA", "SPARKASSE", "OPTIK",
               "BLUMEN", "METZGEREI", "BUCHHANDLUNG", "DROGERIE", "TABAK", "SUSHI BAR", "DOENER",
               "REISEBUERO", "HANDY SHOP", "WEINHANDEL", "BIO MARKT", "SPORT", "SCHUHE", "MODE",
               "ELEKTRO", "FOTO", "BISTRO", "GALERIE", "PRAXIS", "IMMOBILIEN", "WAESCHEREI", "EIS")
_POSTER_WORDS = ("KONZERT", "SALE", "OPEN AIR", "KINO", "THEATER", "FLOHMARKT", "-50%", "NEU", "JAZZ",
                 "WAHL", "ZIRKUS", "TICKETS", "FESTIVAL", "LIVE", "MUSEUM", "PARTY")
_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_TRIPLEX,
          cv2.FONT_HERSHEY_COMPLEX, cv2.FONT_HERSHEY_PLAIN)


class _Canvas:
    """A float32 albedo + emission patch addressed in metres (x right, z up; row 0 at z = top)."""

    def __init__(self, width_m: float, height_m: float, texel_m: float) -> None:
        self.texel = texel_m
        self.h = int(math.ceil(height_m / texel_m))
        self.w = max(1, int(math.ceil(width_m / texel_m)))
        self.top = self.h * texel_m
        self.albedo = np.zeros((self.h, self.w), np.float32)
        self.emission = np.zeros((self.h, self.w), np.float32)

    def r(self, z: float) -> int:
        """Row of height z."""
        return min(max(int(round((self.top - z) / self.texel)), 0), self.h)

    def c(self, x: float) -> int:
        """Column of x."""
        return min(max(int(round(x / self.texel)), 0), self.w)

    def view(self, x0: float, z0: float, x1: float, z1: float, emission: bool = False) -> np.ndarray:
        """Writable view of the box [x0, x1] x [z0, z1]."""
        arr = self.emission if emission else self.albedo
        return arr[self.r(z1):self.r(z0), self.c(x0):self.c(x1)]

    def fill(self, x0: float, z0: float, x1: float, z1: float, value: float | np.ndarray) -> None:
        """Fill a box with a value (or a broadcastable array)."""
        v = self.view(x0, z0, x1, z1)
        if v.size:
            v[...] = value

    def text(self, word: str, x0: float, z0: float, x1: float, z1: float, value: float, rng: np.random.Generator,
             emission: float = 0.0) -> None:
        """Draw `word` fitted into the box, in a random Hershey font."""
        font = _FONTS[int(rng.integers(len(_FONTS)))]
        thick = int(rng.integers(1, 4))
        box_w, box_h = (self.c(x1) - self.c(x0)), (self.r(z0) - self.r(z1))
        if box_w < 8 or box_h < 6:
            return
        (tw, th), base = cv2.getTextSize(word, font, 1.0, thick)
        scale = min(0.9 * box_w / max(tw, 1), 0.75 * box_h / max(th + base, 1))
        if scale * th < 5:
            return
        (tw, th), base = cv2.getTextSize(word, font, scale, thick)
        mask = np.zeros((box_h, box_w), np.uint8)  # putText draws on 8-bit images only
        cv2.putText(mask, word, ((box_w - tw) // 2, box_h - (box_h - th) // 2 - base // 2), font, scale, 255,
                    thick, cv2.LINE_AA)
        alpha = mask.astype(np.float32) / 255.0
        region = self.albedo[self.r(z1):self.r(z0), self.c(x0):self.c(x1)]
        region[...] = region * (1 - alpha) + float(value) * alpha
        if emission > 0:
            reg_e = self.emission[self.r(z1):self.r(z0), self.c(x0):self.c(x1)]
            reg_e[...] = np.maximum(reg_e, float(emission) * alpha)


def _wall(cv: _Canvas, rng: np.random.Generator, material: int, base: float, x0: float, x1: float,
          z0: float, z1: float) -> None:
    """Wall material over a box: plaster, brick, stone blocks or concrete panels."""
    v = cv.view(x0, z0, x1, z1)
    if not v.size:
        return
    h, w = v.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * cv.texel
    tex = base + 9.0 * _noise((h, w), 45.0, rng) + 4.0 * _noise((h, w), 6.0, rng)
    if material == 1:  # brick: 0.24 x 0.075 m, running bond
        row = np.floor(yy / 0.075)
        col = np.floor((xx + 0.12 * (row % 2)) / 0.24)
        jitter = ((np.sin(row * 12.9898 + col * 78.233) * 43758.5453) % 1.0 - 0.5) * 30.0
        mortar = ((yy % 0.075) < 0.012) | (((xx + 0.12 * (row % 2)) % 0.24) < 0.012)
        tex = np.where(mortar, base + 55.0, tex + jitter)
    elif material == 2:  # stone blocks 0.6 x 0.36 m
        row = np.floor(yy / 0.36)
        col = np.floor((xx + 0.3 * (row % 2)) / 0.6)
        jitter = ((np.sin(row * 4.1 + col * 17.3) * 9137.77) % 1.0 - 0.5) * 26.0
        joint = ((yy % 0.36) < 0.02) | (((xx + 0.3 * (row % 2)) % 0.6) < 0.02)
        tex = np.where(joint, base - 45.0, tex + jitter)
    elif material == 3:  # concrete panels 1.5 x 3.0 m with stains
        joint = ((yy % 3.0) < 0.03) | ((xx % 1.5) < 0.03)
        tex = np.where(joint, base - 50.0, tex + 10.0 * _noise((h, w), 15.0, rng))
    v[...] = tex + rng.normal(0.0, 3.5, (h, w)).astype(np.float32)


def _window(cv: _Canvas, rng: np.random.Generator, sess: np.random.Generator, x0: float, z0: float,
            ww: float, wh: float, frame_val: float, style: int, lit: float, snow: bool, shutters: bool) -> None:
    """One window: frame, glass with reflections, mullions, curtains or blinds (per session), sill."""
    f = 0.07
    cv.fill(x0 - f, z0 - f, x0 + ww + f, z0 + wh + f, frame_val)
    g = cv.view(x0, z0, x0 + ww, z0 + wh)
    if g.size:
        h, w = g.shape
        glass = rng.uniform(18, 55) + np.linspace(18, 0, h, dtype=np.float32)[:, None]
        glass = glass + 14.0 * np.clip(np.sin((np.arange(w)[None, :] + np.arange(h)[:, None]) * 0.09
                                                + rng.uniform(0, 6)), 0, 1)
        g[...] = glass
        mode = sess.random()
        if mode < 0.35:  # curtains: folds, upper part
            frac = sess.uniform(0.3, 1.0)
            k = int(h * frac)
            folds = sess.uniform(120, 200) + 25 * np.sin(np.arange(w, dtype=np.float32) * sess.uniform(0.3, 0.8))
            g[:k] = folds[None, :] - np.linspace(0, 15, k, dtype=np.float32)[:, None]
        elif mode < 0.55:  # roller blind down by a fraction, slats
            k = int(h * sess.uniform(0.2, 1.0))
            slat = sess.uniform(90, 170) + 18 * ((np.arange(k) // 3) % 2)[:, None]
            g[:k] = slat
        if lit > 0 and sess.random() < lit:
            e = cv.view(x0, z0, x0 + ww, z0 + wh, emission=True)
            e[...] = sess.uniform(110, 220) * (0.75 + 0.25 * (g / max(float(g.max()), 1.0)))
    # Mullion and transom.
    cv.fill(x0 + ww / 2 - 0.03, z0, x0 + ww / 2 + 0.03, z0 + wh, frame_val)
    if style % 2 == 0:
        cv.fill(x0, z0 + 0.68 * wh - 0.03, x0 + ww, z0 + 0.68 * wh + 0.03, frame_val)
    cv.fill(x0 - 0.1, z0 - f - 0.06, x0 + ww + 0.1, z0 - f, 235.0 if snow else frame_val * 0.5 + 100)
    cv.fill(x0 - 0.1, z0 - f - 0.09, x0 + ww + 0.1, z0 - f - 0.06, 25.0)
    if style == 3:  # lintel
        cv.fill(x0 - 0.15, z0 + wh + f, x0 + ww + 0.15, z0 + wh + f + 0.18, frame_val * 0.6 + 60)
    if shutters:
        val = rng.uniform(50, 160)
        for sx in (x0 - f - ww / 2, x0 + ww + f):
            v = cv.view(sx, z0, sx + ww / 2, z0 + wh)
            if v.size:
                v[...] = val + 22.0 * ((np.arange(v.shape[0]) // 3) % 2)[:, None]


def _poster(cv: _Canvas, rng: np.random.Generator, x0: float, z0: float, w: float, h: float) -> None:
    """A poster: background, bands, a disc and a big word."""
    bg = rng.uniform(40, 230)
    cv.fill(x0, z0, x0 + w, z0 + h, bg)
    for _ in range(int(rng.integers(1, 4))):
        zb = z0 + rng.uniform(0, h * 0.8)
        cv.fill(x0, zb, x0 + w, zb + rng.uniform(0.04, 0.2) * h, rng.uniform(0, 255))
    v = cv.view(x0, z0, x0 + w, z0 + h)
    if v.size > 100:
        cc = (int(rng.uniform(0.2, 0.8) * v.shape[1]), int(rng.uniform(0.2, 0.7) * v.shape[0]))
        cv2.circle(v, cc, int(rng.uniform(0.12, 0.3) * v.shape[1]), float(rng.uniform(0, 255)), -1, cv2.LINE_AA)
    word = _POSTER_WORDS[int(rng.integers(len(_POSTER_WORDS)))]
    cv.text(word, x0 + 0.05 * w, z0 + 0.05 * h, x0 + 0.95 * w, z0 + 0.35 * h, 255 - bg, rng)
    cv.fill(x0, z0, x0 + w, z0 + 0.015, 20.0)


def _shop_front(cv: _Canvas, rng: np.random.Generator, sess: np.random.Generator, x0: float, x1: float,
                g: float, lit: float) -> None:
    """Ground floor of a shop: display windows with goods, a glass door, a sign band with text."""
    sign_bg = rng.uniform(20, 235)
    cv.fill(x0 + 0.2, g - 0.95, x1 - 0.2, g - 0.25, sign_bg)
    word = _SHOP_WORDS[int(rng.integers(len(_SHOP_WORDS)))]
    glow = sess.uniform(150, 230) if lit > 0 and sess.random() < 0.85 else 0.0
    cv.text(word, x0 + 0.4, g - 0.9, x1 - 0.4, g - 0.3, 255 - sign_bg, rng, emission=glow)
    n = max(1, int((x1 - x0 - 0.6) / rng.uniform(2.2, 3.6)))
    bay = (x1 - x0 - 0.6) / n
    door = int(rng.integers(n))
    for i in range(n):
        bx = x0 + 0.3 + i * bay
        cv.fill(bx, 0.0, bx + 0.18, g - 1.0, rng.uniform(40, 200))  # pillar
        if i == door:
            cv.fill(bx + 0.4, 0.0, bx + 0.4 + 1.1, 2.3, 35.0)
            cv.fill(bx + 0.5, 0.1, bx + 1.4, 2.2, rng.uniform(30, 70))
            cv.fill(bx + 1.2, 0.9, bx + 1.3, 1.2, 200.0)
            continue
        wx0, wx1, wz0, wz1 = bx + 0.3, bx + bay - 0.1, 0.45, g - 1.15
        cv.fill(wx0 - 0.06, wz0 - 0.06, wx1 + 0.06, wz1 + 0.06, rng.uniform(20, 90))
        cv.fill(wx0, wz0, wx1, wz1, rng.uniform(25, 60))
        for _ in range(int(sess.integers(3, 9))):  # goods on display change between sessions
            gx = sess.uniform(wx0, wx1 - 0.2)
            gz = sess.uniform(wz0, wz1 - 0.3)
            cv.fill(gx, gz, gx + sess.uniform(0.15, 0.6), gz + sess.uniform(0.15, 0.7), sess.uniform(60, 240))
        if lit > 0 and sess.random() < 0.8:
            e = cv.view(wx0, wz0, wx1, wz1, emission=True)
            e[...] = np.maximum(e, 0.6 * cv.view(wx0, wz0, wx1, wz1) + sess.uniform(60, 120))


def _building(cv: _Canvas, x0: float, x1: float, height: float, layout: np.random.Generator,
              look: np.random.Generator, ground: np.random.Generator, sess: np.random.Generator,
              light: Lighting) -> None:
    """One building on the canvas between x0 and x1 (m), `height` m high."""
    width = x1 - x0
    material = int(layout.choice([0, 0, 1, 2, 3]))
    base = look.uniform(95, 200) if material != 1 else look.uniform(80, 120)
    top = min(height, cv.top)
    _wall(cv, look, material, base, x0, x1, 0.0, top)
    # Above the roof line: cornice colour so coarse texture levels do not bleed sky into the wall.
    cv.fill(x0, top, x1, cv.top, base * 0.8)
    cv.fill(x0, top - 0.35, x1, top, base * 0.75 + 40)
    cv.fill(x0, top - 0.42, x1, top - 0.35, 30.0)
    g = layout.uniform(3.6, 4.5)
    floor_h = layout.uniform(2.9, 3.4)
    cv.fill(x0, g - 0.12, x1, g, base * 0.7 + 50)  # string course
    cv.fill(x0, 0.0, x1, 0.45, look.uniform(50, 110))  # plinth
    n_up = max(1, int((top - g - 0.7) / floor_h))
    bay = layout.uniform(2.2, 3.4)
    n_bays = max(1, int((width - 0.6) / bay))
    margin = (width - n_bays * bay) / 2
    ww = layout.uniform(0.85, min(1.5, bay - 0.6))
    wh = layout.uniform(1.3, min(1.8, floor_h - 1.0))
    style = int(layout.integers(4))
    frame_val = float(look.choice([look.uniform(190, 235), look.uniform(35, 70), look.uniform(85, 120)]))
    shutters = layout.random() < 0.25
    for i in range(n_up):
        zw = g + i * floor_h + 0.9
        if zw + wh > top - 0.5:
            break
        for b in range(n_bays):
            _window(cv, look, sess, x0 + margin + b * bay + (bay - ww) / 2, zw, ww, wh, frame_val, style,
                    light.lit_windows, light.snow, shutters)
    if ground.random() < 0.6:
        _shop_front(cv, ground, sess, x0, x1, g, light.lit_windows)
    else:
        door_b = int(ground.integers(n_bays))
        for b in range(n_bays):
            bx = x0 + margin + b * bay
            if b == door_b:
                cv.fill(bx + bay / 2 - 0.65, 0.0, bx + bay / 2 + 0.65, 2.6, frame_val * 0.5 + 40)
                cv.fill(bx + bay / 2 - 0.55, 0.05, bx + bay / 2 + 0.55, 2.5, ground.uniform(25, 80))
                cv.text(str(int(ground.integers(1, 99))), bx + bay / 2 - 0.3, 2.6, bx + bay / 2 + 0.3, 2.9, 230, ground)
            else:
                _window(cv, look, sess, bx + (bay - ww) / 2, 1.1, ww, min(wh, g - 1.6), frame_val, style,
                        light.lit_windows, light.snow, False)
    for _ in range(int(ground.integers(0, 4))):
        pw = ground.uniform(0.5, 1.2)
        px = ground.uniform(x0 + 0.2, max(x0 + 0.3, x1 - pw - 0.2))
        _poster(cv, ground, px, ground.uniform(0.6, 1.2), pw, pw * ground.uniform(1.2, 1.5))
    if ground.random() < 0.35:  # graffiti
        v = cv.view(x0, 0.0, x1, 2.2)
        if v.size > 1000:
            for _ in range(int(ground.integers(2, 6))):
                pts = np.stack([ground.uniform(0, v.shape[1], 6), ground.uniform(0, v.shape[0], 6)], 1).astype(np.int32)
                cv2.polylines(v, [pts], False, float(ground.uniform(0, 255)), int(ground.integers(2, 6)), cv2.LINE_AA)
    # Drainpipe at the building's left edge.
    cv.fill(x0 + 0.05, 0.0, x0 + 0.16, top, look.uniform(40, 110))
    if light.snow:
        v = cv.view(x0, 0.0, x1, 0.9)
        if v.size:
            h = v.shape[0]
            edge = (0.35 + 0.2 * _noise((1, v.shape[1]), 20.0, sess)[0]) / cv.texel
            rows = (h - np.arange(h))[:, None]
            snow = rows < edge[None, :]
            v[...] = np.where(snow, 228.0 + 6.0 * sess.standard_normal(v.shape).astype(np.float32), v)
        cv.fill(x0, top - 0.35, x1, top - 0.25, 236.0)


def _construction(cv: _Canvas, x0: float, x1: float, rng: np.random.Generator) -> None:
    """A construction site: tarp with a printed banner on scaffolding, hoarding boards below."""
    _wall(cv, rng, 0, rng.uniform(150, 205), x0, x1, 0.0, cv.top)
    v = cv.view(x0, 0.0, x1, cv.top)
    if not v.size:
        return
    yy, xx = np.mgrid[0:v.shape[0], 0:v.shape[1]]
    v += 14.0 * ((xx // 2 + yy // 2) % 2) - 7.0  # tarp mesh
    v += 18.0 * _noise(v.shape, 60.0, rng)  # folds
    for bx in np.arange(x0, x1, 2.5):
        cv.fill(bx, 0.0, bx + 0.06, cv.top, 35.0)
    for bz in np.arange(2.2, cv.top, 2.0):
        cv.fill(x0, bz, x1, bz + 0.22, rng.uniform(90, 140))
        cv.fill(x0, bz - 0.03, x1, bz, 30.0)
    words = ("BAUSTELLE", "NEUBAU", "WOHNEN AM PARK", "SANIERUNG", "BETRETEN VERBOTEN", "BAU GMBH")
    for bz in np.arange(4.5, cv.top - 3.0, rng.uniform(5.0, 7.0)):
        bx = rng.uniform(x0, max(x0 + 0.1, x1 - 12.0))
        bw = min(x1 - bx, rng.uniform(6.0, 12.0))
        bg = rng.uniform(20, 235)
        cv.fill(bx, bz, bx + bw, bz + 2.0, bg)
        cv.text(words[int(rng.integers(len(words)))], bx + 0.3, bz + 0.2, bx + bw - 0.3, bz + 1.8, 255 - bg, rng)
    cv.fill(x0, 0.0, x1, 2.2, rng.uniform(60, 200))  # hoarding
    for hx in np.arange(x0, x1, 2.0):
        cv.fill(hx, 0.0, hx + 0.04, 2.2, 25.0)
        if rng.random() < 0.6:
            _poster(cv, rng, hx + 0.2, rng.uniform(0.3, 0.7), 1.5, 1.3)


def _facade_lighting(scene: Scene, plan: SessionPlan, light: Lighting, side: int, s: np.ndarray,
                     z: np.ndarray) -> np.ndarray:
    """Illumination (s columns x z rows, coarse) of a facade side: ambient, sun with shadows, lamps."""
    route = scene.route
    illum = np.full((len(z), len(s)), light.ambient, np.float32)
    _, th, _ = route.frame_at(s, np.zeros_like(s))
    n = np.stack([-np.sin(th), np.cos(th)], 1)
    normal = -n if side == 0 else n  # facade normals point into the street
    if light.sun > 0:
        az, el = plan.sun_azimuth_rad, plan.sun_elevation_rad
        sun_h = np.array([math.cos(az), math.sin(az)])
        lam = np.clip(normal @ sun_h, 0.0, 1.0) * math.cos(el)
        cross = np.maximum(normal @ sun_h, 1e-3)
        width = route.half_width_left_m + route.half_width_right_m
        along = (np.stack([np.cos(th), np.sin(th)], 1) @ sun_h) / cross * width
        opp = scene.building_heights(np.full(len(s), 1 - side), np.clip(s + along, 0, route.length_m))
        z_shadow = opp - width / cross * math.tan(el)
        lit = z[:, None] > z_shadow[None, :]
        illum += (light.sun * lam)[None, :] * lit
    if light.lamps > 0:
        for s_k, l_k in zip(*_lamps(scene)):
            amp = light.lamps * (0.5 if (l_k > 0) == (side == 0) else 0.12)  # the lamp's own side is lit most
            illum += amp * np.exp(-((s[None, :] - s_k) ** 2 + (z[:, None] - 4.0) ** 2) / (2 * 3.5 ** 2))
    return illum


def _lamps(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Route coordinates (s, l) of the lamp posts."""
    posts = scene.posts
    lamp = posts.cyl_style[:, 0] == 0 if posts.num_cylinders else np.zeros(0, bool)
    if not np.any(lamp):
        return np.zeros(0), np.zeros(0)
    return scene.route.locate(posts.cyl_center[lamp])


def _facade_texture(scene: Scene, plan: SessionPlan, light: Lighting, side: int) -> Texture:
    """Radiance texture of one facade side for one session (columns: s, rows: height)."""
    route, cfg = scene.route, scene.config
    cv = _Canvas(route.length_m + 1.0, FACADE_TEX_HEIGHT_M, TEXEL_M)
    starts, heights = scene.building_s0[side], scene.building_height[side]
    ends = np.append(starts[1:], route.length_m + 30.0)
    sess_seed = (cfg.seed, _R_LOOK, plan.index, side)
    for b, (a, e, hgt) in enumerate(zip(starts, ends, heights)):
        a0, e0 = max(a, 0.0), min(e, route.length_m + 1.0)
        if e0 <= a0:
            continue
        sub = _Canvas(e - a, FACADE_TEX_HEIGHT_M, TEXEL_M)
        key = (cfg.seed, _R_BUILDING, side, b)
        change = rng_stream(*sess_seed, b, 0).random(2)
        look = rng_stream(*key, 1, plan.index) if change[0] < 0.06 else rng_stream(*key, 1)
        gseed = rng_stream(*key, 2, plan.index) if change[1] < 0.22 else rng_stream(*key, 2)
        _building(sub, 0.0, e - a, float(hgt), rng_stream(*key, 0), look, gseed, rng_stream(*sess_seed, b, 1), light)
        alb, emi = sub.albedo, sub.emission
        if side == 1:  # the right facade is seen with s decreasing to the right: mirror so text reads
            alb, emi = alb[:, ::-1], emi[:, ::-1]
        c_from = cv.c(a0)
        k0 = int(round((a0 - a) / TEXEL_M))
        n = min(cv.w - c_from, alb.shape[1] - k0)
        cv.albedo[:, c_from:c_from + n] = alb[:, k0:k0 + n]
        cv.emission[:, c_from:c_from + n] = emi[:, k0:k0 + n]
    if plan.hard_stretch_s_m is not None:
        a, e = plan.hard_stretch_s_m
        sub = _Canvas(e - a, FACADE_TEX_HEIGHT_M, TEXEL_M)
        _construction(sub, 0.0, e - a, rng_stream(*sess_seed, 99))
        alb = sub.albedo if side == 0 else sub.albedo[:, ::-1]
        c0 = cv.c(a)
        n = min(cv.w - c0, alb.shape[1])
        cv.albedo[:, c0:c0 + n] = alb[:, :n]
        cv.emission[:, c0:c0 + n] = 0.0
    step = 8
    s = (np.arange(0, cv.w, step) + 0.5) * TEXEL_M
    z = cv.top - (np.arange(0, cv.h, step) + 0.5) * TEXEL_M
    illum = cv2.resize(_facade_lighting(scene, plan, light, side, s, z), (cv.w, cv.h), interpolation=cv2.INTER_LINEAR)
    return Texture(np.clip(cv.albedo, 0, 255) * illum + light.emission * cv.emission, TEXEL_M)


def _wall_texture(scene: Scene, plan: SessionPlan, light: Lighting, end: int) -> Texture:
    """Radiance texture of the end wall at the start (0) or end (1) of the route."""
    route, cfg = scene.route, scene.config
    width = route.half_width_left_m + route.half_width_right_m
    cv = _Canvas(width, FACADE_TEX_HEIGHT_M, TEXEL_M)
    key = (cfg.seed, _R_BUILDING, 2 + end, 0)
    _building(cv, 0.0, width, sc.END_WALL_HEIGHT_M, rng_stream(*key, 0), rng_stream(*key, 1), rng_stream(*key, 2),
              rng_stream(cfg.seed, _R_LOOK, plan.index, 2 + end), light)
    return Texture(np.clip(cv.albedo, 0, 255) * light.ambient * 1.1 + light.emission * cv.emission, TEXEL_M)


# ----------------------------------------------------------------------------- ground


def _ground_texture(scene: Scene, plan: SessionPlan, light: Lighting) -> Texture:
    """Radiance texture of the street surface (columns: s, rows: l from the left facade)."""
    route, cfg = scene.route, scene.config
    wl, wr = route.half_width_left_m, route.half_width_right_m
    h = int(math.ceil((wl + wr) / TEXEL_M)) + 2
    w = int(math.ceil((route.length_m + 1.0) / TEXEL_M))
    rng = rng_stream(cfg.seed, _R_GROUND)
    l = (wl - (np.arange(h) + 0.5) * TEXEL_M).astype(np.float32)[:, None]
    s = ((np.arange(w) + 0.5) * TEXEL_M).astype(np.float32)[None, :]
    al = np.abs(l)
    road = al < sc.ROAD_HALF_M
    asphalt = 78.0 + 7.0 * _noise((h, w), 60.0, rng) + 5.0 * _noise((h, w), 5.0, rng) \
        + rng.normal(0, 9.0, (h, w)).astype(np.float32)
    # Sidewalk pavers 0.3 x 0.3 m, running bond, per-stone shade.
    row = np.floor((l + 20.0) / 0.3)
    col = np.floor((s + 0.15 * (row % 2)) / 0.3)
    shade = ((np.sin(row * 12.9898 + col * 78.233) * 43758.5453) % 1.0 - 0.5) * 24.0
    joint = (((l + 20.0) % 0.3) < 0.02) | (((s + 0.15 * (row % 2)) % 0.3) < 0.02)
    paver = np.where(joint, 80.0, 138.0 + shade) + 8.0 * _noise((h, w), 40.0, rng) \
        + rng.normal(0, 5.0, (h, w)).astype(np.float32)
    tex = np.where(road, asphalt, paver).astype(np.float32)
    curb = (al >= sc.ROAD_HALF_M) & (al < sc.ROAD_HALF_M + 0.15)
    tex = np.where(curb, 165.0 + 10.0 * np.sin(s * 6.0) + rng.normal(0, 5, (h, w)).astype(np.float32), tex)
    gutter = (al >= sc.ROAD_HALF_M - 0.3) & (al < sc.ROAD_HALF_M)
    tex = np.where(gutter, tex * 0.85, tex)
    img = tex.astype(np.float32)

    def px(sv: float, lv: float) -> tuple[int, int]:
        return int(round(sv / TEXEL_M)), int(round((wl - lv) / TEXEL_M))

    # Patches, cracks and manholes.
    for _ in range(int(route.length_m / 12)):
        s0, l0 = rng.uniform(0, route.length_m), rng.uniform(-sc.ROAD_HALF_M, sc.ROAD_HALF_M)
        p0 = px(s0, l0)
        p1 = px(s0 + rng.uniform(0.8, 4.0), l0 - rng.uniform(0.5, 2.5))
        cv2.rectangle(img, p0, p1, float(rng.uniform(55, 100)), -1)
        cv2.rectangle(img, p0, p1, 40.0, 1)
    for _ in range(int(route.length_m / 6)):
        pts = np.cumsum(rng.normal(0, 6, (8, 2)), axis=0) + np.array(px(rng.uniform(0, route.length_m),
                                                                       rng.uniform(-5, 5)))
        cv2.polylines(img, [pts.astype(np.int32)], False, 35.0, 1, cv2.LINE_AA)
    for s0 in np.arange(rng.uniform(5, 20), route.length_m, 27.0):
        c = px(s0, rng.uniform(-2.5, 2.5))
        cv2.circle(img, c, int(0.32 / TEXEL_M), 45.0, -1, cv2.LINE_AA)
        cv2.circle(img, c, int(0.32 / TEXEL_M), 110.0, 2, cv2.LINE_AA)
        for k in range(-3, 4):
            cv2.line(img, (c[0] - 9, c[1] + 3 * k), (c[0] + 9, c[1] + 3 * k), 95.0, 1)
    # Lane markings: centre dashes (3 m / 6 m), edge lines, zebra crossings with stop lines.
    paint = 205.0
    wear = lambda shape: 1.0 - 0.25 * np.clip(_noise(shape, 8.0, rng), 0, 2)  # noqa: E731
    lw = int(round(0.12 / TEXEL_M))
    r_c = px(0, 0.06)[1]
    for s0 in np.arange(rng.uniform(0, 9), route.length_m, 9.0):
        c0, c1 = px(s0, 0)[0], min(px(s0 + 3.0, 0)[0], w)
        if c1 > c0:
            img[r_c:r_c + lw, c0:c1] = paint * wear((lw, c1 - c0))
    for lv in (sc.LANE_EDGE_M, -sc.LANE_EDGE_M):
        r = px(0, lv + 0.06)[1]
        img[r:r + lw, :] = np.maximum(img[r:r + lw, :], paint * 0.85)
    for s0 in np.arange(rng.uniform(25, 45), route.length_m - 10, rng.uniform(70, 110)):
        for lv in np.arange(-sc.LANE_EDGE_M + 0.25, sc.LANE_EDGE_M, 1.0):
            p0, p1 = px(s0, lv + 0.5), px(s0 + 3.5, lv)
            cv2.rectangle(img, p0, p1, paint, -1)
        stop0, stop1 = px(s0 - 1.5, 0.0), px(s0 - 1.0, -sc.LANE_EDGE_M)
        cv2.rectangle(img, stop0, stop1, paint, -1)
    # Parked cars' contact shadows move with the cars (per session).
    objs = plan.objects
    occlusion = np.ones((h, w), np.float32)
    if objs.num_boxes:
        cs, cl = route.locate(objs.box_center)
        for s_c, l_c, a, b in zip(cs, cl, objs.box_half_length, objs.box_half_width):
            p0, p1 = px(s_c - a - 0.1, l_c + b + 0.1), px(s_c + a + 0.1, l_c - b - 0.1)
            cv2.rectangle(occlusion, p0, p1, 0.35, -1)
        occlusion = cv2.GaussianBlur(occlusion, (0, 0), 0.25 / TEXEL_M)
    srng = rng_stream(cfg.seed, _R_GROUND, 1000 + plan.index)
    if plan.hard_stretch_s_m is not None:  # road works: fresh asphalt, temporary markings
        c0, c1 = px(plan.hard_stretch_s_m[0], 0)[0], px(plan.hard_stretch_s_m[1], 0)[0]
        sub = img[:, c0:c1]
        fresh = 48.0 + 5.0 * _noise(sub.shape, 30.0, srng) + srng.normal(0, 7.0, sub.shape).astype(np.float32)
        sub[...] = np.where(road[:, :1], fresh, sub)
        for s0 in np.arange(plan.hard_stretch_s_m[0], plan.hard_stretch_s_m[1], 4.0):
            p0, p1 = px(s0, srng.uniform(-1.0, 1.0)), px(s0 + 2.0, srng.uniform(-1.0, 1.0) - 0.15)
            cv2.rectangle(img, p0, p1, 230.0, -1)
    if light.snow:
        snow = 218.0 + 7.0 * _noise((h, w), 30.0, srng) + srng.normal(0, 4.0, (h, w)).astype(np.float32)
        tracks = np.zeros((h, w), np.float32)
        for lane in (sc.RIGHT_LANE_L_M, -sc.RIGHT_LANE_L_M):
            wobble = 0.15 * _noise((1, w), 300.0, srng)[0]
            for off in (-0.8, 0.8):
                d = np.abs(l - (lane + off + wobble[None, :]))
                tracks = np.maximum(tracks, np.clip(1.0 - d / 0.22, 0, 1))
        tracks *= np.clip(0.7 + 0.3 * _noise((h, w), 25.0, srng), 0, 1)
        slush = 0.65 * img + 45.0
        img = (snow * (1 - tracks) + slush * tracks).astype(np.float32)
        side = al > sc.ROAD_HALF_M + 0.15
        path = side & (np.abs(al - (sc.ROAD_HALF_M + 0.15 + wl) / 2) < 0.45)
        img = np.where(path, 0.5 * img + 0.5 * (paver * 0.8 + 30), img)
        for _ in range(int(route.length_m * 3)):
            c = px(srng.uniform(0, route.length_m), srng.uniform(sc.ROAD_HALF_M, wl) * srng.choice([-1, 1]))
            cv2.ellipse(img, c, (4, 2), float(srng.uniform(0, 180)), 0, 360, 185.0, -1)
    # Static light: ambient, sun with the buildings' shadows, lamp pools.
    step = 8
    s_c = (np.arange(0, w, step) + 0.5) * TEXEL_M
    l_c = wl - (np.arange(0, h, step) + 0.5) * TEXEL_M
    illum = np.full((len(l_c), len(s_c)), light.ambient, np.float32)
    if light.sun > 0:
        _, th, _ = route.frame_at(s_c, np.zeros_like(s_c))
        sun_h = np.array([math.cos(plan.sun_azimuth_rad), math.sin(plan.sun_azimuth_rad)])
        tang = np.stack([np.cos(th), np.sin(th)], 1) @ sun_h
        lat = np.stack([-np.sin(th), np.cos(th)], 1) @ sun_h
        tan_el = math.tan(plan.sun_elevation_rad)
        toward_left = lat > 0
        dist = np.where(toward_left[None, :], (wl - l_c[:, None]) / np.maximum(lat, 1e-3)[None, :],
                        (l_c[:, None] + wr) / np.maximum(-lat, 1e-3)[None, :])
        s_hit = np.clip(s_c[None, :] + dist * tang[None, :], 0, route.length_m)
        side_hit = np.broadcast_to(np.where(toward_left, 0, 1)[None, :], dist.shape)
        hb = scene.building_heights(side_hit.ravel(), s_hit.ravel()).reshape(dist.shape)
        lit = dist * tan_el > hb
        illum += light.sun * math.sin(plan.sun_elevation_rad) * lit
    if light.lamps > 0:
        for s_k, l_k in zip(*_lamps(scene)):
            r2 = (s_c[None, :] - s_k) ** 2 + (l_c[:, None] - l_k * 0.7) ** 2
            illum += light.lamps * 1.6 * np.exp(-r2 / (2 * 4.5 ** 2))
    illum = cv2.resize(illum, (w, h), interpolation=cv2.INTER_LINEAR) * occlusion
    return Texture(np.clip(img, 0, 255) * illum, TEXEL_M)


# ----------------------------------------------------------------------------- cars and sky


def _car_atlas(scene: Scene, plan: SessionPlan, light: Lighting) -> tuple[Texture | None, np.ndarray]:
    """All parked cars of a session in one atlas: per car 4 sides + roof; (atlas, origins (N, 5, 2) texels)."""
    objs = plan.objects_with_truck(None)
    n = objs.num_boxes
    origins = np.zeros((n, 5, 2), np.float64)
    if n == 0:
        return None, origins
    t = CAR_TEXEL_M
    pad = 10
    faces = []
    for i in range(n):
        kind, albedo, tseed, _ = objs.box_style[i]
        rng = rng_stream(int(tseed), _R_CARTEX)
        a2, b2, hgt = 2 * objs.box_half_length[i], 2 * objs.box_half_width[i], objs.box_height[i]
        if kind == sc.FENCE_KIND:
            faces.append(_fence_faces(rng, a2, b2, hgt, light))
        elif kind == sc.TRUCK_KIND:
            faces.append(_truck_faces(rng, a2, b2, hgt, light))
        else:
            faces.append(_car_faces(rng, int(kind), float(albedo), a2, b2, hgt, light, objs.box_heading[i], plan))
    widths = [sum(f.shape[1] + pad for f in fs) for fs in faces]
    row_w = max(max(widths), 2048)
    x, y, row_h, placed = 0, 0, 0, []
    for fs, wsum in zip(faces, widths):
        if x + wsum > row_w:
            x, y, row_h = 0, y + row_h + pad, 0
        xs = []
        for f in fs:
            xs.append((x, y))
            x += f.shape[1] + pad
            row_h = max(row_h, f.shape[0])
        placed.append(xs)
    atlas = np.zeros((y + row_h + pad, row_w), np.float32)
    for i, (fs, xs) in enumerate(zip(faces, placed)):
        for k, (f, (fx, fy)) in enumerate(zip(fs, xs)):
            atlas[fy:fy + f.shape[0], fx:fx + f.shape[1]] = f
            origins[i, k] = (fx, fy)
    return Texture(atlas, t, levels=4), origins


def _fence_faces(rng: np.random.Generator, length: float, width: float, height: float,
                 light: Lighting) -> list[np.ndarray]:
    """Radiance of a hoarding segment: plywood boards with posters and lettering on both long sides."""
    def board() -> np.ndarray:
        cv = _Canvas(length, height, CAR_TEXEL_M)
        _wall(cv, rng, 0, rng.uniform(70, 210), 0.0, length, 0.0, height)
        for x in np.arange(0.0, length, 1.25):
            cv.fill(x, 0.0, x + 0.03, height, 40.0)
        for x in np.arange(rng.uniform(0.1, 0.6), length - 1.0, rng.uniform(1.3, 2.2)):
            if rng.random() < 0.75:
                _poster(cv, rng, x, rng.uniform(0.3, 0.7), rng.uniform(0.7, 1.2), rng.uniform(0.9, 1.4))
        if rng.random() < 0.5:
            cv.text(str(rng.choice(["BAUSTELLE", "ZUTRITT VERBOTEN", "NEUBAU", "BAU GMBH"])), 0.2, 1.75,
                    length - 0.2, 2.2, rng.uniform(0, 255), rng)
        if light.snow:
            cv.fill(0.0, 0.0, length, 0.25, 228.0)
        return cv.albedo

    end = np.full((int(math.ceil(height / CAR_TEXEL_M)), int(math.ceil(width / CAR_TEXEL_M)) + 1), 90.0, np.float32)
    top = np.full((int(math.ceil(width / CAR_TEXEL_M)) + 1, int(math.ceil(length / CAR_TEXEL_M))), 90.0, np.float32)
    return [f * light.ambient * 1.2 for f in (end, end, board(), board(), top)]


def _truck_faces(rng: np.random.Generator, length: float, width: float, height: float,
                 light: Lighting) -> list[np.ndarray]:
    """Radiance of the construction truck: box body with rear doors, lettering on the tarp sides."""
    t = CAR_TEXEL_M
    base = rng.uniform(150, 220)

    def rear() -> np.ndarray:
        cv = _Canvas(width, height, t)
        _wall(cv, rng, 0, base, 0.0, width, 0.0, height)
        cv.fill(0.0, 0.0, width, 0.9, 35.0)  # chassis and bumper
        cv.fill(width / 2 - 0.02, 0.95, width / 2 + 0.02, height - 0.1, 60.0)
        for x in (0.25, width / 2 + 0.25):
            cv.fill(x, 1.4, x + 0.05, 2.6, 70.0)  # door bars
        for xl in (0.1, width - 0.4):
            cv.fill(xl, 0.55, xl + 0.3, 0.75, 110.0)
        cv.fill(width / 2 - 0.26, 0.35, width / 2 + 0.26, 0.46, 225.0)
        cv.text("M " + str(rng.choice(["BG", "KT", "LK"])) + " " + str(int(rng.integers(100, 9999))),
                width / 2 - 0.25, 0.35, width / 2 + 0.25, 0.46, 25.0, rng)
        cv.text(str(rng.choice(["BAU LOGISTIK", "TIEFBAU", "BETON AG"])), 0.1, 2.7, width - 0.1, 3.3, 30.0, rng)
        if light.snow:
            cv.fill(0.0, height - 0.08, width, height, 235.0)
        return cv.albedo

    def side() -> np.ndarray:
        cv = _Canvas(length, height, t)
        _wall(cv, rng, 0, base * 0.9, 0.0, length, 0.0, height)
        cv.fill(0.0, 0.0, length, 0.9, 35.0)
        cv.text(str(rng.choice(["BAU LOGISTIK", "TIEFBAU", "BETON AG"])), 0.5, 1.5, length - 0.5, 2.8, 30.0, rng)
        for xw in (1.0, length - 1.6, length - 0.6):
            cv2.circle(cv.albedo, (cv.c(xw), cv.r(0.5)), int(0.5 / t), 18.0, -1, cv2.LINE_AA)
        return cv.albedo

    top = np.full((int(math.ceil(width / t)), int(math.ceil(length / t))), base, np.float32)
    return [f * (light.ambient + 0.3 * light.sun) for f in (rear(), rear(), side(), side(), top)]


def _car_faces(rng: np.random.Generator, kind: int, albedo: float, length: float, width: float, height: float,
               light: Lighting, heading: float, plan: SessionPlan) -> list[np.ndarray]:
    """Radiance of the faces +x (front), -x (back), +y (left), -y (right), roof of one car."""
    t = CAR_TEXEL_M
    van = kind == 2

    lettering = str(rng.choice(["HANDWERK", "LIEFERDIENST", "MALER", "ELEKTRO", "UMZUG", "BAECKEREI"])) \
        if van and rng.random() < 0.7 else ""

    def side(flip: bool) -> np.ndarray:
        cv = _Canvas(length, height, t)
        cv.fill(0, 0, length, height, albedo)
        cv.albedo += rng.normal(0, 2.0, cv.albedo.shape).astype(np.float32)
        cv.fill(0, 0.22, length, 0.34, albedo * 0.55)
        win_lo, win_hi = (height * 0.62, height - 0.12) if not van else (height * 0.55, height - 0.25)
        x_a, x_b = (0.95, length - 0.75) if not van else (0.4, 1.5)
        v = cv.view(x_a, win_lo, x_b, win_hi)
        if v.size:
            hh, ww = v.shape
            slope = np.clip((np.arange(ww)[None, :] - (hh - np.arange(hh)[:, None]) * 0.8), 0, None) > 0
            v[...] = np.where(slope, 35.0 + np.linspace(25, 0, hh, dtype=np.float32)[:, None], v)
        cv.fill(length * 0.5 - 0.05, win_lo, length * 0.5 + 0.05, win_hi, 20.0)
        for xd in (length * 0.5 - 1.0, length * 0.5, length * 0.5 + 1.0):
            cv.fill(xd, 0.35, xd + 0.015, win_lo, albedo * 0.6)
        cv.fill(length * 0.5 - 0.6, win_lo - 0.12, length * 0.5 - 0.45, win_lo - 0.08, 210.0)
        for xw in (0.8, length - 0.85):
            c = (cv.c(xw), cv.r(0.32))
            cv2.circle(cv.albedo, c, int(0.4 / t), albedo * 0.4, -1, cv2.LINE_AA)
            cv2.circle(cv.albedo, c, int(0.32 / t), 18.0, -1, cv2.LINE_AA)
            cv2.circle(cv.albedo, c, int(0.19 / t), 150.0, -1, cv2.LINE_AA)
            for k in range(5):
                a = k * 2 * np.pi / 5
                cv2.line(cv.albedo, c, (int(c[0] + 8 * math.cos(a)), int(c[1] + 8 * math.sin(a))), 60.0, 2)
        if light.snow:
            cv.fill(0, height - 0.06, length, height, 235.0)
        if flip:  # the front is at the other end of this face; lettering must still read left to right
            cv.albedo = np.ascontiguousarray(cv.albedo[:, ::-1])
        if van and lettering:
            cv.text(lettering, 0.3 if flip else 1.8, 0.9, length - (1.8 if flip else 0.3), 1.6, 255 - albedo, rng)
        return cv.albedo

    def end(front: bool) -> np.ndarray:
        cv = _Canvas(width, height, t)
        cv.fill(0, 0, width, height, albedo)
        cv.fill(0, 0.2, width, 0.45, 40.0)
        cv.fill(width * 0.12, height * 0.64, width * 0.88, height - 0.1, 40.0)
        for xl in (0.12, width - 0.42):
            cv.fill(xl, 0.62, xl + 0.3, 0.8, 215.0 if front else 95.0)
        cv.fill(width / 2 - 0.26, 0.3, width / 2 + 0.26, 0.41, 225.0)
        plate = "M " + "".join(rng.choice(list("ABCDEFGHKLMNPRSTUVWXZ"), 2)) + " " + str(int(rng.integers(10, 9999)))
        cv.text(plate, width / 2 - 0.25, 0.3, width / 2 + 0.25, 0.41, 25.0, rng)
        if front:
            cv.fill(width * 0.32, 0.5, width * 0.68, 0.66, 30.0)
        if light.snow:
            cv.fill(0, height - 0.08, width, height, 235.0)
        return cv.albedo

    def roof() -> np.ndarray:
        img = np.full((int(math.ceil(width / t)), int(math.ceil(length / t))), albedo, np.float32)
        c = img.shape[1]
        img[:, int(c * 0.25):int(c * 0.38)] = 45.0
        img[:, int(c * 0.72):int(c * 0.8)] = 45.0
        if light.snow:
            img[...] = 232.0 + rng.normal(0, 3, img.shape).astype(np.float32)
        return img

    faces = [end(True), end(False), side(False), side(True), roof()]
    # Face normals: +x, -x, +y, -y in the car's frame; lambert with the session's sun.
    normals = [(math.cos(heading), math.sin(heading)), (-math.cos(heading), -math.sin(heading)),
               (-math.sin(heading), math.cos(heading)), (math.sin(heading), -math.cos(heading))]
    out = []
    sun_h = np.array([math.cos(plan.sun_azimuth_rad), math.sin(plan.sun_azimuth_rad)])
    for k, f in enumerate(faces):
        if k < 4:
            lam = max(0.0, float(np.dot(normals[k], sun_h))) * math.cos(plan.sun_elevation_rad)
        else:
            lam = math.sin(plan.sun_elevation_rad)
        out.append(np.clip(f, 0, 255) * (light.ambient + light.sun * lam))
    return out


def _sky_texture(scene: Scene, plan: SessionPlan, light: Lighting) -> Texture:
    """Sky panorama: columns azimuth (-pi..pi, 0.5 deg), rows elevation (90..0 deg)."""
    rng = rng_stream(scene.config.seed, _R_SKY, plan.index)
    w, h = 721, 181
    el = np.linspace(90, 0, h, dtype=np.float32)[:, None] / 90.0
    base = light.sky_zenith + (light.sky_horizon - light.sky_zenith) * (1 - el) ** 2
    clouds = np.clip(_noise((h, w), 18.0, rng) + 0.4 * _noise((h, w), 5.0, rng), -0.3, 2.0)
    img = base + light.clouds * clouds
    img[:, -1] = img[:, 0]
    return Texture(img, 1.0, levels=1)


# ----------------------------------------------------------------------------- session look


@dataclass(frozen=True, kw_only=True)
class SessionLook:
    """Everything one session's images need besides the geometry: textures, light, hood, vignetting."""

    lighting: Lighting
    facades: tuple[Texture, Texture]
    walls: tuple[Texture, Texture]
    ground: Texture
    cars: Texture | None
    car_origins: np.ndarray = field(repr=False)
    sky: Texture = field(repr=False)
    hood: dict[str, tuple[np.ndarray, np.ndarray]] = field(repr=False)
    vignette: np.ndarray = field(repr=False)
    hot_pixels: np.ndarray = field(repr=False)
    noise_bank: np.ndarray = field(repr=False)  # N(0, 1) samples; each image reads a window at a seeded offset


def _hood(camera_name: str, light: Lighting) -> tuple[np.ndarray, np.ndarray]:
    """(mask, radiance) of the static car hood seen by one camera."""
    mask = sc.hood_mask(camera_name)
    h, w = mask.shape
    first = np.argmax(mask, axis=0)
    rows = np.arange(h)[:, None] - first[None, :]
    paint = 38.0 * light.ambient + 0.18 * light.sky_horizon * np.exp(-rows / 6.0) \
        + 0.05 * light.sky_horizon * np.exp(-((np.arange(w) - w * 0.5) / 140.0) ** 2)[None, :]
    paint = np.where(rows < 2, 0.55 * light.sky_horizon + 20 * light.ambient, paint)
    return mask, np.where(mask, paint, 0.0).astype(np.float32)


def build_look(scene: Scene, plan: SessionPlan) -> SessionLook:
    """Textures and light of one session (deterministic from the scene seed and the session)."""
    light = LIGHTING[plan.condition]
    cars, origins = _car_atlas(scene, plan, light)
    cam = sc.rig().cam0
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    r2 = ((u - cam.cx) ** 2 + (v - cam.cy) ** 2) / (0.5 * cam.width) ** 2
    vignette = (1.0 - 0.22 * r2).astype(np.float32)
    rng = rng_stream(scene.config.seed, _R_NOISE, plan.index)
    hot = np.zeros((cam.height, cam.width), np.float32)
    if light.gain > 1.5:  # a high gain shows the sensor's hot pixels (same in every frame)
        idx = rng.choice(hot.size, 120, replace=False)
        hot.ravel()[idx] = rng.uniform(30, 120, 120)
    return SessionLook(
        lighting=light, facades=(_facade_texture(scene, plan, light, 0), _facade_texture(scene, plan, light, 1)),
        walls=(_wall_texture(scene, plan, light, 0), _wall_texture(scene, plan, light, 1)),
        ground=_ground_texture(scene, plan, light), cars=cars, car_origins=origins,
        sky=_sky_texture(scene, plan, light), hood={c: _hood(c, light) for c in ("cam0", "cam1")},
        vignette=vignette, hot_pixels=hot, noise_bank=rng.standard_normal(1 << 21, dtype=np.float32))


# ----------------------------------------------------------------------------- image formation


def _radiance(scene: Scene, plan: SessionPlan, look: SessionLook, enu_from_cam: np.ndarray,
              camera: PinholeCamera, frame: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free radiance (H, W) float32 of the scene and its z-depth (inf: sky)."""
    objects = plan.objects_with_truck(frame)
    d, dz = sc.image_rays(camera, enu_from_cam)
    origin = enu_from_cam[:2, 3]
    cz = float(enu_from_cam[2, 3])
    hits = sc.horizontal_hits(scene, objects, origin, d)
    t, kind, layer = sc.nearest_surfaces(hits, cz, dz, np.float32)
    out = np.zeros(t.shape, np.float32)
    dn = np.linalg.norm(d, axis=1).astype(np.float32)
    route = scene.route
    flat_kind = kind.ravel()
    out_f, t_f, layer_f, dz_r = out.ravel(), t.ravel(), layer.ravel(), dz[:, 0]
    order = np.argsort(flat_kind, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(flat_kind, minlength=sc.KIND_CYL + 1))])
    for k in (sc.KIND_GROUND, sc.KIND_FACADE, sc.KIND_WALL, sc.KIND_BOX, sc.KIND_ROOF, sc.KIND_CYL, sc.KIND_SKY):
        idx = order[bounds[k]:bounds[k + 1]]
        if len(idx) == 0:
            continue
        rows, cols = np.divmod(idx, t.shape[1])
        tt = t_f[idx]
        dist = tt * dn[cols]
        if k == sc.KIND_GROUND:
            s, l = sc.ground_coords(scene, origin, d, cols, tt)
            fp = np.sqrt(dist / camera.fx * dist * tt / (cz * camera.fy))
            out_f[idx] = look.ground.sample(s, route.half_width_left_m - l, fp)
        elif k == sc.KIND_FACADE:
            side = hits.facade_side[cols]
            z = cz + tt * dz_r[rows]
            fp = dist / camera.fx / np.sqrt(np.maximum(hits.facade_cos[cols], 0.05))
            y = FACADE_TEX_HEIGHT_M - z
            for sd in (0, 1):
                m = side == sd
                if np.any(m):
                    out_f[idx[m]] = look.facades[sd].sample(hits.facade_coord[cols[m]], y[m], fp[m])
        elif k == sc.KIND_WALL:
            side = hits.facade_side[cols]
            z = cz + tt * dz_r[rows]
            lat = hits.facade_coord[cols]
            x = np.where(side == 0, lat + route.half_width_right_m, route.half_width_left_m - lat)
            fp = dist / camera.fx
            for sd in (0, 1):
                m = side == sd
                if np.any(m):
                    out_f[idx[m]] = look.walls[sd].sample(x[m], FACADE_TEX_HEIGHT_M - z[m], fp[m])
        elif k in (sc.KIND_BOX, sc.KIND_ROOF) and look.cars is not None:
            lay = layer_f[idx]
            oid = hits.obj_id[lay, cols]
            fp = dist / camera.fx
            if k == sc.KIND_BOX:
                face = hits.obj_face[lay, cols].astype(np.int64)
                z = cz + tt * dz_r[rows]
                org = look.car_origins[oid, face]
                x = org[:, 0] * CAR_TEXEL_M + hits.obj_coord[lay, cols]
                y = org[:, 1] * CAR_TEXEL_M + (objects.box_height[oid] - z)
            else:
                p = origin[None, :] + tt[:, None] * d[cols]
                rel = p - objects.box_center[oid]
                hd = objects.box_heading[oid]
                lx = rel[:, 0] * np.cos(hd) + rel[:, 1] * np.sin(hd)
                ly = -rel[:, 0] * np.sin(hd) + rel[:, 1] * np.cos(hd)
                org = look.car_origins[oid, 4]
                x = org[:, 0] * CAR_TEXEL_M + (lx + objects.box_half_length[oid])
                y = org[:, 1] * CAR_TEXEL_M + (objects.box_half_width[oid] - ly)
            out_f[idx] = look.cars.sample(x, y, fp)
        elif k == sc.KIND_CYL:
            lay = layer_f[idx]
            oid = hits.obj_id[lay, cols] - objects.num_boxes
            z = cz + tt * dz_r[rows]
            ang = hits.obj_coord[lay, cols] / objects.cyl_radius[oid]
            alb = objects.cyl_style[oid, 1] * (0.8 + 0.2 * np.cos(ang))
            alb = np.where((z % 1.3) < 0.05, alb * 0.6, alb)
            val = alb * look.lighting.ambient * 1.2
            lamp_head = (objects.cyl_style[oid, 0] == 0) & (z > objects.cyl_height[oid] - 0.45)
            val = np.where(lamp_head, val + 260.0 * look.lighting.lamps, val)
            out_f[idx] = val
        elif k == sc.KIND_SKY:
            az = np.arctan2(d[cols, 1], d[cols, 0])
            el = np.arctan2(dz_r[rows], dn[cols])
            out_f[idx] = look.sky.sample((np.degrees(az) + 180.0) * 2.0, (90.0 - np.degrees(el)) * 2.0, 1.0)
    return out, t


GLARE_PEAK = 2100.0      # veiling glare at the source (grey levels before clipping)
GLARE_CORE_DEG = 10.0    # half-width of its 1 / (1 + (angle / core)^2) fall-off: saturated out to ~22 deg
GLARE_EXPOSURE = 0.7     # auto exposure closes down when the camera looks into the glare


def glare(plan: SessionPlan, frame_index: int, enu_from_cam: np.ndarray, camera: PinholeCamera) -> np.ndarray | None:
    """(H, W) float32 veiling glare (grey levels, added after the camera gain) of a frame, or None.

    A bright source at infinity in direction ``plan.glare_dir_enu`` (see synth_scene._glare):
    a Lorentzian halo of the angle to it, saturated within about 20 degrees, plus a faint
    horizontal flare streak through it, as a windscreen and lens scatter a low sun.
    """
    if plan.glare_active is None or not plan.glare_active[frame_index]:
        return None
    g_cam = enu_from_cam[:3, :3].T @ np.asarray(plan.glare_dir_enu, np.float64)
    u = ((np.arange(camera.width) - camera.cx) / camera.fx)[None, :]
    v = ((np.arange(camera.height) - camera.cy) / camera.fy)[:, None]
    cos_a = (u * g_cam[0] + v * g_cam[1] + g_cam[2]) / np.sqrt(u * u + v * v + 1.0)
    ang = np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0)))
    halo = GLARE_PEAK / (1.0 + (ang / GLARE_CORE_DEG) ** 2)
    out = halo
    if g_cam[2] > 1e-6:  # the streak runs through the source's image row
        row = camera.cy + camera.fy * g_cam[1] / g_cam[2]
        col = camera.cx + camera.fx * g_cam[0] / g_cam[2]
        dv = np.arange(camera.height)[:, None] - row
        du = np.arange(camera.width)[None, :] - col
        out = halo + 220.0 * np.exp(-(dv / 4.0) ** 2) * np.exp(-np.abs(du) / 260.0)
    return out.astype(np.float32)


def render_image(scene: Scene, plan: SessionPlan, look: SessionLook, frame_index: int,
                 camera_name: str = "cam0", noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The mono8 image (H, W) of one frame of a session and the z-depth (H, W) float32 behind it."""
    rig = sc.rig()
    enu_from_cam0 = plan.enu_from_cam0[frame_index]
    if camera_name == "cam0":
        pose, camera = enu_from_cam0, rig.cam0
    elif camera_name == "cam1":
        pose, camera = enu_from_cam0 @ np.linalg.inv(rig.cam1_from_cam0), rig.cam1
    else:
        raise sc.SynthError(f"camera {camera_name!r} is not 'cam0' or 'cam1'")
    rad, depth = _radiance(scene, plan, look, pose, camera, frame_index)
    light = look.lighting
    if light.headlights > 0:  # multiplies what the static light lit, falls off with depth
        u = ((np.arange(camera.width) - camera.cx) / camera.fx)[None, :]
        vrow = ((np.arange(camera.height) - camera.cy) / camera.fy)[:, None]
        with np.errstate(invalid="ignore"):
            beam = np.exp(-(u / 0.42) ** 2) * np.exp(-(np.maximum(-vrow, 0) / 0.12) ** 2)
            boost = light.headlights * beam / (1.0 + (depth / 11.0) ** 2)
        rad = rad * (1.0 + np.where(np.isfinite(depth), boost, 0.0)).astype(np.float32)
    mask, hood = look.hood[camera_name]
    rad = np.where(mask, hood, rad)
    frame_rng = rng_stream(scene.config.seed, _R_NOISE, plan.index, frame_index, 0 if camera_name == "cam0" else 1)
    exposure = exposure_drift(scene, plan, frame_index)
    img = rad * (light.gain * exposure) * look.vignette
    veil = glare(plan, frame_index, pose, camera)
    if veil is not None:
        img = img + veil
    if light.flakes:
        n = light.flakes
        ys, xs = frame_rng.integers(0, camera.height, n), frame_rng.integers(0, camera.width, n)
        rr = frame_rng.integers(1, 3, n)
        flakes = np.zeros_like(img)
        for x, y, r in zip(xs, ys, rr):
            cv2.circle(flakes, (int(x), int(y)), int(r), 1.0, -1, cv2.LINE_AA)
        img = img * (1 - 0.8 * flakes) + 240.0 * 0.8 * flakes
    if noise:
        sigma = np.sqrt(light.read_noise ** 2 + light.shot_noise * np.maximum(img, 0.0))
        off = int(frame_rng.integers(0, look.noise_bank.size - img.size))
        img = img + sigma * look.noise_bank[off:off + img.size].reshape(img.shape)
        img = img + look.hot_pixels
    # Gamma through a 1/16-level lookup table (exact to well under one grey level).
    lut = np.round(255.0 * (np.arange(4097) / 4096.0) ** (1.0 / light.gamma)).astype(np.uint8)
    return lut[np.round(np.clip(img, 0.0, 255.0) * (4096.0 / 255.0)).astype(np.int32)], depth


def exposure_drift(scene: Scene, plan: SessionPlan, frame_index: int) -> float:
    """Relative exposure of a frame (auto exposure adapting slowly, +-6 %; GLARE_EXPOSURE in glare)."""
    ph = rng_stream(scene.config.seed, _R_NOISE, plan.index, 77).uniform(0, 2 * np.pi, 2)
    t = frame_index / scene.config.frame_rate_hz
    e = 1.0 + 0.04 * math.sin(2 * np.pi * t / 9.0 + ph[0]) + 0.02 * math.sin(2 * np.pi * t / 3.1 + ph[1])
    if plan.glare_active is not None and plan.glare_active[frame_index]:
        e *= GLARE_EXPOSURE
    return float(e)
