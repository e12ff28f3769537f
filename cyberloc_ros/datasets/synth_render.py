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

The drive family adds, per condition (LIGHTING: low-sun, rain, fog, winter, night-traffic) and
in its camera: brick in three bonds, glass curtain walls that mirror the street
(:func:`_glass_reflections`), plain plaster, hedges and low walls; cobblestone and concrete
stretches, tram rails, grass verges; a wet road that mirrors the street (:func:`_wet_road`),
rain streaks, drops on the windscreen and the wiper; fog by distance (Koschmieder); falling snow
streaked by the speed; a low sun's glare and lens ghosts; oncoming headlights and bloom; motion
blur from the speed and turn during the exposure; auto-exposure steps; a sensor column pattern
and row banding. Random draws of these use their own streams, so the street family's images are
unchanged.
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
_R_DRIVE_LOOK, _R_DRIVE_GROUND, _R_WEATHER, _R_AE = 107, 108, 109, 110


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
    vignette: float = 0.22
    # Weather and camera effects of the drive family's conditions (off in the street family's five).
    fog_visibility_m: float = 0.0  # distance at which fog leaves 1/e of a surface's contrast (0: clear air)
    fog_airlight: float = 0.0      # radiance of the fog itself (what a distant surface fades to)
    wet: float = 0.0               # road wetness: darker asphalt that mirrors the street (0..1)
    rain_streaks: int = 0          # falling drops caught in one exposure
    droplets_per_s: float = 0.0    # drops landing on the windscreen in front of each camera
    snowfall: int = 0              # flakes between the camera and ~12 m, streaked by the car's speed
    sun_flare: float = 0.0         # veiling glare at a low sun standing in the open sky (grey levels)
    bloom: float = 0.0             # halo around light sources
    oncoming_per_10s: float = 0.0  # oncoming cars whose headlights shine into the camera
    column_noise: float = 0.0      # fixed pattern: a grey-level offset per sensor column
    row_noise: float = 0.0         # per-frame offset per row (read-out banding)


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
    # The drive family's conditions.
    "low-sun": Lighting(ambient=0.36, sun=1.0, sky_horizon=205, sky_zenith=140, clouds=22, gain=1.15,
                        read_noise=1.2, shot_noise=0.07, exposure_ms=0.3, vignette=0.32, sun_flare=1600.0),
    "rain": Lighting(ambient=0.6, sky_horizon=178, sky_zenith=150, clouds=16, gain=1.3, read_noise=2.0,
                     shot_noise=0.12, exposure_ms=3.0, vignette=0.3, fog_visibility_m=450.0, fog_airlight=150.0,
                     wet=0.9, rain_streaks=90, droplets_per_s=28.0),
    "fog": Lighting(ambient=0.86, sky_horizon=214, sky_zenith=206, clouds=4, gain=1.05, read_noise=1.4,
                    shot_noise=0.09, exposure_ms=2.2, vignette=0.28, fog_visibility_m=120.0, fog_airlight=200.0),
    "winter": Lighting(ambient=0.86, sky_horizon=222, sky_zenith=208, clouds=8, gain=0.95, read_noise=1.6,
                       shot_noise=0.09, exposure_ms=1.2, snow=True, vignette=0.3, fog_visibility_m=240.0,
                       fog_airlight=212.0, snowfall=420),
    "night-traffic": Lighting(ambient=0.03, sky_horizon=14, sky_zenith=4, clouds=3, lit_windows=0.35, lamps=0.42,
                              headlights=1.7, gain=1.6, gamma=1.3, read_noise=4.5, shot_noise=0.45,
                              exposure_ms=16.0, emission=0.55, vignette=0.38, bloom=0.5, oncoming_per_10s=3.0,
                              column_noise=2.5, row_noise=1.5),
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
        _plinth_snow(cv, x0, x1, sess)
        cv.fill(x0, top - 0.35, x1, top - 0.25, 236.0)


def _plinth_snow(cv: _Canvas, x0: float, x1: float, sess: np.random.Generator) -> None:
    """Snow piled against the foot of a wall, 0.15-0.55 m high with a wavy edge."""
    v = cv.view(x0, 0.0, x1, 0.9)
    if v.size:
        h = v.shape[0]
        edge = (0.35 + 0.2 * _noise((1, v.shape[1]), 20.0, sess)[0]) / cv.texel
        rows = (h - np.arange(h))[:, None]
        snow = rows < edge[None, :]
        v[...] = np.where(snow, 228.0 + 6.0 * sess.standard_normal(v.shape).astype(np.float32), v)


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


@dataclass
class _Street:
    """The street surface being built: the albedo image and its coordinates (rows l, columns s)."""

    img: np.ndarray
    l: np.ndarray      # (h, 1) lateral offset of each row (m)
    s: np.ndarray      # (1, w) arc length of each column (m)
    road: np.ndarray   # (h, 1) bool: the carriageway
    paver: np.ndarray  # (h, w) the sidewalk's paving
    wl: float
    wr: float

    def px(self, sv: float, lv: float) -> tuple[int, int]:
        """Texel (column, row) of route coordinates (s, l)."""
        return int(round(sv / TEXEL_M)), int(round((self.wl - lv) / TEXEL_M))


def _street_surface(route: sc.Route, rng: np.random.Generator) -> _Street:
    """Asphalt, sidewalk pavers, curbs and gutters."""
    wl, wr = route.half_width_left_m, route.half_width_right_m
    h = int(math.ceil((wl + wr) / TEXEL_M)) + 2
    w = int(math.ceil((route.length_m + 1.0) / TEXEL_M))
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
    return _Street(img=tex.astype(np.float32), l=l, s=s, road=road, paver=paver, wl=wl, wr=wr)


def _street_wear(st: _Street, route: sc.Route, rng: np.random.Generator) -> None:
    """Patches, cracks and manholes."""
    img, px = st.img, st.px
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


def _street_markings(st: _Street, route: sc.Route, rng: np.random.Generator) -> None:
    """Lane markings: centre dashes (3 m / 6 m), edge lines, zebra crossings with stop lines."""
    img, px, w = st.img, st.px, st.img.shape[1]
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


def _car_occlusion(st: _Street, route: sc.Route, plan: SessionPlan) -> np.ndarray:
    """Parked cars' contact shadows (they move with the cars, per session)."""
    objs = plan.objects
    occlusion = np.ones(st.img.shape, np.float32)
    if objs.num_boxes:
        cs, cl = route.locate(objs.box_center)
        for s_c, l_c, a, b in zip(cs, cl, objs.box_half_length, objs.box_half_width):
            p0, p1 = st.px(s_c - a - 0.1, l_c + b + 0.1), st.px(s_c + a + 0.1, l_c - b - 0.1)
            cv2.rectangle(occlusion, p0, p1, 0.35, -1)
        occlusion = cv2.GaussianBlur(occlusion, (0, 0), 0.25 / TEXEL_M)
    return occlusion


def _street_snow(st: _Street, route: sc.Route, srng: np.random.Generator) -> None:
    """Snow cover with slushy wheel tracks in both lanes, a trodden path and footprints on the sidewalks."""
    img, px, l, wl = st.img, st.px, st.l, st.wl
    h, w = img.shape
    al = np.abs(l)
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
    img = np.where(path, 0.5 * img + 0.5 * (st.paver * 0.8 + 30), img)
    for _ in range(int(route.length_m * 3)):
        c = px(srng.uniform(0, route.length_m), srng.uniform(sc.ROAD_HALF_M, wl) * srng.choice([-1, 1]))
        cv2.ellipse(img, c, (4, 2), float(srng.uniform(0, 180)), 0, 360, 185.0, -1)
    st.img = img


def _street_light(st: _Street, scene: Scene, plan: SessionPlan, light: Lighting,
                  occlusion: np.ndarray) -> Texture:
    """Static light on the street: ambient, sun with the buildings' shadows, lamp pools; the radiance texture."""
    route = scene.route
    wl, wr = st.wl, st.wr
    h, w = st.img.shape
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
    return Texture(np.clip(st.img, 0, 255) * illum, TEXEL_M)


