"""Procedural textures with detail that optical flow can lock on to (never flat colours).

Each function returns an [S, S, 3] uint8 RGB image meant to tile; the material says how many
metres one tile spans.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Material:
    """A textured material. ``tile_m``: metres covered by one texture tile."""

    name: str
    texture: np.ndarray
    tile_m: float
    roughness: float = 0.85
    metallic: float = 0.0


def fbm(rng: np.random.Generator, size: int, octaves: int = 5, base: int = 4,
        persistence: float = 0.55) -> np.ndarray:
    """Tileable fractal noise in [0, 1], [size, size]."""
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = base * 2 ** o
        grid = rng.random((n, n)).astype(np.float32)
        grid = np.pad(grid, 1, mode="wrap")  # wrap so the upsampled noise tiles
        up = cv2.resize(grid, (size + 2 * size // n, size + 2 * size // n),
                        interpolation=cv2.INTER_CUBIC)
        off = size // n
        out += amp * up[off:off + size, off:off + size]
        total += amp
        amp *= persistence
    out /= total
    return (out - out.min()) / max(out.max() - out.min(), 1e-6)


def _lerp(c0, c1, t):
    c0, c1 = np.asarray(c0, np.float32), np.asarray(c1, np.float32)
    return c0 + (c1 - c0) * t[..., None]


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def wood(rng: np.random.Generator, size: int = 512, light=None, dark=None) -> np.ndarray:
    """Wood grain: stretched rings perturbed by noise, with pores."""
    light = light if light is not None else rng.uniform([0.62, 0.42, 0.25], [0.80, 0.60, 0.40])
    dark = dark if dark is not None else light * rng.uniform(0.45, 0.6)
    y = np.linspace(0, 1, size, endpoint=False, dtype=np.float32)[:, None]
    warp = fbm(rng, size, octaves=4, base=2)
    freq = float(rng.integers(6, 12))
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * y + 1.6 * warp))
    rings = rings ** 2.5
    pores = cv2.resize(rng.random((size, size // 16)).astype(np.float32), (size, size),
                       interpolation=cv2.INTER_LINEAR)
    t = np.clip(0.75 * rings + 0.25 * pores + 0.15 * (fbm(rng, size) - 0.5), 0, 1)
    return _to_u8(_lerp(light, dark, t))


def planks(rng: np.random.Generator, size: int = 512, n: int = 4) -> np.ndarray:
    """Floor planks: wood strips of varied tone with dark seams."""
    img = wood(rng, size).astype(np.float32) / 255.0
    step = size // n
    for i in range(n):
        img[i * step:(i + 1) * step] *= rng.uniform(0.8, 1.15)
        img[i * step:i * step + 3] *= 0.35
        cut = int(rng.integers(0, size))
        img[i * step:(i + 1) * step, max(cut - 2, 0):cut + 2] *= 0.4
    return _to_u8(img)


def tiles(rng: np.random.Generator, size: int = 512, n: int = 4) -> np.ndarray:
    """Ceramic floor tiles: mottled squares with grout lines."""
    base = rng.uniform([0.55, 0.55, 0.5], [0.85, 0.82, 0.78])
    img = _lerp(base * 0.8, base, fbm(rng, size, base=8))
    step = size // n
    for i in range(n):
        for j in range(n):
            img[i * step:(i + 1) * step, j * step:(j + 1) * step] *= rng.uniform(0.88, 1.08)
    img[::step, :] = img[1::step, :] * 0 + base * 0.45
    img[:, ::step] = base * 0.45
    for k in range(1, 3):
        img[k::step, :] = base * 0.5
        img[:, k::step] = base * 0.5
    return _to_u8(img)


def plaster(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Painted wall: soft mottling plus fine speckle."""
    base = rng.uniform([0.7, 0.68, 0.62], [0.92, 0.9, 0.86])
    t = 0.7 * fbm(rng, size, base=4) + 0.3 * rng.random((size, size)).astype(np.float32)
    img = _lerp(base * 0.82, base, t)
    if rng.random() < 0.5:  # wallpaper stripes
        x = np.arange(size)[None, :]
        img *= (0.93 + 0.07 * (np.sin(2 * np.pi * x * rng.integers(6, 14) / size) > 0))[..., None]
    return _to_u8(img)


def painted(rng: np.random.Generator, color, size: int = 512, strength: float = 0.3) -> np.ndarray:
    """Painted or plastic panel: a colour with mottling, speckle and faint scratches (the
    mottling strong enough that a tracker still locks on to a panel seen at a slant)."""
    color = np.asarray(color, np.float32)
    t = 0.6 * fbm(rng, size, base=6) + 0.4 * rng.random((size, size)).astype(np.float32)
    img = _lerp(color * (1 - strength), np.minimum(color * (1 + strength * 0.6), 1), t)
    for _ in range(int(rng.integers(10, 25))):
        p0 = rng.integers(0, size, 2)
        p1 = p0 + rng.integers(-size // 4, size // 4, 2)
        shade = float(rng.uniform(0.75, 1.2))
        cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1),
                 tuple(float(c) for c in np.clip(color * shade, 0, 1)), 1)
    return _to_u8(img)


