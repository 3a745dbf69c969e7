"""Compiled (numba) kernels of the lidar sensor: world rays of a pose (one call), and everything
that follows the backend's cast (one call: dropouts, ranges, Box-Muller noise, clamp, world
points, as three tight loops that LLVM vectorises; one fused scalar loop measured slower).

Imported by :mod:`testbed.sensors.lidar` only when numba is importable; the sensor then uses
these instead of its numpy code and produces the same clouds from the same draws (within float32
rounding: the kernels' log, sine and cosine are their own polynomials, within 2 ulp of the exact
values, where numpy uses its own SIMD routines). The kernels draw no random numbers: the sensor
draws the uniforms from its Generator and passes them in.

Compiled on first call and cached on disk (``cache=True``, numba's ``__pycache__``), so only the
first scan of a fresh install pays the ~1 s compile. numba has no vectorised ``log``/``sin``/
``cos`` here (no SVML), so the kernels evaluate their own float32 polynomials, which LLVM turns
into SIMD code; a libm call per value would cost more than the whole numpy path.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

# error_model="numpy": no ZeroDivisionError branches (they would stop vectorisation)
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_HALF = np.float32(0.5)
_QUARTER = np.float32(0.25)
_FOUR = np.float32(4.0)
_TWO = np.float32(2.0)
_TWO_PI = np.float32(2.0 * math.pi)
_TWO24 = 2.0**24  # float64
_INV_TWO24 = 2.0**-24
_LN2 = np.float32(math.log(2.0))
_SQRT2 = np.float32(math.sqrt(2.0))
# Taylor coefficients: on |y| <= pi/4 the truncation errors are 1.6e-10 (sine, to y^9) and
# 2.5e-9 (cosine, to y^10), far below float32's 6e-8
_S3, _S5, _S7, _S9 = (np.float32((-1) ** k / math.factorial(2 * k + 1)) for k in range(1, 5))
_C2, _C4, _C6, _C8, _C10 = (np.float32((-1) ** k / math.factorial(2 * k)) for k in range(1, 6))
# ln m = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.1716 for m in [sqrt(2)/2, sqrt(2)]:
# the series to s^11 leaves 2 s^13 / 13 < 2.1e-11
_A3, _A5, _A7, _A9, _A11 = (np.float32(2.0 / k) for k in (3, 5, 7, 9, 11))


@intrinsic
def _bits(typingctx, x):
    """The IEEE bits of a float32 as an int32 (a bitcast, free in SIMD code)."""
    if x != types.float32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))

    return types.int32(types.float32), codegen


@intrinsic
def _from_bits(typingctx, i):
    """The float32 whose IEEE bits are the int32 ``i``."""
    if i != types.int32:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.int32), codegen


@numba.njit(inline="always", **_JIT)
def ln_f32(x):
    """Natural log of a positive normal float32 (relative error < 2 ulp); x = 2^e m with m in
    [sqrt(2)/2, sqrt(2)), ln x = e ln 2 + 2 atanh((m - 1) / (m + 1))."""
    b = _bits(x)
    e = (b >> 23) - 127
    m = _from_bits(np.int32((b & 0x007FFFFF) | 0x3F800000))  # [1, 2)
    big = m > _SQRT2
    m = np.float32(m * _HALF) if big else m
    e = e + 1 if big else e
    s = (m - _F1) / (m + _F1)
    s2 = s * s
    p = _A11
    p = p * s2 + _A9
    p = p * s2 + _A7
    p = p * s2 + _A5
    p = p * s2 + _A3
    return np.float32(e) * _LN2 + (_TWO * s + s * s2 * p)


@numba.njit(inline="always", **_JIT)
def cos_sin_2pi_f32(t):
    """(cos 2 pi t, sin 2 pi t) of a float32 t in [0, 1] (absolute error < 2e-7): t = q/4 + f
    with |f| <= 1/8 (exact in float32 for t a multiple of 2^-24, as numpy's float32 uniforms
    are), then the quadrant q of the Taylor polynomials of y = 2 pi f."""
    q = np.floor(t * _FOUR + _HALF)
    f = t - q * _QUARTER
    y = f * _TWO_PI
    y2 = y * y
    s = y + y * y2 * (_S3 + y2 * (_S5 + y2 * (_S7 + y2 * _S9)))
    c = _F1 + y2 * (_C2 + y2 * (_C4 + y2 * (_C6 + y2 * (_C8 + y2 * _C10))))
    # quadrant k (4 = 0): odd ones swap sine and cosine; the cosine is negative in 1 and 2, the
    # sine in 2 and 3 (single selects: a chain of them stops LLVM's vectoriser)
    k = np.int32(q)
    odd = (k & 1) == 1
    cos = s if odd else c
    sin = c if odd else s
    cos = -cos if ((k + 1) & 2) != 0 else cos
    sin = -sin if (k & 2) != 0 else sin
    return cos, sin


@numba.njit(**_JIT)
def gaussian_f32(uniforms, n, sigma, out):
    """Write ``n`` Gaussian values of std ``sigma`` into ``out[:n]`` (float32) from the
    ``ceil(n / 2)`` float64 uniforms of the Generator (multiples of 2^-53 in [0, 1)): the same
    Box-Muller pairs as :func:`testbed.sensors.lidar.add_gaussian_f32` (pair i's radius from the
    top 24 bits of ``uniforms[i]``, its angle from the next 24, as
    :func:`~testbed.sensors.lidar.box_muller_uniforms`; cosine part to value i, sine part to
    value m + i)."""
    m = (n + 1) // 2
    scale = np.float32(-2.0 * sigma * sigma)
    # the split in a loop of its own: float64 lanes would halve the float32 loop's width
    xs = np.empty(m, dtype=np.float32)
    ts = np.empty(m, dtype=np.float32)
    for i in range(m):
        v = uniforms[i] * _TWO24
        top = np.floor(v)
        xs[i] = 1.0 - top * _INV_TWO24  # (0, 1], exact
        ts[i] = np.floor((v - top) * _TWO24) * _INV_TWO24  # [0, 1), exact
    for i in range(m):  # no early exit in the loop: LLVM vectorises it
        r = np.sqrt(ln_f32(xs[i]) * scale)
        c, s = cos_sin_2pi_f32(ts[i])
        out[i] = r * c
        out[m + i] = r * s  # n odd: out[n] is a spare slot (out has 2 m values)


@numba.njit(**_JIT)
def quat_to_matrix(quat_xyzw, rot):
    """Rotation matrix of a quaternion (x, y, z, w) (4,) into ``rot`` (3, 3) float64, normalised
    first: the same float64 operations as :func:`testbed.sensors.lidar.quat_to_matrix`."""
    x, y, z, w = quat_xyzw[0], quat_xyzw[1], quat_xyzw[2], quat_xyzw[3]
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    rot[0, 0] = 1 - 2 * (y * y + z * z)
    rot[0, 1] = 2 * (x * y - z * w)
    rot[0, 2] = 2 * (x * z + y * w)
    rot[1, 0] = 2 * (x * y + z * w)
    rot[1, 1] = 1 - 2 * (x * x + z * z)
    rot[1, 2] = 2 * (y * z - x * w)
    rot[2, 0] = 2 * (x * z - y * w)
    rot[2, 1] = 2 * (y * z + x * w)
    rot[2, 2] = 1 - 2 * (x * x + y * y)


@numba.njit(**_JIT)
def fill_rays(basis, cos_el, sin_el, quat_xyzw, origin, min_range_m, table, starts, dirs):
    """World rays of a pose into ``starts`` and ``dirs`` (N, 3) float32, column-major ray order.

    Ray (column c, channel j) has world direction d = [cos a_c, sin a_c, 1] @ D_j, with the
    (3, 3) block D_j (rows cos e_j R x, cos e_j R y, sin e_j R z; R the rotation of
    ``quat_xyzw`` (4,) float64, by :func:`quat_to_matrix`),
    and start [cos a_c, sin a_c, 1] @ S_j with S_j = min_range_m D_j plus the origin (3,) on
    its last row. ``basis`` (columns, 3) float32 holds [cos a_c, sin a_c, 1]; ``cos_el``,
    ``sin_el`` (channels,) float64; ``table`` (2, 3, 3 channels) float32 is scratch for the
    D and S blocks (made in float64, rounded once). The products are float32, as the numpy
    path's matrix products.
    """
    rot = np.empty((3, 3))
    quat_to_matrix(quat_xyzw, rot)
    channels = len(cos_el)
    for j in range(channels):
        for k in range(3):
            w = 3 * j + k
            d0 = cos_el[j] * rot[k, 0]
            d1 = cos_el[j] * rot[k, 1]
            d2 = sin_el[j] * rot[k, 2]
            table[0, 0, w] = d0
            table[0, 1, w] = d1
            table[0, 2, w] = d2
            table[1, 0, w] = d0 * min_range_m
            table[1, 1, w] = d1 * min_range_m
            table[1, 2, w] = d2 * min_range_m + origin[k]
    _ray_products(basis, table, starts.reshape(-1), dirs.reshape(-1))


@numba.njit(**_JIT)
def _ray_products(basis, table, out_s, out_d):
    """The two (columns, 3) @ (3, width) products of :func:`fill_rays` into flat outputs (a
    function of its own: fused into the loop that fills the table, LLVM does not vectorise it)."""
    width = table.shape[2]
    for c in range(basis.shape[0]):
        ca, sa = basis[c, 0], basis[c, 1]
        base = c * width
        for w in range(width):  # contiguous: LLVM vectorises it
            out_d[base + w] = ca * table[0, 0, w] + sa * table[0, 1, w] + table[0, 2, w]
            out_s[base + w] = ca * table[1, 0, w] + sa * table[1, 1, w] + table[1, 2, w]


#: rays per block of :func:`_compress_block`: one 256-bit vector of float32 (measured a few
#: per cent faster here than 16 in a 512-bit one)
BLOCK = 8


@intrinsic
def _compress_block(typingctx, keep_addr, dist_addr, dirs_addr, r_addr, w0_addr, w1_addr,
                    w2_addr, min_range_m):
    """Compaction of BLOCK rays: those whose keep byte (uint8) is non-zero store, contiguously
    from their output addresses, float32(distance + min_range_m) (distance float64) and the
    three coordinates of their direction (dirs float32, interleaved (BLOCK, 3)); returns how
    many were kept (int64). Addresses are raw byte addresses (intp). One
    ``llvm.masked.compressstore`` per output: vcompressps with AVX-512VL, scalar code elsewhere.
    """
    intp = types.intp
    sig = types.int64(intp, intp, intp, intp, intp, intp, intp, types.float64)

    def codegen(context, builder, signature, args):
        keep_a, dist_a, dirs_a, r_a, w0_a, w1_a, w2_a, min_range = args
        f32, i32 = ir.FloatType(), ir.IntType(32)
        v_i8 = ir.VectorType(ir.IntType(8), BLOCK)
        v_f64 = ir.VectorType(ir.DoubleType(), BLOCK)
        v_f32 = ir.VectorType(f32, BLOCK)
        v_dirs = ir.VectorType(f32, 3 * BLOCK)
        v_idx = ir.VectorType(i32, BLOCK)
        mod = builder.module
        store = cgutils.get_or_insert_function(
            mod, ir.FunctionType(ir.VoidType(), [v_f32, f32.as_pointer(),
                                                 ir.VectorType(ir.IntType(1), BLOCK)]),
            f"llvm.masked.compressstore.v{BLOCK}f32")
        keep = builder.load(builder.inttoptr(keep_a, v_i8.as_pointer()), align=1)
        mask = builder.icmp_unsigned("!=", keep, ir.Constant(v_i8, [0] * BLOCK))
        dist = builder.load(builder.inttoptr(dist_a, v_f64.as_pointer()), align=8)
        undef = ir.Constant(v_f64, ir.Undefined)
        add = builder.insert_element(undef, min_range, ir.Constant(i32, 0))
        add = builder.shuffle_vector(add, undef, ir.Constant(v_idx, [0] * BLOCK))  # splat
        ranges = builder.fptrunc(builder.fadd(dist, add), v_f32)
        builder.call(store, [ranges, builder.inttoptr(r_a, f32.as_pointer()), mask])
        dirs = builder.load(builder.inttoptr(dirs_a, v_dirs.as_pointer()), align=4)
        for axis, out_a in enumerate((w0_a, w1_a, w2_a)):
            coord = builder.shuffle_vector(dirs, ir.Constant(v_dirs, ir.Undefined), ir.Constant(
                v_idx, [3 * j + axis for j in range(BLOCK)]))
            builder.call(store, [coord, builder.inttoptr(out_a, f32.as_pointer()), mask])
        bits = builder.bitcast(mask, ir.IntType(BLOCK))
        count = builder.call(cgutils.get_or_insert_function(
            mod, ir.FunctionType(ir.IntType(BLOCK), [ir.IntType(BLOCK)]), f"llvm.ctpop.i{BLOCK}"),
            [bits])
        return builder.zext(count, ir.IntType(64))

    return sig, codegen


@numba.njit(**_JIT)
def returns_points(hit, distance, dirs, origin, min_range_m, drop_uniforms, dropout_prob,
                   noise_uniforms, n, sigma):
    """Hits -> (mask (N,) bool, ranges (n,) float32, world (3, n) float32).

    Args:
        hit: (N,) bool, distance: (N,) float64 from the ray start (the backend's answer), both
            C-contiguous.
        dirs: (N, 3) C-contiguous float32 world directions of the cast rays; origin: (3,).
        drop_uniforms: float32 uniforms, one per hit in ray order (ignored if dropout_prob = 0);
            a hit is dropped when its uniform is < dropout_prob.
        noise_uniforms: the ``ceil(n / 2)`` float64 uniforms of the noise (ignored if
            sigma = 0); n: the number of rays that return (hits minus dropouts); ValueError if
            the mask does not have n rays (the outputs are sized by it).

    Range of a return: float32(distance + min_range_m) + noise, clamped at min_range_m (from
    below); its point: float32(origin) + range * direction, coordinate by coordinate (the numpy
    path's float32 operations). Three tight loops, each faster than one fused scalar loop: the
    mask (a copy of ``hit`` without dropouts), the compaction of ranges and directions in
    blocks of BLOCK rays (vector compress stores), then noise, clamp and points vectorised over
    the returns.
    """
    count = len(hit)
    if not (hit.flags.c_contiguous and distance.flags.c_contiguous
            and dirs.flags.c_contiguous):  # the blocks read raw addresses
        raise ValueError("hit, distance and dirs must be C-contiguous")
    if len(distance) != count or dirs.shape[0] != count or dirs.shape[1] != 3:
        raise ValueError("hit (N,), distance (N,) and dirs (N, 3) do not match")
    # element loops, counting as they go: a slice copy and np.count_nonzero compiled numba's
    # shape checks and their error formatting, ~2.5 s of CPU on a cold cache
    mask = np.empty(count, dtype=np.bool_)
    kept = 0
    if dropout_prob > 0:
        p = np.float32(dropout_prob)
        h = 0
        for k in range(count):
            keep = False
            if hit[k]:
                keep = drop_uniforms[h] >= p
                h += 1
            mask[k] = keep
            kept += keep
    else:
        for k in range(count):
            mask[k] = hit[k]
            kept += hit[k]
    if kept != n:
        raise ValueError("n is not the number of returns")
    ranges = np.empty(n, dtype=np.float32)
    world = np.empty((3, n), dtype=np.float32)
    w0, w1, w2 = world[0], world[1], world[2]
    keep_a, dist_a, dirs_a = mask.ctypes.data, distance.ctypes.data, dirs.ctypes.data
    r_a, w0_a, w1_a, w2_a = ranges.ctypes.data, w0.ctypes.data, w1.ctypes.data, w2.ctypes.data
    i = 0
    blocks = count // BLOCK
    for b in range(blocks):
        k = b * BLOCK
        i += _compress_block(keep_a + k, dist_a + 8 * k, dirs_a + 12 * k, r_a + 4 * i,
                             w0_a + 4 * i, w1_a + 4 * i, w2_a + 4 * i, min_range_m)
    for k in range(blocks * BLOCK, count):  # the last partial block
        if mask[k]:
            ranges[i] = distance[k] + min_range_m
            w0[i], w1[i], w2[i] = dirs[k, 0], dirs[k, 1], dirs[k, 2]
            i += 1
    o0, o1, o2 = np.float32(origin[0]), np.float32(origin[1]), np.float32(origin[2])
    if sigma > 0:
        noise = np.empty(n + (n & 1), dtype=np.float32)  # with gaussian_f32's spare slot
        gaussian_f32(noise_uniforms, n, sigma, noise)
        lo = np.float32(min_range_m)
        for i in range(n):
            r = max(ranges[i] + noise[i], lo)
            ranges[i] = r
            w0[i] = o0 + r * w0[i]
            w1[i] = o1 + r * w1[i]
            w2[i] = o2 + r * w2[i]
    else:
        for i in range(n):
            r = ranges[i]
            w0[i] = o0 + r * w0[i]
            w1[i] = o1 + r * w1[i]
            w2[i] = o2 + r * w2[i]
    return mask, ranges, world
