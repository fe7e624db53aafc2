"""The firmware's compressed trajectory format (``TRAJECTORY_TYPE_POLY4D_COMPRESSED``).

Written from ``pptraj_compressed.c`` (decoder) and cflib's
``CompressedStart``/``CompressedSegment`` (encoder):

- a start: x, y, z (int16 millimetres) and yaw (int16 tenths of a degree);
- per segment a header byte (2 bits an axis, x in the lowest: 0 constant,
  1 linear, 2 cubic, 3 7th-order Bezier), a uint16 duration in milliseconds and
  the control points after the first (0, 1, 3 or 7 int16 values an axis; the
  first control point of a segment is where the previous one ended);
- a segment of duration 0 ends the trajectory. cflib writes none (it relies on
  zeroed memory, so bytes of an earlier, longer upload would be played): this
  module always writes one.

A 7th-order x, y segment with constant z and yaw takes 31 bytes, so 131
segments fit the 4096-byte memory where 31 Poly4D pieces do. The values are
rounded to the millimetre here (cflib truncates, up to 1 mm); the firmware
rebuilds each segment's polynomial in float32 (``polybezier``), which
:func:`decode` mirrors operation for operation.
"""
from __future__ import annotations

import math
import struct

import numpy as np

from .poly import NCOEF, PiecewisePoly

DISTANCE_SCALE = 1000.0                        # millimetres
ANGLE_SCALE = np.float32(1800.0 / math.pi)     # tenths of a degree per radian (firmware: 1800.0f / M_PI_F)
DURATION_SCALE = 1000.0                        # milliseconds
POINTS = (0, 1, 3, 7)                          # control points stored per storage type
START_BYTES = 8
TERMINATOR = b"\x00\x00\x00"

_F = np.float32
_FACS = [_F(math.factorial(i)) for i in range(NCOEF)]


class CompressedError(ValueError):
    """A trajectory that the compressed format cannot hold, or bytes that are not one."""


def bezier_points(coeffs: np.ndarray, duration: float) -> np.ndarray:
    """The 8 Bezier control points of a degree-7 polynomial (ascending powers of
    local time in seconds) over ``[0, duration]``; exact in float64."""
    a = np.asarray(coeffs, dtype=np.float64) * duration ** np.arange(NCOEF)   # powers of s = t / duration
    n = NCOEF - 1
    return np.array([sum(math.comb(i, j) / math.comb(n, j) * a[j] for j in range(i + 1)) for i in range(NCOEF)])


def _int16(v: float, what: str) -> int:
    k = int(round(v))
    if not -32768 <= k <= 32767:
        raise CompressedError(f"{what} {v / DISTANCE_SCALE:.3f} m is outside the compressed format's int16 "
                              f"millimetres (+-32.767 m)")
    return k


def _axis_points(points: np.ndarray, scale: float, start_q: int, what: str) -> list[int]:
    """Quantised control points after the first, in the smallest storage type
    that holds them exactly (constant when every point equals the start)."""
    q = [_int16(p * scale, what) for p in points[1:]]
    if all(v == start_q for v in q):
        return []
    return q


def encode_segments(poly: PiecewisePoly) -> tuple[tuple[int, int, int, int], list[tuple[int, list[list[int]]]]]:
    """Quantised start and segments ``(duration_ms, [x, y, z, yaw] control points)``."""
    ms = poly.durations * DURATION_SCALE
    if np.any(np.abs(ms - np.rint(ms)) > 1e-3) or np.any(np.rint(ms) < 1) or np.any(np.rint(ms) > 65535):
        bad = [f"{d:.6f}" for d in poly.durations[(np.abs(ms - np.rint(ms)) > 1e-3) | (ms < 0.5) | (ms > 65535)]]
        raise CompressedError(f"the compressed format stores whole milliseconds from 1 to 65535 per segment; "
                              f"pieces of {', '.join(bad[:3])} s do not fit")
    scales = (DISTANCE_SCALE, DISTANCE_SCALE, DISTANCE_SCALE, float(ANGLE_SCALE))
    start = tuple(_int16(v * sc, f"{ax} start")
                  for v, sc, ax in zip(poly.coeffs[0, :, 0], scales, ("x", "y", "z", "yaw")))
    prev_end = list(start)
    segments = []
    for k in range(poly.n_pieces):
        axes = []
        for a in range(4):
            pts = bezier_points(poly.coeffs[k, a], poly.durations[k])
            q = _axis_points(pts, scales[a], prev_end[a], f"piece {k} {'xyzw'[a]}")
            if q:
                prev_end[a] = q[-1]
            axes.append(q)
        segments.append((int(round(ms[k])), axes))
    return start, segments


def _cflib_value(k: int, scale: float) -> float:
    # cflib encodes int(value * scale), truncating toward zero: hand it k +- 0.5 units so it gets k
    return (k + (0.5 if k >= 0 else -0.5)) / scale