def _ground_texture(scene: Scene, plan: SessionPlan, light: Lighting) -> Texture:
    """Radiance texture of the street surface (columns: s, rows: l from the left facade)."""
    route, cfg = scene.route, scene.config
    rng = rng_stream(cfg.seed, _R_GROUND)
    st = _street_surface(route, rng)
    _street_wear(st, route, rng)
    _street_markings(st, route, rng)
    occlusion = _car_occlusion(st, route, plan)
    srng = rng_stream(cfg.seed, _R_GROUND, 1000 + plan.index)
    if plan.hard_stretch_s_m is not None:  # road works: fresh asphalt, temporary markings
        img, px = st.img, st.px
        c0, c1 = px(plan.hard_stretch_s_m[0], 0)[0], px(plan.hard_stretch_s_m[1], 0)[0]
        sub = img[:, c0:c1]
        fresh = 48.0 + 5.0 * _noise(sub.shape, 30.0, srng) + srng.normal(0, 7.0, sub.shape).astype(np.float32)
        sub[...] = np.where(st.road[:, :1], fresh, sub)
        for s0 in np.arange(plan.hard_stretch_s_m[0], plan.hard_stretch_s_m[1], 4.0):
            p0, p1 = px(s0, srng.uniform(-1.0, 1.0)), px(s0 + 2.0, srng.uniform(-1.0, 1.0) - 0.15)
            cv2.rectangle(img, p0, p1, 230.0, -1)
    if light.snow:
        _street_snow(st, route, srng)
    return _street_light(st, scene, plan, light, occlusion)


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


# ----------------------------------------------------------------------------- drive family: facades


def _brick_wall(cv: _Canvas, rng: np.random.Generator, base: float, x0: float, x1: float, z0: float, z1: float,
                bond: int) -> None:
    """Brick in running (0), Flemish (1) or English (2) bond: 65 mm courses, a shade per brick, light mortar."""
    v = cv.view(x0, z0, x1, z1)
    if not v.size:
        return
    h, w = v.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * cv.texel
    course = 0.075
    row = np.floor(yy / course)
    if bond == 1:  # stretcher (0.24 m) and header (0.115 m) alternate in every course
        xs = xx + 0.18 * (row % 2)
        xm = xs % 0.36
        col = np.floor(xs / 0.36) * 2 + (xm >= 0.24)
        joint_x = (xm < 0.012) | ((xm >= 0.24) & (xm < 0.252))
    elif bond == 2:  # a course of stretchers, a course of headers
        length = np.where(row % 2 == 0, 0.24, 0.12)
        xs = xx + 0.06 * (row % 2)
        col = np.floor(xs / length)
        joint_x = (xs % length) < 0.012
    else:
        xs = xx + 0.12 * (row % 2)
        col = np.floor(xs / 0.24)
        joint_x = (xs % 0.24) < 0.012
    jitter = ((np.sin(row * 12.9898 + col * 78.233) * 43758.5453) % 1.0 - 0.5) * rng.uniform(30.0, 60.0)
    mortar = ((yy % course) < 0.012) | joint_x
    tex = base + jitter + 6.0 * _noise((h, w), 40.0, rng) + 3.0 * _noise((h, w), 4.0, rng)
    v[...] = np.where(mortar, base + rng.uniform(35.0, 70.0), tex) + rng.normal(0.0, 3.0, (h, w)).astype(np.float32)


def _brick_building(cv: _Canvas, x0: float, x1: float, height: float, layout: np.random.Generator,
                    look: np.random.Generator, ground: np.random.Generator, sess: np.random.Generator,
                    light: Lighting) -> None:
    """A brick block: one of three bonds, white or dark frames, soldier-course lintels, shop or doors below."""
    top = min(height, cv.top)
    base = look.uniform(55.0, 125.0)
    _brick_wall(cv, look, base, x0, x1, 0.0, top, int(layout.integers(3)))
    cv.fill(x0, top, x1, cv.top, base * 0.9)
    cv.fill(x0, top - 0.3, x1, top, base + 60.0)  # coping
    g = layout.uniform(3.4, 4.2)
    floor_h = layout.uniform(3.0, 3.5)
    bay = layout.uniform(2.0, 3.0)
    n_bays = max(1, int((x1 - x0 - 0.6) / bay))
    margin = (x1 - x0 - n_bays * bay) / 2
    ww = layout.uniform(0.85, min(1.3, bay - 0.5))
    wh = layout.uniform(1.4, min(1.9, floor_h - 0.9))
    frame_val = float(look.choice([look.uniform(200, 240), look.uniform(40, 80)]))
    style = int(layout.integers(4))
    for i in range(max(1, int((top - g - 0.7) / floor_h))):
        zw = g + i * floor_h + 0.8
        if zw + wh > top - 0.5:
            break
        for b in range(n_bays):
            wx = x0 + margin + b * bay + (bay - ww) / 2
            _window(cv, look, sess, wx, zw, ww, wh, frame_val, style, light.lit_windows, light.snow, False)
            cv.fill(wx - 0.12, zw + wh + 0.07, wx + ww + 0.12, zw + wh + 0.3, base - 30.0)  # soldier course
    if ground.random() < 0.5:
        _shop_front(cv, ground, sess, x0, x1, g, light.lit_windows)
    else:
        for b in range(n_bays):
            bx = x0 + margin + b * bay
            if ground.random() < 0.3:
                cv.fill(bx + bay / 2 - 0.55, 0.0, bx + bay / 2 + 0.55, 2.4, ground.uniform(25, 90))
            else:
                _window(cv, look, sess, bx + (bay - ww) / 2, 1.0, ww, min(wh, g - 1.5), frame_val, style,
                        light.lit_windows, light.snow, False)
    if light.snow:
        _plinth_snow(cv, x0, x1, sess)


def _glass_building(cv: _Canvas, gloss: np.ndarray, x0: float, x1: float, height: float,
                    layout: np.random.Generator, look: np.random.Generator, ground: np.random.Generator,
                    sess: np.random.Generator, light: Lighting) -> None:
    """A glass curtain wall: a regular grid of panels and mullions, floor spandrels, a lobby; `gloss` gets
    the reflectance (glass mirrors the street, see _glass_reflections), office lights at night."""
    top = min(height, cv.top)
    panel = layout.uniform(1.3, 1.9)
    floor_h = layout.uniform(3.3, 4.0)
    lobby = layout.uniform(3.8, 5.0)
    spandrel = layout.uniform(0.6, 1.1)
    glass_spandrel = layout.random() < 0.5
    mull = layout.uniform(0.05, 0.1)
    mull_val = look.uniform(60.0, 160.0)
    tint = look.uniform(25.0, 60.0)
    r0, r1, c0, c1 = cv.r(top), cv.r(0.0), cv.c(x0), cv.c(x1)
    v, gv = cv.albedo[r0:r1, c0:c1], gloss[r0:r1, c0:c1]
    h, w = v.shape
    if not v.size:
        return
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) * cv.texel
    zz = top - yy
    pcol = np.floor(xx / panel)
    floor = np.floor(np.maximum(zz - lobby, 0.0) / floor_h)
    panel_shade = ((np.sin(pcol * 3.7 + floor * 11.1) * 9137.77) % 1.0 - 0.5) * 16.0
    v[...] = tint + panel_shade + 10.0 * (1.0 - (zz - lobby - floor * floor_h) / floor_h)
    gv[...] = 0.85
    in_band = (zz > lobby) & (((zz - lobby) % floor_h) < spandrel)
    v[...] = np.where(in_band, look.uniform(40.0, 200.0) if not glass_spandrel else tint * 0.7, v)
    gv[...] = np.where(in_band, 0.4 if glass_spandrel else 0.05, gv)
    frame = ((xx % panel) < mull) | (np.abs(((zz - lobby) % floor_h) - spandrel) < 0.5 * mull)
    v[...] = np.where(frame, mull_val, v)
    gv[...] = np.where(frame, 0.05, gv)
    # Blinds behind some panels (per session), lit offices at night.
    n_floors = max(1, int((top - lobby) / floor_h) + 1)
    n_cols = max(1, int(w * cv.texel / panel) + 1)
    blinds = sess.random((n_floors, n_cols)) < 0.25
    lit = sess.random((n_floors, n_cols)) < light.lit_windows
    fi, ci = np.clip(floor.astype(np.int64), 0, n_floors - 1), np.clip(pcol.astype(np.int64), 0, n_cols - 1)
    glass = ~frame & ~in_band & (zz > lobby)
    down = glass & blinds[fi, ci] & (((zz - lobby) % floor_h) > floor_h * sess.uniform(0.3, 0.8))
    v[...] = np.where(down, 110.0 + 20.0 * ((yy / 0.04).astype(np.int64) % 2), v)
    gv[...] = np.where(down, 0.45, gv)
    if light.lit_windows > 0:
        e = cv.emission[r0:r1, c0:c1]
        e[...] = np.where(glass & lit[fi, ci], sess.uniform(110.0, 190.0), e)
    # Lobby: tall glass, entrance doors, the company's name.
    cv.fill(x0, lobby - 0.35, x1, lobby, mull_val * 0.8)
    door = ground.uniform(x0 + 1.0, max(x0 + 1.1, x1 - 3.5))
    cv.fill(door, 0.0, door + 2.4, 2.6, 35.0)
    cv.fill(door + 1.18, 0.0, door + 1.22, 2.6, mull_val)
    word = _SHOP_WORDS[int(ground.integers(len(_SHOP_WORDS)))] + " " + str(int(ground.integers(1, 40)))
    cv.text(word, door + 2.6, lobby - 1.0, min(x1 - 0.2, door + 9.0), lobby - 0.4, 235.0, ground,
            emission=150.0 if light.lit_windows > 0 else 0.0)
    cv.fill(x0, top - 0.6, x1, top, mull_val * 0.7 + 40.0)  # parapet
    g = gloss[cv.r(top):cv.r(top - 0.6), c0:c1]
    g[...] = 0.0
    cv.fill(x0, top, x1, cv.top, mull_val * 0.7)
    if light.snow:
        _plinth_snow(cv, x0, x1, sess)
        gloss[cv.r(0.9):r1, c0:c1] *= 0.3