def brushed_metal(rng: np.random.Generator, size: int = 512, tint=None) -> np.ndarray:
    """Brushed metal: noise streaked along one direction, with a few dents."""
    tint = tint if tint is not None else rng.uniform([0.6, 0.6, 0.62], [0.82, 0.82, 0.85])
    streaks = cv2.resize(rng.random((size, 8)).astype(np.float32), (size, size),
                         interpolation=cv2.INTER_LINEAR)
    fine = cv2.blur(rng.random((size, size)).astype(np.float32), (31, 1))
    t = 0.45 * streaks + 0.35 * fine + 0.2 * fbm(rng, size, base=4)
    return _to_u8(_lerp(np.asarray(tint) * 0.75, np.asarray(tint), t))


def cardboard(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Corrugated cardboard with tape and printed marks."""
    base = rng.uniform([0.6, 0.45, 0.28], [0.75, 0.57, 0.38])
    img = _lerp(base * 0.8, base, 0.6 * fbm(rng, size, base=8)
                + 0.4 * rng.random((size, size)).astype(np.float32))
    x = np.arange(size)[None, :]
    img *= (0.96 + 0.04 * np.sin(2 * np.pi * x / 9.0))[..., None]
    w = size // 8
    c = size // 2
    img[:, c - w // 2:c + w // 2] = _lerp(base * 1.05, base * 1.2, fbm(rng, size)[:, :w])
    add_labels(rng, img, n=2, words=("FRAGILE", "THIS SIDE UP", "KEEP DRY"), dark=True)
    return _to_u8(img)


def glass(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Dark tinted glass with a soft reflection band."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    band = np.exp(-((x + y - 0.8) ** 2) / 0.02)
    base = np.array([0.1, 0.13, 0.17], np.float32)
    img = base + 0.25 * band[..., None] + 0.06 * fbm(rng, size)[..., None]
    return _to_u8(img)


def screen(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A laptop screen showing a desktop: gradient wallpaper, windows and icons."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    c0, c1 = rng.uniform(0.1, 0.6, 3), rng.uniform(0.2, 0.9, 3)
    img = _lerp(c0, c1, np.clip(0.6 * x + 0.4 * y + 0.2 * fbm(rng, size, base=2), 0, 1))
    for _ in range(3):
        p = rng.integers(0, size * 3 // 4, 2)
        wh = rng.integers(size // 6, size // 3, 2)
        cv2.rectangle(img, tuple(int(v) for v in p), tuple(int(v) for v in p + wh),
                      tuple(float(v) for v in rng.uniform(0.7, 1.0, 3)), -1)
        for k in range(4):
            yy = int(p[1] + 12 + k * 14)
            cv2.line(img, (int(p[0]) + 8, yy), (int(p[0] + wh[0]) - 8, yy), (0.3, 0.3, 0.35), 2)
    for k in range(6):
        cv2.rectangle(img, (10, 10 + 40 * k), (38, 38 + 40 * k),
                      tuple(float(v) for v in rng.uniform(0.2, 1.0, 3)), -1)
    return _to_u8(img)


def keyboard(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Laptop deck: keys on a dark plate (laid out over the top half of the tile)."""
    plate = rng.uniform([0.15, 0.15, 0.16], [0.55, 0.55, 0.58])
    img = _lerp(plate * 0.85, plate, fbm(rng, size, base=8))
    key = plate * 0.35
    n_cols, n_rows = 14, 5
    kw, kh = size // (n_cols + 2), size // 14
    for r in range(n_rows):
        for c in range(n_cols):
            x0 = kw + c * kw + (r % 2) * kw // 3
            y0 = size // 10 + r * (kh + 4)
            cv2.rectangle(img, (x0 + 2, y0), (x0 + kw - 3, y0 + kh),
                          tuple(float(v) for v in key * rng.uniform(0.8, 1.3)), -1)
    cv2.rectangle(img, (size * 3 // 8, size * 5 // 8), (size * 5 // 8, size * 7 // 8),
                  tuple(float(v) for v in plate * 0.7), -1)  # touchpad
    return _to_u8(img)


def add_labels(rng: np.random.Generator, img: np.ndarray, n: int = 2,
               words=("ARTHOI", "ECO", "A+++", "700W", "NO FROST", "QUICK 15"),
               dark: bool = False) -> None:
    """Draw printed labels and stickers in place on a float image in [0, 1]."""
    size = img.shape[0]
    for _ in range(n):
        text = str(rng.choice(words))
        scale = float(rng.uniform(0.8, 1.6)) * size / 512
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_DUPLEX, scale, 2)
        x = int(rng.integers(0, max(size - tw - 10, 1)))
        y = int(rng.integers(th + 10, size - 10))
        if not dark:
            cv2.rectangle(img, (x - 6, y - th - 8), (x + tw + 6, y + 8),
                          tuple(float(v) for v in rng.uniform(0.75, 1.0, 3)), -1)
        color = tuple(float(v) for v in (rng.uniform(0.0, 0.3, 3) if True else 0))
        cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_DUPLEX, scale, color, 2, cv2.LINE_AA)
        for k in range(int(rng.integers(3, 8))):  # barcode-like stripes
            xx = x + k * 5
            cv2.line(img, (xx, y + 12), (xx, y + 24), color, int(rng.integers(1, 3)))


def with_labels(rng: np.random.Generator, tex: np.ndarray, n: int = 2, **kw) -> np.ndarray:
    img = tex.astype(np.float32) / 255.0
    add_labels(rng, img, n=n, **kw)
    return _to_u8(img)


def skin_tone(rng: np.random.Generator) -> np.ndarray:
    """A skin colour in linear-ish RGB, sampled across a realistic range."""
    light = np.array([0.93, 0.76, 0.65])
    dark = np.array([0.42, 0.27, 0.18])
    return light + (dark - light) * rng.uniform(0.0, 1.0)