def parse(data: bytes) -> tuple[tuple[int, int, int, int], list[tuple[int, list[list[int]]]]]:
    """The integers of a memory image: start and segments ``(duration_ms, [x, y, z, yaw] points)``."""
    data = bytes(data)
    if len(data) < START_BYTES + 3:
        raise CompressedError(f"{len(data)} bytes is too short for a compressed trajectory")
    start = struct.unpack_from("<hhhh", data, 0)
    off, segments = START_BYTES, []
    while True:
        if off + 3 > len(data):
            raise CompressedError(f"compressed trajectory without its terminating segment (ends at byte {off})")
        header, ms = struct.unpack_from("<BH", data, off)
        off += 3
        if ms == 0:
            return start, segments
        axes = []
        for a in range(4):
            n = POINTS[(header >> (2 * a)) & 3]
            if off + 2 * n > len(data):
                raise CompressedError(f"compressed segment {len(segments)} runs past the end of the data")
            axes.append(list(struct.unpack_from(f"<{n}h", data, off)))
            off += 2 * n
        segments.append((ms, axes))


def cflib_elements(image: bytes) -> list:
    """cflib's ``CompressedStart`` and ``CompressedSegment`` objects that pack to
    ``image``, with the terminating segment cflib does not add itself."""
    from cflib.crazyflie.mem import CompressedSegment, CompressedStart

    start, segments = parse(image)
    yaw = math.pi / 1800.0             # cflib: int(degrees(rad) * 10)
    els = [CompressedStart(*(_cflib_value(v, DISTANCE_SCALE) for v in start[:3]), _cflib_value(start[3], 1.0) * yaw)]
    for ms, axes in segments:
        xyz = [[_cflib_value(v, DISTANCE_SCALE) for v in pts] for pts in axes[:3]]
        # cflib: int(duration * 1000.0); give it the middle of the millisecond
        els.append(CompressedSegment((ms + 0.5) / DURATION_SCALE, *xyz, [_cflib_value(v, 1.0) * yaw for v in axes[3]]))
    els.append(CompressedSegment(0.0, [], [], [], []))
    return els


def _type(points: list[int]) -> int:
    return POINTS.index(len(points))


def encode(poly: PiecewisePoly) -> bytes:
    """The memory image: start, segments, terminator."""
    start, segments = encode_segments(poly)
    out = bytearray(struct.pack("<hhhh", *start))
    for ms, axes in segments:
        header = sum(_type(p) << (2 * a) for a, p in enumerate(axes))
        out += struct.pack("<BH", header, ms)
        for p in axes:
            out += struct.pack(f"<{len(p)}h", *p)
    out += TERMINATOR
    return bytes(out)


def _polybezier(x: list, duration, dim: int) -> np.ndarray:
    """``pptraj.c`` ``polybezier`` in float32: coefficients of the Bezier curve with
    control points ``x[:dim]`` over ``duration``."""
    p = [_F(0.0)] * NCOEF
    if dim == 1:
        p[0] = x[0]
    elif dim == 2:                                           # polylinear
        p[0] = x[0]
        p[1] = _F((x[1] - x[0]) / duration)
    elif dim > 2:
        n = min(dim, NCOEF) - 1
        for j in range(n + 1):
            coeff = _F(0.0)
            sign = -1 if j % 2 else 1
            for i in range(j + 1):
                coeff = _F(coeff + _F(_F(_F(sign) * x[i]) / _FACS[i]) / _FACS[j - i])
                sign = -sign
            p[j] = _F(_F(coeff * _FACS[n]) / _FACS[n - j])
        recip = _F(_F(1.0) / duration)                      # polystretchtime
        scale = recip
        for i in range(1, NCOEF):
            p[i] = _F(p[i] * scale)
            scale = _F(scale * recip)
    return np.array(p, dtype=np.float32)


def _polyval(p: np.ndarray, t) -> np.float32:
    x = _F(0.0)
    for c in p[::-1]:
        x = _F(_F(x * t) + c)
    return x


def decode(data: bytes) -> PiecewisePoly:
    """The trajectory the firmware flies from ``data`` (read up to the terminator)."""
    start, segments = parse(data)
    if not segments:
        raise CompressedError("compressed trajectory with no segments")
    scales = (_F(DISTANCE_SCALE),) * 3 + (ANGLE_SCALE,)
    prev = [_F(_F(v) / sc) for v, sc in zip(start, scales)]
    durations, coeffs = [], []
    for ms, axes in segments:
        d = _F(ms / DURATION_SCALE)
        piece = [_polybezier([prev[a]] + [_F(_F(v) / scales[a]) for v in axes[a]], d, len(axes[a]) + 1)
                 for a in range(4)]
        prev = [_polyval(piece[a], d) for a in range(4)]
        durations.append(d)
        coeffs.append(piece)
    return PiecewisePoly(np.array(durations, dtype=np.float32), np.array(coeffs, dtype=np.float32))


__all__ = ["encode", "decode", "parse", "cflib_elements", "bezier_points", "CompressedError", "TERMINATOR"]