def _plaster_building(cv: _Canvas, x0: float, x1: float, height: float, layout: np.random.Generator,
                      look: np.random.Generator, ground: np.random.Generator, sess: np.random.Generator,
                      light: Lighting) -> None:
    """Smooth plaster, few windows far apart in deep reveals, garage doors or a mural: little texture."""
    top = min(height, cv.top)
    base = look.uniform(150.0, 225.0)
    v = cv.view(x0, 0.0, x1, top)
    if not v.size:
        return
    h, w = v.shape
    stain = np.clip(1.0 - (np.arange(h)[::-1] * cv.texel) / 1.2, 0.0, 1.0)[:, None]
    v[...] = base + 4.0 * _noise((h, w), 60.0, look) + _rng_noise(look, (h, w), 1.5) - 18.0 * stain
    cv.fill(x0, top, x1, cv.top, base * 0.85)
    cv.fill(x0, top - 0.25, x1, top, base - 35.0)
    floor_h = layout.uniform(2.9, 3.3)
    bay = layout.uniform(3.5, 5.0)
    n_bays = max(1, int((x1 - x0 - 0.6) / bay))
    margin = (x1 - x0 - n_bays * bay) / 2
    ww, wh = layout.uniform(1.0, 1.4), layout.uniform(1.3, 1.6)
    shutters = layout.random() < 0.4
    frame_val = float(look.uniform(180, 240))
    for i in range(max(1, int((top - 3.2) / floor_h))):
        zw = 3.2 + i * floor_h + 0.8
        if zw + wh > top - 0.4:
            break
        for b in range(n_bays):
            wx = x0 + margin + b * bay + (bay - ww) / 2
            cv.fill(wx - 0.12, zw - 0.12, wx + ww + 0.12, zw + wh + 0.12, base - 45.0)  # reveal
            _window(cv, look, sess, wx, zw, ww, wh, frame_val, 1, light.lit_windows, light.snow, shutters)
    for b in range(n_bays):
        bx = x0 + margin + b * bay
        if ground.random() < 0.45:  # a garage door: horizontal ribs
            g = cv.view(bx + 0.4, 0.0, bx + bay - 0.4, 2.3)
            if g.size:
                g[...] = ground.uniform(70, 190) + 18.0 * ((np.arange(g.shape[0]) // 4) % 2)[:, None]
        else:
            cv.fill(bx + bay / 2 - 0.5, 0.0, bx + bay / 2 + 0.5, 2.3, ground.uniform(30, 110))
    if ground.random() < 0.2:  # a painted mural
        _poster(cv, ground, x0 + 0.3, 0.6, min(6.0, x1 - x0 - 0.6), min(4.0, top - 1.0))
    if light.snow:
        _plinth_snow(cv, x0, x1, sess)


def _rng_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Per-texel N(0, sigma) noise as float32."""
    return rng.normal(0.0, sigma, shape).astype(np.float32)


def _hedge(cv: _Canvas, x0: float, x1: float, height: float, look: np.random.Generator,
           sess: np.random.Generator, light: Lighting) -> None:
    """A clipped hedge: leaves at three scales, dark gaps, its foot in shadow; snow on top in winter."""
    top = min(height, cv.top)
    cv.fill(x0, top, x1, cv.top, 70.0)  # never seen (the sky is above a hedge); keeps coarse levels dark
    v = cv.view(x0, 0.0, x1, top)
    if not v.size:
        return
    h, w = v.shape
    fine, mid, coarse = _noise((h, w), 2.5, look), _noise((h, w), 8.0, look), _noise((h, w), 40.0, look)
    leaf = 62.0 + 20.0 * mid + 12.0 * coarse + 26.0 * np.clip(fine, 0.0, 2.0) - 30.0 * (fine < -1.0)
    foot = np.clip((np.arange(h)[::-1] * cv.texel) / 0.5, 0.35, 1.0)[:, None]
    v[...] = leaf * foot
    if light.snow:
        cap = cv.view(x0, top - 0.14, x1, top)
        if cap.size:
            cap[...] = 225.0 + 8.0 * _noise(cap.shape, 6.0, sess)
        speck = sess.random((h, w)) < 0.04
        v[...] = np.where(speck, 215.0, v)


def _low_wall(cv: _Canvas, x0: float, x1: float, height: float, look: np.random.Generator,
              ground: np.random.Generator, sess: np.random.Generator, light: Lighting) -> None:
    """A low concrete or stone wall in front of an open lot: a coping stone, posts, graffiti."""
    top = min(height, cv.top)
    cv.fill(x0, top, x1, cv.top, 120.0)
    _wall(cv, look, int(look.choice([2, 3])), look.uniform(110.0, 180.0), x0, x1, 0.0, top)
    cv.fill(x0, top - 0.08, x1, top, look.uniform(170.0, 220.0))
    for px_ in np.arange(x0 + look.uniform(0.5, 2.5), x1, look.uniform(2.5, 5.0)):
        cv.fill(px_, 0.0, px_ + 0.12, top, look.uniform(60.0, 120.0))
    v = cv.view(x0, 0.0, x1, top)
    if ground.random() < 0.5 and v.size > 500:
        for _ in range(int(ground.integers(2, 6))):
            pts = np.stack([ground.uniform(0, v.shape[1], 6), ground.uniform(0, v.shape[0], 6)], 1).astype(np.int32)
            cv2.polylines(v, [pts], False, float(ground.uniform(0, 255)), int(ground.integers(2, 5)), cv2.LINE_AA)
    if light.snow:
        cap = cv.view(x0, top - 0.1, x1, top)
        if cap.size:
            cap[...] = 230.0
        _plinth_snow(cv, x0, x1, sess)


def _drive_facade_texture(scene: Scene, plan: SessionPlan, light: Lighting,
                          side: int) -> tuple[Texture, Texture | None]:
    """Radiance and glass reflectance textures of one facade side of the drive family (columns s, rows height)."""
    route, cfg = scene.route, scene.config
    cv = _Canvas(route.length_m + 1.0, FACADE_TEX_HEIGHT_M, TEXEL_M)
    gloss = np.zeros_like(cv.albedo)
    starts, heights, kinds = scene.building_s0[side], scene.building_height[side], scene.building_kind[side]
    ends = np.append(starts[1:], route.length_m + 30.0)
    sess_seed = (cfg.seed, _R_LOOK, plan.index, side)
    for b, (a, e, hgt, kind) in enumerate(zip(starts, ends, heights, kinds)):
        a0, e0 = max(a, 0.0), min(e, route.length_m + 1.0)
        if e0 <= a0:
            continue
        sub = _Canvas(e - a, FACADE_TEX_HEIGHT_M, TEXEL_M)
        sub_gloss = np.zeros_like(sub.albedo)
        key = (cfg.seed, _R_BUILDING, side, b)
        change = rng_stream(*sess_seed, b, 0).random(2)
        look = rng_stream(*key, 1, plan.index) if change[0] < 0.06 else rng_stream(*key, 1)
        gseed = rng_stream(*key, 2, plan.index) if change[1] < 0.22 else rng_stream(*key, 2)
        layout, sess = rng_stream(*key, 0), rng_stream(*sess_seed, b, 1)
        length = e - a
        if kind == sc.BLOCK_BRICK:
            _brick_building(sub, 0.0, length, float(hgt), layout, look, gseed, sess, light)
        elif kind == sc.BLOCK_GLASS:
            _glass_building(sub, sub_gloss, 0.0, length, float(hgt), layout, look, gseed, sess, light)
        elif kind == sc.BLOCK_PLASTER:
            _plaster_building(sub, 0.0, length, float(hgt), layout, look, gseed, sess, light)
        elif kind == sc.BLOCK_HEDGE:
            _hedge(sub, 0.0, length, float(hgt), look, sess, light)
        elif kind == sc.BLOCK_OPEN:
            _low_wall(sub, 0.0, length, float(hgt), look, gseed, sess, light)
        else:
            _building(sub, 0.0, length, float(hgt), layout, look, gseed, sess, light)
        alb, emi, glo = sub.albedo, sub.emission, sub_gloss
        if side == 1:  # the right facade is seen with s decreasing to the right: mirror so text reads
            alb, emi, glo = alb[:, ::-1], emi[:, ::-1], glo[:, ::-1]
        c_from = cv.c(a0)
        k0 = int(round((a0 - a) / TEXEL_M))
        n = min(cv.w - c_from, alb.shape[1] - k0)
        cv.albedo[:, c_from:c_from + n] = alb[:, k0:k0 + n]
        cv.emission[:, c_from:c_from + n] = emi[:, k0:k0 + n]
        gloss[:, c_from:c_from + n] = glo[:, k0:k0 + n]
    step = 8
    s = (np.arange(0, cv.w, step) + 0.5) * TEXEL_M
    z = cv.top - (np.arange(0, cv.h, step) + 0.5) * TEXEL_M
    illum = cv2.resize(_facade_lighting(scene, plan, light, side, s, z), (cv.w, cv.h), interpolation=cv2.INTER_LINEAR)
    radiance = Texture(np.clip(cv.albedo, 0, 255) * illum + light.emission * cv.emission, TEXEL_M)
    return radiance, (Texture(gloss * 255.0, TEXEL_M) if np.any(gloss > 0) else None)


# ----------------------------------------------------------------------------- drive family: ground, sky


def _drive_road_materials(st: _Street, scene: Scene, rng: np.random.Generator) -> None:
    """Stretches of cobblestone setts or concrete slabs between the asphalt, tram rails on wide roads and
    grass verges in front of parks and open lots."""
    route = scene.route
    wide = route.half_width_left_m >= sc.WIDE_STREET_HALF_WIDTH_M
    img, l, road = st.img, st.l, st.road
    p_mat = (0.6, 0.1, 0.3) if wide else (0.5, 0.35, 0.15)
    s0 = rng.uniform(0.0, 30.0)
    while s0 < route.length_m:
        seg = rng.uniform(35.0, 110.0)
        mat = int(rng.choice(3, p=p_mat))
        c0, c1 = st.px(s0, 0.0)[0], min(st.px(s0 + seg, 0.0)[0], img.shape[1])
        s0 += seg
        if c1 <= c0 or mat == 0:
            continue
        ss = st.s[:, c0:c1]
        sub = img[:, c0:c1]
        if mat == 1:  # setts 0.10 m across, 0.14 m along, rows staggered
            r = np.floor((l + 20.0) / 0.10)
            xs = ss + 0.07 * (r % 2)
            c = np.floor(xs / 0.14)
            shade = ((np.sin(r * 12.9898 + c * 78.233) * 43758.5453) % 1.0 - 0.5) * 56.0
            joint = (((l + 20.0) % 0.10) < 0.016) | ((xs % 0.14) < 0.016)
            val = np.where(joint, 50.0, 104.0 + shade) + 6.0 * _noise(sub.shape, 50.0, rng)
        else:  # concrete slabs, a joint every 4.5 m and along the lane lines; stains
            joint = ((ss % 4.5) < 0.03) | (np.abs(np.abs(l) - sc.LANE_EDGE_M) < 0.02) | (np.abs(l) < 0.02)
            val = np.where(joint, 70.0, 128.0 + 7.0 * _noise(sub.shape, 30.0, rng)
                           - 14.0 * np.clip(_noise(sub.shape, 80.0, rng), 0.0, 2.0))
        sub[...] = np.where(road, val + rng.normal(0.0, 4.0, sub.shape).astype(np.float32), sub)
    if wide:  # tram rails in the left lane: a dark groove beside a bright head, both rails
        for rail in (-sc.RIGHT_LANE_L_M - 0.72, -sc.RIGHT_LANE_L_M + 0.72):
            groove = np.abs(l - rail) < 0.02
            head = np.abs(l - (rail + 0.045)) < 0.018
            img[...] = np.where(groove, 35.0, np.where(head, 195.0, img))
    kinds, starts = scene.building_kind, scene.building_s0
    for side, sign in ((0, 1.0), (1, -1.0)):
        ends = np.append(starts[side][1:], route.length_m)
        for a, e, k in zip(starts[side], ends, kinds[side]):
            if k not in sc.OPEN_BLOCKS:
                continue
            c0, c1 = st.px(max(a, 0.0), 0.0)[0], min(st.px(e, 0.0)[0], img.shape[1])
            if c1 <= c0:
                continue
            verge = (sign * l > sc.ROAD_HALF_M + 1.6)
            sub = img[:, c0:c1]
            grass = 78.0 + 16.0 * _noise(sub.shape, 3.0, rng) + 10.0 * _noise(sub.shape, 25.0, rng)
            sub[...] = np.where(verge, grass, sub)


def _drive_ground_texture(scene: Scene, plan: SessionPlan, light: Lighting) -> Texture:
    """Radiance texture of the drive family's street (the street family's, plus its road materials)."""
    route, cfg = scene.route, scene.config
    rng = rng_stream(cfg.seed, _R_GROUND)
    st = _street_surface(route, rng)
    _drive_road_materials(st, scene, rng_stream(cfg.seed, _R_DRIVE_GROUND))
    _street_wear(st, route, rng)
    _street_markings(st, route, rng)
    occlusion = _car_occlusion(st, route, plan)
    if light.snow:
        _street_snow(st, route, rng_stream(cfg.seed, _R_GROUND, 1000 + plan.index))
    return _street_light(st, scene, plan, light, occlusion)


WET_TEXEL_M = 0.1


def _wet_texture(scene: Scene, plan: SessionPlan, light: Lighting) -> Texture:
    """Wetness (0..255) of the street: wet asphalt, wetter wheel ruts and gutters, puddles; drier sidewalks."""
    route = scene.route
    wl, wr = route.half_width_left_m, route.half_width_right_m
    h = int(math.ceil((wl + wr) / WET_TEXEL_M)) + 2
    w = int(math.ceil((route.length_m + 1.0) / WET_TEXEL_M))
    rng = rng_stream(scene.config.seed, _R_DRIVE_GROUND, 2000 + plan.index)
    l = (wl - (np.arange(h) + 0.5) * WET_TEXEL_M).astype(np.float32)[:, None]
    road = np.abs(l) < sc.ROAD_HALF_M
    wet = np.where(road, 0.45 + 0.1 * _noise((h, w), 30.0, rng), 0.25 + 0.05 * _noise((h, w), 20.0, rng))
    for lane in (sc.RIGHT_LANE_L_M, -sc.RIGHT_LANE_L_M):
        for off in (-0.8, 0.8):
            wet = wet + 0.25 * np.exp(-((l - lane - off) / 0.25) ** 2)
    puddle = _noise((h, w), 25.0, rng) + 0.5 * _noise((h, w), 8.0, rng)
    wet = np.maximum(wet, np.clip((puddle - 1.1) * 3.0, 0.0, 1.0) * (road | (np.abs(l) > sc.ROAD_HALF_M + 0.2)))
    gutter = (np.abs(l) >= sc.ROAD_HALF_M - 0.4) & (np.abs(l) < sc.ROAD_HALF_M)
    wet = np.where(gutter, 0.9, wet)
    return Texture(np.clip(wet * light.wet, 0.0, 1.0) * 255.0, WET_TEXEL_M, levels=4)


def _drive_sky_texture(scene: Scene, plan: SessionPlan, light: Lighting) -> Texture:
    """The sky panorama (as _sky_texture) with the glow around a low sun."""
    rng = rng_stream(scene.config.seed, _R_SKY, plan.index)
    w, h = 721, 181
    el = np.linspace(90, 0, h, dtype=np.float32)[:, None] / 90.0
    base = light.sky_zenith + (light.sky_horizon - light.sky_zenith) * (1 - el) ** 2
    clouds = np.clip(_noise((h, w), 18.0, rng) + 0.4 * _noise((h, w), 5.0, rng), -0.3, 2.0)
    img = base + light.clouds * clouds
    if plan.condition in sc.LOW_SUN_CONDITIONS:
        az = np.radians(np.linspace(-180.0, 180.0, w))[None, :]
        elr = np.radians(np.linspace(90.0, 0.0, h))[:, None]
        cos_a = (np.sin(elr) * math.sin(plan.sun_elevation_rad)
                 + np.cos(elr) * math.cos(plan.sun_elevation_rad) * np.cos(az - plan.sun_azimuth_rad))
        ang = np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0)))
        img = img + 70.0 * np.exp(-0.5 * (ang / 15.0) ** 2) + 25.0 * np.exp(-0.5 * (ang / 45.0) ** 2)
    img[:, -1] = img[:, 0]
    return Texture(img, 1.0, levels=1)


def _windscreen_drops(plan: SessionPlan, light: Lighting, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Rain drops landing on the windscreen in front of each camera, and the wiper that clears them."""
    span = (int(plan.frame_ns[-1]) - int(plan.frame_ns[0])) / 1e9 + 1.0
    out: dict[str, np.ndarray] = {"wiper": np.array([rng.uniform(1.4, 2.2), 0.0])}
    out["wiper"][1] = rng.uniform(0.0, out["wiper"][0])
    for cam in ("cam0", "cam1"):
        n = int(rng.poisson(light.droplets_per_s * span))
        out[cam] = np.stack([rng.uniform(-1.0, span, n), rng.uniform(0, sc.IMAGE_WIDTH, n),
                             rng.uniform(0, 0.92 * sc.IMAGE_HEIGHT, n), 2.5 + 10.0 * rng.beta(1.5, 4.0, n)], axis=1)
    return out


def _oncoming_cars(plan: SessionPlan, light: Lighting, rng: np.random.Generator) -> np.ndarray:
    """(K, 3): when each oncoming car is 70 m ahead (s), its closing speed (m/s) and lateral offset (m)."""
    span = (int(plan.frame_ns[-1]) - int(plan.frame_ns[0])) / 1e9
    n = int(rng.poisson(light.oncoming_per_10s * (span + 4.0) / 10.0))
    mean_v = float(np.mean(plan.speed_mps))
    return np.stack([rng.uniform(-4.0, span, n), mean_v + rng.uniform(8.0, 16.0, n),
                     -sc.RIGHT_LANE_L_M + rng.uniform(-0.3, 0.3, n)], axis=1).reshape(-1, 3)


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
    # Drive family only (None in the street family): glass reflectance per facade side, road wetness,
    # the sensor's column pattern, the windscreen's rain drops and the oncoming cars of the session.
    gloss: tuple[Texture | None, Texture | None] | None = field(default=None, repr=False)
    wet: Texture | None = field(default=None, repr=False)
    column_pattern: np.ndarray | None = field(default=None, repr=False)
    droplets: dict[str, np.ndarray] | None = field(default=None, repr=False)
    oncoming: np.ndarray | None = field(default=None, repr=False)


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
    vignette = (1.0 - light.vignette * r2).astype(np.float32)
    rng = rng_stream(scene.config.seed, _R_NOISE, plan.index)
    hot = np.zeros((cam.height, cam.width), np.float32)
    if light.gain > 1.5:  # a high gain shows the sensor's hot pixels (same in every frame)
        idx = rng.choice(hot.size, 120, replace=False)
        hot.ravel()[idx] = rng.uniform(30, 120, 120)
    if scene.config.family == "drive":
        return _drive_look(scene, plan, light, cars, origins, vignette, hot, rng)
    return SessionLook(
        lighting=light, facades=(_facade_texture(scene, plan, light, 0), _facade_texture(scene, plan, light, 1)),
        walls=(_wall_texture(scene, plan, light, 0), _wall_texture(scene, plan, light, 1)),
        ground=_ground_texture(scene, plan, light), cars=cars, car_origins=origins,
        sky=_sky_texture(scene, plan, light), hood={c: _hood(c, light) for c in ("cam0", "cam1")},
        vignette=vignette, hot_pixels=hot, noise_bank=rng.standard_normal(1 << 21, dtype=np.float32))


def _drive_look(scene: Scene, plan: SessionPlan, light: Lighting, cars: Texture | None, origins: np.ndarray,
                vignette: np.ndarray, hot: np.ndarray, rng: np.random.Generator) -> SessionLook:
    """The drive family's look: its block families, road materials, wet roads, sky glow, sensor pattern."""
    (fac0, gloss0), (fac1, gloss1) = (_drive_facade_texture(scene, plan, light, side) for side in (0, 1))
    drng = rng_stream(scene.config.seed, _R_DRIVE_LOOK, plan.index)
    return SessionLook(
        lighting=light, facades=(fac0, fac1),
        walls=(_wall_texture(scene, plan, light, 0), _wall_texture(scene, plan, light, 1)),
        ground=_drive_ground_texture(scene, plan, light), cars=cars, car_origins=origins,
        sky=_drive_sky_texture(scene, plan, light), hood={c: _hood(c, light) for c in ("cam0", "cam1")},
        vignette=vignette, hot_pixels=hot, noise_bank=rng.standard_normal(1 << 21, dtype=np.float32),
        gloss=(gloss0, gloss1) if gloss0 is not None or gloss1 is not None else None,
        wet=_wet_texture(scene, plan, light) if light.wet > 0 else None,
        column_pattern=drng.normal(0.0, light.column_noise, sc.IMAGE_WIDTH).astype(np.float32)
        if light.column_noise > 0 else None,
        droplets=_windscreen_drops(plan, light, drng) if light.droplets_per_s > 0 else None,
        oncoming=_oncoming_cars(plan, light, drng) if light.oncoming_per_10s > 0 else None)


# ----------------------------------------------------------------------------- image formation


@dataclass(frozen=True)
class _Trace:
    """The surfaces seen by one camera: rays, horizontal crossings and the nearest surface per pixel."""

    objects: sc.ObjectSet
    d: np.ndarray        # (W, 2) horizontal direction per column
    dz: np.ndarray       # (H, 1) rise per unit depth per row
    dn: np.ndarray       # (W,) float32 |d|
    origin: np.ndarray   # (2,) camera xy
    cz: float            # camera height
    hits: sc.HorizontalHits
    t: np.ndarray        # (H, W) float32 z-depth (inf: sky)
    kind: np.ndarray     # (H, W) KIND_*
    layer: np.ndarray    # (H, W) object layer of `hits` (-1: not an object)


def _trace(scene: Scene, plan: SessionPlan, enu_from_cam: np.ndarray, camera: PinholeCamera,
           frame: int | None) -> _Trace:
    """Trace the level camera's rays (per column) to the nearest surfaces."""
    objects = plan.objects_with_truck(frame)
    d, dz = sc.image_rays(camera, enu_from_cam)
    origin = enu_from_cam[:2, 3]
    cz = float(enu_from_cam[2, 3])
    hits = sc.horizontal_hits(scene, objects, origin, d)
    t, kind, layer = sc.nearest_surfaces(hits, cz, dz, np.float32)
    return _Trace(objects=objects, d=d, dz=dz, dn=np.linalg.norm(d, axis=1).astype(np.float32), origin=origin,
                  cz=cz, hits=hits, t=t, kind=kind, layer=layer)


def _shade(scene: Scene, look: SessionLook, tr: _Trace, camera: PinholeCamera, t: np.ndarray, kind: np.ndarray,
           layer: np.ndarray, cz: float, dz: np.ndarray, subset: np.ndarray | None = None,
           ground: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """Radiance (H, W) float32 of the surfaces (t, kind, layer) seen along the rays of `tr` from height `cz`.

    `cz`, `dz` are the trace's for the camera itself; the mirrored (-cz, -dz) shade what a wet road
    reflects. `subset` (flat pixel indices) limits the shading to those pixels (zero elsewhere);
    `ground`, when given, receives the ground pixels' flat indices and route coordinates.
    """
    objects, d, origin, hits, dn = tr.objects, tr.d, tr.origin, tr.hits, tr.dn
    out = np.zeros(t.shape, np.float32)
    route = scene.route
    flat_kind = kind.ravel()
    out_f, t_f, layer_f, dz_r = out.ravel(), t.ravel(), layer.ravel(), dz[:, 0]
    if subset is None:
        order = np.argsort(flat_kind, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(np.bincount(flat_kind, minlength=sc.KIND_CYL + 1))])
    else:
        sub_kind = flat_kind[subset]
        order = subset[np.argsort(sub_kind, kind="stable")]
        bounds = np.concatenate([[0], np.cumsum(np.bincount(sub_kind, minlength=sc.KIND_CYL + 1))])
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
            if ground is not None:
                ground.update(idx=idx, s=s, l=l, fp=fp)
        elif k == sc.KIND_FACADE:
            side = hits.facade_side[cols]
            z = cz + tt * dz_r[rows]
            fp = dist / camera.fx / np.sqrt(np.maximum(hits.facade_cos[cols], 0.05))
            y = FACADE_TEX_HEIGHT_M - z
            for sd in (0, 1):
                m = side == sd
                if np.any(m):
                    out_f[idx[m]] = look.facades[sd].sample(hits.facade_coord[cols[m]], y[m], fp[m])
            if look.gloss is not None:
                _glass_reflections(scene, look, tr, out_f, idx, rows, cols, z, y, fp, dz_r)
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
            tree = objects.cyl_style[oid, 0] == sc.TREE_KIND
            if np.any(tree):  # bark: furrows along the trunk, no paint bands
                bark = 0.72 + 0.28 * np.sin(ang * 9.0 + 1.7 * np.sin(z * 2.3 + ang * 3.0)) * np.cos(z * 5.1 + ang)
                alb = np.where(tree, objects.cyl_style[oid, 1] * bark, np.where((z % 1.3) < 0.05, alb * 0.6, alb))
            else:
                alb = np.where((z % 1.3) < 0.05, alb * 0.6, alb)
            val = alb * look.lighting.ambient * 1.2
            lamp_head = (objects.cyl_style[oid, 0] == 0) & (z > objects.cyl_height[oid] - 0.45)
            val = np.where(lamp_head, val + 260.0 * look.lighting.lamps, val)
            out_f[idx] = val
        elif k == sc.KIND_SKY:
            az = np.arctan2(d[cols, 1], d[cols, 0])
            el = np.arctan2(dz_r[rows], dn[cols])
            out_f[idx] = look.sky.sample((np.degrees(az) + 180.0) * 2.0, (90.0 - np.degrees(el)) * 2.0, 1.0)
    return out


def _radiance(scene: Scene, plan: SessionPlan, look: SessionLook, enu_from_cam: np.ndarray,
              camera: PinholeCamera, frame: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free radiance (H, W) float32 of the scene and its z-depth (inf: sky)."""
    tr = _trace(scene, plan, enu_from_cam, camera, frame)
    if look.wet is None:
        return _shade(scene, look, tr, camera, tr.t, tr.kind, tr.layer, tr.cz, tr.dz), tr.t
    ground: dict[str, np.ndarray] = {}
    out = _shade(scene, look, tr, camera, tr.t, tr.kind, tr.layer, tr.cz, tr.dz, ground=ground)
    if ground:
        _wet_road(scene, look, tr, camera, out, ground)
    return out, tr.t


def _glass_reflections(scene: Scene, look: SessionLook, tr: _Trace, out_f: np.ndarray, idx: np.ndarray,
                       rows: np.ndarray, cols: np.ndarray, z: np.ndarray, y: np.ndarray, fp: np.ndarray,
                       dz_r: np.ndarray) -> None:
    """Mirror the street in the glass of facade pixels `idx` (in place in `out_f`).

    The ray reflected at the facade crosses the street (locally straight) to the opposite facade:
    it keeps its rise per metre and its component along the street, so it lands ``width * tan(i)``
    further along at the height the rise gives; above that building it sees the sky in the
    mirrored direction, below the ground a dark road. What the glass shows so depends on where
    the camera is, as real reflections do.
    """
    route, hits = scene.route, tr.hits
    side = hits.facade_side[cols]
    g = np.zeros(len(idx), np.float32)
    for sd in (0, 1):
        m = side == sd
        if look.gloss[sd] is not None and np.any(m):
            g[m] = look.gloss[sd].sample(hits.facade_coord[cols[m]], y[m], fp[m]) / 255.0
    sel = g > 0.02
    if not np.any(sel):
        return
    idx, rows, cols, z, g, side, fp = idx[sel], rows[sel], cols[sel], z[sel], g[sel], side[sel], fp[sel]
    s_hit = hits.facade_coord[cols].astype(np.float64)
    c = np.maximum(hits.facade_cos[cols], 0.05)
    tan_i = np.sqrt(np.maximum(1.0 - c * c, 0.0)) / c
    ucols, where = np.unique(cols, return_inverse=True)  # the facade point is the same down a column
    _, th, _ = route.frame_at(hits.facade_coord[ucols].astype(np.float64), np.zeros(len(ucols)))
    tangent = np.stack([np.cos(th), np.sin(th)], axis=1)[where]
    dd = tr.d[cols] / tr.dn[cols, None]
    along = np.sign(np.einsum("ij,ij->i", dd, tangent))
    width = route.half_width_left_m + route.half_width_right_m
    s2 = s_hit + along * width * tan_i
    z2 = z + dz_r[rows] / tr.dn[cols] * np.minimum(width / c, 400.0)
    opp = 1 - side
    inside = (s2 >= 0.0) & (s2 <= route.length_m)
    h2 = scene.building_heights(opp, np.clip(s2, 0.0, route.length_m))
    refl = np.empty(len(idx), np.float32)
    facade = inside & (z2 >= 0.0) & (z2 <= h2)
    for sd in (0, 1):
        m = facade & (opp == sd)
        if np.any(m):
            refl[m] = look.facades[sd].sample(s2[m], FACADE_TEX_HEIGHT_M - z2[m], 2.0 * fp[m])
    below = ~facade & (z2 < 0.0)
    refl[below] = 70.0 * look.lighting.ambient
    sky = ~facade & ~below
    if np.any(sky):
        normal = np.stack([-tangent[sky, 1], tangent[sky, 0]], axis=1)
        mirrored = dd[sky] - 2.0 * np.einsum("ij,ij->i", dd[sky], normal)[:, None] * normal
        az = np.arctan2(mirrored[:, 1], mirrored[:, 0])
        el = np.arctan2(dz_r[rows[sky]], tr.dn[cols[sky]])
        refl[sky] = look.sky.sample((np.degrees(az) + 180.0) * 2.0, (90.0 - np.degrees(el)) * 2.0, 1.0)
    r = g * (0.3 + 0.6 * (1.0 - c) ** 2)
    out_f[idx] = (1.0 - r) * out_f[idx] + r * refl


def _wet_road(scene: Scene, look: SessionLook, tr: _Trace, camera: PinholeCamera, out: np.ndarray,
              ground: dict[str, np.ndarray]) -> None:
    """Darken the wet road and add what it mirrors (in place in `out`).

    A wet road is a rough mirror: the ray reflected at the ground is the camera's ray seen from
    the camera's mirror image below the ground (height -cz, rising where it fell), so the same
    horizontal crossings shade it. Its weight is Schlick's Fresnel term for water times the
    wetness: faint just ahead, strong towards the horizon and in puddles; blurred more along
    the view than across, as on real asphalt.
    """
    route = scene.route
    idx = ground["idx"]
    wet = look.wet.sample(ground["s"], route.half_width_left_m - ground["l"], ground["fp"]) / 255.0
    keep = wet > 0.02
    if not np.any(keep):
        return
    idx, wet = idx[keep], wet[keep]
    t2, kind2, layer2 = sc.nearest_surfaces(tr.hits, -tr.cz, -tr.dz, np.float32)
    refl = _shade(scene, look, tr, camera, t2, kind2, layer2, -tr.cz, -tr.dz, subset=idx)
    mask = np.zeros(out.shape, np.float32)
    mask.ravel()[idx] = 1.0
    blur = cv2.GaussianBlur(refl, (0, 0), sigmaX=1.2, sigmaY=4.0)
    weight = cv2.GaussianBlur(mask, (0, 0), sigmaX=1.2, sigmaY=4.0)
    refl = np.where(weight > 1e-3, blur / np.maximum(weight, 1e-3), 0.0)
    rows, cols = np.divmod(idx, out.shape[1])
    dz = tr.dz[rows, 0]
    cos_i = np.abs(dz) / np.sqrt(dz * dz + tr.dn[cols] ** 2)
    fresnel = 0.02 + 0.98 * (1.0 - cos_i) ** 5
    flat = out.ravel()
    flat[idx] = flat[idx] * (1.0 - 0.35 * wet) + wet * fresnel * refl.ravel()[idx]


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
    drive = scene.config.family == "drive"
    exposure = exposure_drift(scene, plan, frame_index)
    if drive:  # the air between the surfaces and the lens, then the car's motion during the exposure
        if light.fog_visibility_m > 0:
            rad = _fog(rad, depth, camera, light)
        rad = _motion_blur(rad, depth, plan, frame_index, camera, 1e-3 * light.exposure_ms * exposure)
    mask, hood = look.hood[camera_name]
    rad = np.where(mask, hood, rad)
    frame_rng = rng_stream(scene.config.seed, _R_NOISE, plan.index, frame_index, 0 if camera_name == "cam0" else 1)
    img = rad * (light.gain * exposure) * look.vignette
    veil = glare(plan, frame_index, pose, camera)
    if veil is not None:
        img = img + veil
    if drive:
        img = _drive_effects(img, scene, plan, look, frame_index, pose, camera, camera_name, exposure)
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
        if look.column_pattern is not None:  # fixed column pattern and this read-out's row banding
            rows = rng_stream(scene.config.seed, _R_WEATHER, plan.index, frame_index, 2).normal(
                0.0, light.row_noise, (img.shape[0], 1))
            img = img + look.column_pattern[None, :] + rows
    # Gamma through a 1/16-level lookup table (exact to well under one grey level).
    lut = np.round(255.0 * (np.arange(4097) / 4096.0) ** (1.0 / light.gamma)).astype(np.uint8)
    return lut[np.round(np.clip(img, 0.0, 255.0) * (4096.0 / 255.0)).astype(np.int32)], depth


def exposure_drift(scene: Scene, plan: SessionPlan, frame_index: int) -> float:
    """Relative exposure of a frame (auto exposure adapting slowly, +-6 %; GLARE_EXPOSURE in glare)."""
    if scene.config.family == "drive":
        return _drive_exposure(scene, plan, frame_index)
    ph = rng_stream(scene.config.seed, _R_NOISE, plan.index, 77).uniform(0, 2 * np.pi, 2)
    t = frame_index / scene.config.frame_rate_hz
    e = 1.0 + 0.04 * math.sin(2 * np.pi * t / 9.0 + ph[0]) + 0.02 * math.sin(2 * np.pi * t / 3.1 + ph[1])
    if plan.glare_active is not None and plan.glare_active[frame_index]:
        e *= GLARE_EXPOSURE
    return float(e)


# ----------------------------------------------------------------------------- drive family: camera and weather

AE_LAG_S = 0.25  # how fast auto exposure follows a new setting


def _drive_exposure(scene: Scene, plan: SessionPlan, frame_index: int) -> float:
    """Relative exposure of a drive-family frame: slow drift, auto-exposure steps every ~4 s (0.8-1.25,
    followed with a 0.25 s lag) and a closing-down by 0.6 while a visible low sun is within 35 deg of the view."""
    rng = rng_stream(scene.config.seed, _R_AE, plan.index)
    ph = rng.uniform(0, 2 * np.pi, 2)
    span = (int(plan.frame_ns[-1]) - int(plan.frame_ns[0])) / 1e9
    n = int(span / 4.0) + 2
    step_t = np.sort(rng.uniform(-1.0, span + 1.0, n))
    level = rng.uniform(0.8, 1.25, n + 1)
    t = (int(plan.frame_ns[frame_index]) - int(plan.frame_ns[0])) / 1e9
    e = 1.0 + 0.05 * math.sin(2 * np.pi * t / 7.3 + ph[0]) + 0.025 * math.sin(2 * np.pi * t / 2.1 + ph[1])
    k = int(np.searchsorted(step_t, t))  # steps before t
    if k > 0:
        e *= level[k - 1] + (level[k] - level[k - 1]) * (1.0 - math.exp(-(t - step_t[k - 1]) / AE_LAG_S))
    else:
        e *= level[0]
    if plan.sun_visible is not None and plan.sun_visible[frame_index]:
        forward = plan.enu_from_cam0[frame_index, :3, 2]
        if float(forward @ sc.sun_direction_enu(plan)) > math.cos(math.radians(35.0)):
            e *= 0.6
    return float(np.clip(e, 0.45, 1.8))


_RAY_LENGTH: dict[str, np.ndarray] = {}


def _ray_length(camera: PinholeCamera) -> np.ndarray:
    """(H, W) distance per unit z-depth of each pixel's ray."""
    key = f"{camera.width}x{camera.height}:{camera.fx}:{camera.cx}:{camera.cy}"
    if key not in _RAY_LENGTH:
        u = (np.arange(camera.width) - camera.cx) / camera.fx
        v = (np.arange(camera.height) - camera.cy) / camera.fy
        _RAY_LENGTH[key] = np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).astype(np.float32)
    return _RAY_LENGTH[key]


def _fog(rad: np.ndarray, depth: np.ndarray, camera: PinholeCamera, light: Lighting) -> np.ndarray:
    """Koschmieder's law: a surface at distance r keeps exp(-r / V) of its radiance, the rest is airlight."""
    with np.errstate(over="ignore", invalid="ignore"):
        keep = np.exp(-np.nan_to_num(depth, nan=np.inf) * _ray_length(camera) / light.fog_visibility_m)
    return (rad * keep + light.fog_airlight * (1.0 - keep)).astype(np.float32)


def _yaw_rate(plan: SessionPlan, i: int) -> float:
    """Heading rate (rad/s, positive turning left) of cam0 at frame i (central difference)."""
    a, b = max(i - 1, 0), min(i + 1, plan.num_frames - 1)
    if a == b:
        return 0.0
    fa, fb = plan.enu_from_cam0[a, :3, 2], plan.enu_from_cam0[b, :3, 2]
    d_yaw = (math.atan2(fb[1], fb[0]) - math.atan2(fa[1], fa[0]) + math.pi) % (2 * math.pi) - math.pi
    return d_yaw / ((int(plan.frame_ns[b]) - int(plan.frame_ns[a])) / 1e9)


def _motion_blur(rad: np.ndarray, depth: np.ndarray, plan: SessionPlan, i: int, camera: PinholeCamera,
                 exposure_s: float) -> np.ndarray:
    """Average of the radiance along each pixel's motion during the exposure (the frame's pose is mid-exposure).

    Driving forward by v*T a point at depth z moves away from the principal point by (u - cx) * v*T / z
    (and likewise in v); turning by w*T moves everything sideways by fx * (1 + x^2) * w*T.
    """
    travel = float(plan.speed_mps[i]) * exposure_s
    turn = _yaw_rate(plan, i) * exposure_s
    x = ((np.arange(camera.width) - camera.cx) / camera.fx).astype(np.float32)[None, :]
    y = ((np.arange(camera.height) - camera.cy) / camera.fy).astype(np.float32)[:, None]
    inv_z = np.where(np.isfinite(depth) & (depth > 0.3), 1.0 / np.maximum(depth, 0.3), 0.0).astype(np.float32)
    du = camera.fx * x * travel * inv_z + camera.fx * (1.0 + x * x) * turn
    dv = np.broadcast_to(camera.fy * y * travel * inv_z, du.shape)
    length = float(np.percentile(np.hypot(du[::8, ::8], dv[::8, ::8]), 99))
    if length < 0.5:
        return rad
    taps = int(np.clip(math.ceil(length), 2, 12))
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=np.float32), np.arange(camera.height, dtype=np.float32))
    acc = np.zeros_like(rad)
    for tau in np.linspace(-0.5, 0.5, taps, dtype=np.float32):
        acc += cv2.remap(rad, uu + tau * du, vv + tau * dv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return acc / taps


def _project(pose: np.ndarray, camera: PinholeCamera, points_enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixels and (N,) depths of ENU points seen by the camera at `pose` (enu_from_cam)."""
    p = (points_enu - pose[:3, 3]) @ pose[:3, :3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([camera.cx + camera.fx * p[:, 0] / z, camera.cy + camera.fy * p[:, 1] / z], axis=1)
    return uv, z


def _halo(camera: PinholeCamera, uv: tuple[float, float], peak: float, core_px: float) -> np.ndarray:
    """(H, W) Lorentzian halo peak / (1 + (r / core)^2) around a pixel."""
    du = np.arange(camera.width, dtype=np.float32)[None, :] - np.float32(uv[0])
    dv = np.arange(camera.height, dtype=np.float32)[:, None] - np.float32(uv[1])
    return (peak / (1.0 + (du * du + dv * dv) / (core_px * core_px))).astype(np.float32)


def _sun_flare(plan: SessionPlan, i: int, pose: np.ndarray, camera: PinholeCamera, light: Lighting,
               exposure: float) -> np.ndarray | None:
    """Veiling glare, a streak and lens ghosts of a low sun standing in the open sky in or near the view."""
    if plan.sun_visible is None or not plan.sun_visible[i] or light.sun_flare <= 0:
        return None
    g = pose[:3, :3].T @ sc.sun_direction_enu(plan)
    if g[2] < math.cos(math.radians(75.0)):
        return None
    u = ((np.arange(camera.width) - camera.cx) / camera.fx)[None, :]
    v = ((np.arange(camera.height) - camera.cy) / camera.fy)[:, None]
    cos_a = (u * g[0] + v * g[1] + g[2]) / np.sqrt(u * u + v * v + 1.0)
    ang = np.degrees(np.arccos(np.clip(cos_a, -1.0, 1.0)))
    peak = light.sun_flare * exposure
    out = peak / (1.0 + (ang / 3.5) ** 2) + 0.12 * peak / (1.0 + (ang / 18.0) ** 2)
    us, vs = camera.cx + camera.fx * g[0] / g[2], camera.cy + camera.fy * g[1] / g[2]
    dv = np.arange(camera.height)[:, None] - vs
    du = np.arange(camera.width)[None, :] - us
    out = out + 160.0 * exposure * np.exp(-(dv / 3.0) ** 2) * np.exp(-np.abs(du) / 220.0)
    ghosts = np.zeros((camera.height, camera.width), np.float32)
    for f, radius, level in ((-0.35, 14, 30.0), (0.45, 26, 18.0), (0.9, 9, 40.0), (1.35, 38, 12.0)):
        c = (int(round(camera.cx + (camera.cx - us) * f)), int(round(camera.cy + (camera.cy - vs) * f)))
        if -radius <= c[0] < camera.width + radius and -radius <= c[1] < camera.height + radius:
            cv2.circle(ghosts, c, radius, level * exposure, -1, cv2.LINE_AA)
    return (out + cv2.GaussianBlur(ghosts, (0, 0), 2.0)).astype(np.float32)


def _oncoming_lights(scene: Scene, plan: SessionPlan, look: SessionLook, i: int, pose: np.ndarray,
                     camera: PinholeCamera) -> np.ndarray | None:
    """Headlights of the oncoming cars 3-70 m ahead in the other lane: a burnt-out core and a halo each."""
    if look.oncoming is None or len(look.oncoming) == 0:
        return None
    t = (int(plan.frame_ns[i]) - int(plan.frame_ns[0])) / 1e9
    ahead = 70.0 - look.oncoming[:, 1] * (t - look.oncoming[:, 0])
    active = (ahead > 3.0) & (ahead < 70.0)
    if not np.any(active):
        return None
    out = np.zeros((camera.height, camera.width), np.float32)
    for dist, lat in zip(ahead[active], look.oncoming[active, 2]):
        s = np.clip(plan.s_m[i] + dist, 0.0, scene.route.length_m)
        xy, _, _ = scene.route.frame_at(np.array([s, s]), np.array([lat - 0.75, lat + 0.75]))
        lamps = np.concatenate([xy, np.full((2, 1), 0.7)], axis=1)
        uv, z = _project(pose, camera, lamps)
        rays = lamps - pose[:3, 3]
        seen = sc._cast(scene, plan.objects, pose[:3, 3], rays) > 0.999  # not behind a parked car or a facade
        for (uu, vv), zz, ok in zip(uv, z, seen):
            if not ok or zz < 1.0 or not (-50 < uu < camera.width + 50 and -50 < vv < camera.height + 50):
                continue
            out += _halo(camera, (uu, vv), 900.0 * min(1.0, 15.0 / zz), 1.5 + 25.0 / zz)
            out += _halo(camera, (uu, vv), 60.0 * min(1.0, 15.0 / zz), 40.0 + 300.0 / zz)
    return out


def _bloom(img: np.ndarray, amount: float) -> np.ndarray:
    """Halos around what is brighter than the sensor's white (lamps, lit signs, headlights)."""
    bright = np.maximum(img - 200.0, 0.0).astype(np.float32)
    if not np.any(bright):
        return img
    return img + amount * (cv2.GaussianBlur(bright, (0, 0), 3.0) + 0.6 * cv2.GaussianBlur(bright, (0, 0), 12.0))


def _falling(img: np.ndarray, plan: SessionPlan, i: int, camera: PinholeCamera, exposure_s: float, count: int,
             fall_mps: float, size_m: float, value: float, opacity: float, rng: np.random.Generator,
             near_m: float, far_m: float) -> np.ndarray:
    """Snow flakes or rain drops between `near_m` and `far_m`: each a streak from where it is at the start
    to where it is at the end of the exposure (the car drives into it, it falls, the wind drifts it)."""
    z = near_m + (far_m - near_m) * np.sqrt(rng.random(count))
    x = (rng.uniform(-60, camera.width + 60, count) - camera.cx) / camera.fx * z
    y = (rng.uniform(-60, camera.height, count) - camera.cy) / camera.fy * z
    v = float(plan.speed_mps[i])
    drift = rng.normal(0.0, 0.6, count) * exposure_s
    half = 0.5 * exposure_s
    p0 = np.stack([x - drift / 2, y - fall_mps * half, z + v * half], axis=1)
    p1 = np.stack([x + drift / 2, y + fall_mps * half, np.maximum(z - v * half, 0.2)], axis=1)
    uv0 = np.stack([camera.cx + camera.fx * p0[:, 0] / p0[:, 2], camera.cy + camera.fy * p0[:, 1] / p0[:, 2]], 1)
    uv1 = np.stack([camera.cx + camera.fx * p1[:, 0] / p1[:, 2], camera.cy + camera.fy * p1[:, 1] / p1[:, 2]], 1)
    alpha = np.zeros((camera.height, camera.width), np.float32)
    width_px = np.maximum(1, np.round(camera.fx * size_m / z)).astype(np.int64)
    near = z < 1.5 * near_m + 0.5  # out of focus: wide and faint
    a = np.where(near, 0.35, 1.0) * opacity
    for (a0, b0), (a1, b1), wpx, ai, nr in zip(uv0, uv1, width_px, a, near):
        cv2.line(alpha, (int(a0), int(b0)), (int(a1), int(b1)), float(ai), int(wpx * (3 if nr else 1)), cv2.LINE_AA)
    alpha = np.clip(cv2.GaussianBlur(alpha, (0, 0), 0.8), 0.0, 1.0)
    return img * (1.0 - alpha) + value * alpha


def _windscreen(img: np.ndarray, look: SessionLook, plan: SessionPlan, i: int, camera_name: str) -> np.ndarray:
    """Rain drops on the windscreen (blurred lenses with a dark rim) since the last wipe, and the wiper itself."""
    drops, (period, phase) = look.droplets[camera_name], look.droplets["wiper"]
    t = (int(plan.frame_ns[i]) - int(plan.frame_ns[0])) / 1e9
    last_wipe = phase + math.floor((t - phase) / period) * period
    on = drops[(drops[:, 0] > last_wipe) & (drops[:, 0] <= t)]
    h, w = img.shape
    if len(on):
        inside = np.zeros((h, w), np.float32)
        rim = np.zeros((h, w), np.float32)
        for _, x, y, r in on:
            cv2.circle(inside, (int(x), int(y)), int(r), 1.0, -1, cv2.LINE_AA)
            cv2.circle(rim, (int(x), int(y)), int(r), 1.0, 1, cv2.LINE_AA)
        lens = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 4.5) * 1.06 + 5.0
        img = img * (1.0 - inside) + lens * inside - 12.0 * rim
    since = t - last_wipe
    if since < 0.15:  # the wiper blade sweeps across the view, pivoting below the bottom left corner
        blade = np.zeros((h, w), np.float32)
        ang = math.radians(10.0 + 110.0 * since / 0.15)
        pivot = (-120, h + 60)
        tip = (int(pivot[0] + 1400 * math.cos(ang)), int(pivot[1] - 1400 * math.sin(ang)))
        cv2.line(blade, pivot, tip, 1.0, 28, cv2.LINE_AA)
        blade = cv2.GaussianBlur(blade, (0, 0), 6.0)
        img = img * (1.0 - 0.85 * blade) + 8.0 * blade
    return img


def _drive_effects(img: np.ndarray, scene: Scene, plan: SessionPlan, look: SessionLook, i: int, pose: np.ndarray,
                   camera: PinholeCamera, camera_name: str, exposure: float) -> np.ndarray:
    """Light sources and weather in front of the lens, after the camera gain (grey levels before clipping)."""
    light = look.lighting
    wrng = rng_stream(scene.config.seed, _R_WEATHER, plan.index, i, 0 if camera_name == "cam0" else 1)
    exposure_s = 1e-3 * light.exposure_ms * exposure
    for extra in (_sun_flare(plan, i, pose, camera, light, exposure), _oncoming_lights(scene, plan, look, i, pose,
                                                                                         camera)):
        if extra is not None:
            img = img + extra
    if light.bloom > 0:
        img = _bloom(img, light.bloom)
    level = light.gain * exposure * light.ambient
    if light.snowfall:
        img = _falling(img, plan, i, camera, exposure_s, light.snowfall, 1.2, 0.004, 245.0 * level / 0.86, 0.9,
                       wrng, 0.6, 12.0)
    if light.rain_streaks:
        img = _falling(img, plan, i, camera, exposure_s, light.rain_streaks, 8.0, 0.0015, 210.0 * level / 0.6, 0.35,
                       wrng, 0.8, 8.0)
    if look.droplets is not None:
        img = _windscreen(img, look, plan, i, camera_name)
    return img
