"""Band-limited procedural textures: albedo as a function of surface coordinates (metres).

A surface point has the same colour in every view, and each pixel gets the texture box-filtered
over its footprint on the surface (the footprint widths come from ``shading``): octaves of value
noise finer than the footprint fade out, and stripes (lane markings, bricks, windows, grout) are
integrated exactly. The images are thus band-limited like a real camera's, and bilinear warps
reproduce them closely. Albedos are float32 RGB (``shading`` clips the image to [0, 1]).
"""
from __future__ import annotations

import numpy as np

from .road import CURB_W, HALF_ROAD, LANE_W, SIDEWALK_END

_NOISE_SIZE = 256  # value-noise lattice (periodic)


def _value_noise(table: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth (C1) value noise in [0, 1] on a unit lattice, periodic with ``_NOISE_SIZE``.

    ``table`` is the ``(n + 1) x (n + 1)`` lattice with its first row and column repeated at the
    end (see :func:`noise_table`), so the four corners are read without wrapping.
    """
    n = table.shape[0] - 1
    xf, yf = np.floor(x), np.floor(y)
    fx, fy = x - xf, y - yf
    base = (yf.astype(np.int64) & (n - 1)) * (n + 1) + (xf.astype(np.int64) & (n - 1))
    flat = table.ravel()
    v00, v01 = flat[base], flat[base + 1]
    v10, v11 = flat[base + n + 1], flat[base + n + 2]
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    top = v00 + sx * (v01 - v00)
    bot = v10 + sx * (v11 - v10)
    return top + sy * (bot - top)


def noise_table(rng: np.random.Generator) -> np.ndarray:
    lattice = rng.random((_NOISE_SIZE, _NOISE_SIZE)).astype(np.float32)
    return np.pad(lattice, ((0, 1), (0, 1)), mode="wrap")


def _fbm(table: np.ndarray, a: np.ndarray, b: np.ndarray, width: np.ndarray, cell: float, octaves: int,
         phase: np.ndarray | float = 0.0) -> np.ndarray:
    """Fractal noise in about [-1, 1] (octaves of halving cell size, amplitude ratio 0.55).

    Octaves whose lattice cell is smaller than twice the pixel footprint ``width`` (metres on the
    surface) fade out linearly until the cell equals the footprint: the box filter of the pixel.
    ``width`` must be sorted ascending (``shading.shade`` sorts each surface's pixels by footprint),
    so the pixels an octave reaches are a prefix and are sliced, not masked. Each pixel's value
    depends on its own coordinates and footprint only.
    """
    out = np.zeros(len(a), dtype=a.dtype)
    norm = sum(0.55 ** k for k in range(octaves)) / 1.6
    amp = 1.0
    for k in range(octaves):
        n = int(np.searchsorted(width, cell, side="left"))  # width < cell: the octave contributes
        if n == 0:
            break
        fade = np.clip(cell / width[:n] - 1.0, 0.0, 1.0)
        off = (phase[:n] if np.ndim(phase) else phase) + 17.3 * k
        val = _value_noise(table, a[:n] / cell + off, b[:n] / cell + 1.7 * off)
        out[:n] += (2.0 * amp) * fade * (val - 0.5)
        amp *= 0.55
        cell *= 0.5
    return out / norm


def _pulse(x: np.ndarray, period: float, duty: float, width: np.ndarray) -> np.ndarray:
    """Fraction of ``[x - width/2, x + width/2]`` covered by pulses ``[k p, k p + duty p)``: an exact box filter."""
    w = np.maximum(width, 1e-4 * period)

    def integral(y: np.ndarray) -> np.ndarray:
        q = y / period
        fq = np.floor(q)
        return (fq * duty + np.minimum(q - fq, duty)) * period

    return (integral(x + w / 2) - integral(x - w / 2)) / w


def _interval(x: np.ndarray, lo: float | np.ndarray, hi: float | np.ndarray, width: np.ndarray) -> np.ndarray:
    """Fraction of ``[x - width/2, x + width/2]`` inside ``[lo, hi]``."""
    w = np.maximum(width, 1e-6)
    return (np.clip(x + w / 2, lo, hi) - np.clip(x - w / 2, lo, hi)) / w


def _rgb(r: float, g: float, b: float) -> np.ndarray:
    """A constant colour in the textures' float32 (textures are float32: half the memory traffic)."""
    return np.array([r, g, b], dtype=np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a + (b - a) * t[..., None]


def ground_albedo(table, s, l, ws, wl) -> np.ndarray:
    """Road (asphalt, dashed centre line, solid lane lines), curb, tiled sidewalk, grass verge.

    Each region's texture is evaluated only where its footprint-filtered coverage is non-zero.
    """
    al = np.abs(l)
    w = np.maximum(ws, wl)
    curb = _interval(al, HALF_ROAD, HALF_ROAD + CURB_W, wl)
    walk = _interval(al, HALF_ROAD + CURB_W, SIDEWALK_END, wl)
    verge_w = _interval(al, SIDEWALK_END, 1e9, wl)
    col = np.empty((len(s), 3), dtype=s.dtype)
    road = (curb + walk + verge_w) < 1.0
    if road.any():
        sr, lr, wr, wlr = s[road], l[road], w[road], wl[road]
        asphalt = 0.33 * (1.0 + 0.22 * _fbm(table, sr, lr, wr, 3.0, 6, 3.0))
        c = np.stack([asphalt, asphalt, asphalt * 1.03], -1)
        marking = np.maximum(_interval(lr, -0.075, 0.075, wlr) * _pulse(sr, 9.0, 0.35, ws[road]),
                             _interval(np.abs(lr), LANE_W - 0.075, LANE_W + 0.075, wlr))
        col[road] = _mix(c, _rgb(0.88, 0.88, 0.84), marking)
    col[~road] = 0.0
    col = _mix(col, _rgb(0.62, 0.62, 0.60), curb)
    side = walk > 0
    if side.any():
        ss, ls, ws_ = s[side], al[side], w[side]
        tiles = 0.6 * (1.0 + 0.15 * _fbm(table, ss, ls, ws_, 1.2, 4, 41.0))
        grout = 1.0 - (1.0 - _pulse(ss, 0.8, 0.07, ws[side])) * (1.0 - _pulse(ls, 0.8, 0.07, wl[side]))
        c = _mix(np.stack([tiles, tiles * 0.95, tiles * 0.86], -1), _rgb(0.36, 0.34, 0.32), grout)
        col[side] = _mix(col[side], c, walk[side])
    green = verge_w > 0
    if green.any():
        sg, lg, wg = s[green], l[green], w[green]
        grass = _fbm(table, sg, lg, wg, 1.5, 5, 83.0)
        verge = _mix(_rgb(0.30, 0.42, 0.18), _rgb(0.42, 0.34, 0.22), np.clip(0.5 + 0.6 * grass, 0, 1))
        verge *= (1.0 + 0.25 * _fbm(table, sg, lg, wg, 0.4, 3, 97.0))[..., None]
        col[green] = _mix(col[green], verge, verge_w[green])
    return col


def building_albedo(table, a, b, wa, wb, color, style, seed, top) -> np.ndarray:
    w = np.maximum(wa, wb)
    phase = (seed % 997).astype(a.dtype)
    col = color * (1.0 + 0.18 * _fbm(table, a, b, w, 4.0, 6, phase))[..., None]
    bricks = style == 1
    if bricks.any():
        ab, bb, wab, wbb = a[bricks], b[bricks], wa[bricks], wb[bricks]
        row = np.floor(bb / 0.25)
        mortar = 1.0 - (1.0 - _pulse(bb, 0.25, 0.16, wbb)) * (1.0 - _pulse(ab + 0.25 * (row % 2), 0.5, 0.08, wab))
        col[bricks] = _mix(col[bricks], _rgb(0.72, 0.70, 0.64), mortar)
    stripes = style == 2  # horizontal panels
    if stripes.any():
        band = _pulse(b[stripes], 0.9, 0.12, wb[stripes])
        col[stripes] = col[stripes] * (1.0 - 0.25 * band[:, None])
    # Windows: a grid of floors 3.2 m, columns 2.5-4 m (depends on the building), above 1 m.
    period_a = 2.5 + (seed % 7) * 0.25
    win = _pulse(a + (seed % 13) * 0.3, period_a, 0.45, wa) * _pulse(b - 1.0, 3.2, 0.5, wb) * _interval(b, 1.0, top - 0.6, wb)
    lit = win > 0
    if lit.any():
        glass = 0.14 + 0.07 * _fbm(table, a[lit], b[lit], w[lit], 1.6, 3, phase[lit] + 5.0)
        col[lit] = _mix(col[lit], np.stack([glass, glass * 1.15, glass * 1.45], -1), win[lit])
    return col


def car_albedo(table, a, b, wa, wb, color, seed, face_axis, car_height) -> np.ndarray:
    w = np.maximum(wa, wb)
    phase = (seed % 997).astype(a.dtype)
    col = color * (1.0 + 0.1 * _fbm(table, a, b, w, 0.6, 4, phase))[..., None]
    sides = face_axis != 1
    glass = _interval(b, 0.62 * car_height, 0.93 * car_height, wb) * sides
    col = _mix(col, _rgb(0.10, 0.12, 0.15), glass)
    seams = _pulse(a, 1.1, 0.04, wa) * _interval(b, 0.25, 0.6 * car_height, wb) * sides
    col = col * (1.0 - 0.5 * seams[..., None])
    dark = _interval(b, -1.0, 0.3, wb) * sides
    return _mix(col, _rgb(0.06, 0.06, 0.06), dark)


def sky_albedo(table, a, b, wa, wb, radius) -> np.ndarray:
    """Sky gradient and clouds above a band of hills, painted on the backdrop cylinder."""
    elev = b / radius
    sky = _mix(_rgb(0.78, 0.84, 0.92), _rgb(0.36, 0.55, 0.86), np.clip(elev / 0.35, 0, 1))
    w = np.maximum(wa, wb)
    clouds = np.clip(_fbm(table, a, 2.5 * b, w, 60.0, 4, 151.0) * 1.5, 0, 1)
    sky = _mix(sky, _rgb(0.95, 0.95, 0.96), clouds)
    hill_top = 12.0 + 22.0 * (0.5 + 0.5 * _fbm(table, a, np.zeros_like(a), np.full(len(a), 1e-3, dtype=a.dtype), 90.0, 3, 211.0))
    hills = _interval(b, -1e9, hill_top, wb)
    hill_col = _mix(_rgb(0.30, 0.40, 0.28), _rgb(0.45, 0.48, 0.42),
                    np.clip(0.5 + 0.7 * _fbm(table, a, b, w, 18.0, 5, 233.0), 0, 1))
    return _mix(sky, hill_col, hills)


def pole_albedo(table, a, b, wa, wb, color, seed) -> np.ndarray:
    w = np.maximum(wa, wb)
    phase = (seed % 997).astype(a.dtype)
    bark = _fbm(table, 3.0 * a, b, w, 0.6, 5, phase)
    rings = _pulse(b, 1.3, 0.06, wb)
    col = color * (1.0 + 0.3 * bark)[..., None]
    return col * (1.0 - 0.3 * rings[..., None])
