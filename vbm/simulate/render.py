"""Ray-cast renderer: each pixel's real (refracted) ray against the scene mesh, textured and shaded.

Per camera, the camera-frame rays of all pixels come once from ``camera.unproject`` (for a
flat port they start on the outer glass and are already refracted into the water, so the
non-single-viewpoint geometry is exact); per frame they are only rotated and translated.
Open3D's ``RaycastingScene`` (Embree) finds the hits; a numba kernel interpolates uv and
normals from the barycentric coordinates, samples the albedo with trilinear mip-mapping
(the level from the pixel's footprint on the surface), and applies ``water.py``'s image
formation. The sensor stage adds vignetting, optical blur, noise and 8-bit sRGB encoding.
"""
from __future__ import annotations

import math
import os
import warnings

import cv2
import numba as nb
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from vbm.camera.base import CameraModel
from vbm.simulate.scene import PackedScene, Scene
from vbm.simulate.water import Medium, Sensor, snow_particles

# numba's parallel kernels run on libgomp (its TBB is too old here), whose idle workers spin for
# milliseconds after each kernel by default. Here they spun through the Open3D (TBB) cast that follows,
# taking a core from Embree: ~15 % of the CPU per frame. Passive idle threads sleep instead. libgomp reads this
# when the first numba parallel call of the process loads it (importing numba does not); a setting
# made by the user is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

INVALID = np.uint32(0xFFFFFFFF)
LUMA = np.array([0.2126, 0.7152, 0.0722])      # Rec. 709 luminance of linear RGB
# numba falls back from an old TBB to its OpenMP/workqueue layer by itself; its notice about that is noise.
warnings.filterwarnings("ignore", message=".*TBB threading layer requires", category=nb.NumbaWarning)


# --- kernels ---------------------------------------------------------------------------------

@nb.njit(parallel=True, cache=True)
def _transform_rays(o_cam, d_cam, R, t, out):  # pragma: no cover - numba
    """out[i] = (R o + t, R d) as float32 for Open3D."""
    n = o_cam.shape[0]
    for i in nb.prange(n):
        for r in range(3):
            out[i, r] = R[r, 0] * o_cam[i, 0] + R[r, 1] * o_cam[i, 1] + R[r, 2] * o_cam[i, 2] + t[r]
            out[i, 3 + r] = R[r, 0] * d_cam[i, 0] + R[r, 1] * d_cam[i, 1] + R[r, 2] * d_cam[i, 2]


@intrinsic
def _float_bits(typingctx, x):  # pragma: no cover - numba
    """The IEEE-754 bit pattern of a float64 as an int64 (a register move, no memory)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@nb.njit(inline="always", cache=True)
def _log2_approx(x):  # pragma: no cover - numba
    """log2(x) for a normal x > 0 within 0.008 (mip-level selection): exponent bits + a quadratic in the mantissa."""
    b = _float_bits(x)
    e = ((b >> 52) & 0x7FF) - 1023
    # f = mantissa − 1 ∈ [0, 1): log2(1 + f) ≈ f + 0.3466 f (1 − f), the minimax coefficient (no libm call).
    f = (b & 0xFFFFFFFFFFFFF) * (1.0 / 4503599627370496.0)
    return e + f + 0.3466 * f * (1.0 - f)


@nb.njit(inline="always", cache=True)
def _texel_pair(u, n, wrap):  # pragma: no cover - numba
    """Neighbouring texels (a, b) around coordinate u of an n-texel axis and the weight of b.

    Texel centres sit at (i + 0.5) / n: x = u n − 0.5. A wrapped texture's u is already in [0, 1]
    (``_shade`` reduces it once for all levels), so x ∈ [−0.5, n − 0.5] and wrapping is two compares.
    """
    x = u * n - 0.5
    x0 = math.floor(x)
    f = x - x0
    a = int(x0)
    b = a + 1
    if wrap:
        if a < 0:
            a = n - 1
        if b >= n:
            b = 0
    else:
        if a < 0:
            a = 0
        if b < 0:
            b = 0
        if a > n - 1:
            a = n - 1
        if b > n - 1:
            b = n - 1
    return a, b, f


_U1 = np.uint64(1)
_U2 = np.uint64(2)


@nb.njit(inline="always", cache=True)
def _bilinear_rgb(tex, off, w, h, wrap, u, v, lut, weight):  # pragma: no cover - numba
    """weight × the bilinear linear-RGB albedo at (u, v) of one mip level, as (r, g, b)."""
    xa, xb, fx = _texel_pair(u, w, wrap)
    ya, yb, fy = _texel_pair(v, h, wrap)
    w00 = (1 - fx) * (1 - fy) * weight
    w10 = fx * (1 - fy) * weight
    w01 = (1 - fx) * fy * weight
    w11 = fx * fy * weight
    # Unsigned indices: numba then skips its negative-index wraparound on each of the 12 loads (−8 %).
    i00 = np.uint64(off + (ya * w + xa) * 3)
    i10 = np.uint64(off + (ya * w + xb) * 3)
    i01 = np.uint64(off + (yb * w + xa) * 3)
    i11 = np.uint64(off + (yb * w + xb) * 3)
    r = w00 * lut[tex[i00]] + w10 * lut[tex[i10]] + w01 * lut[tex[i01]] + w11 * lut[tex[i11]]
    g = w00 * lut[tex[i00 + _U1]] + w10 * lut[tex[i10 + _U1]] + w01 * lut[tex[i01 + _U1]] + w11 * lut[tex[i11 + _U1]]
    b = w00 * lut[tex[i00 + _U2]] + w10 * lut[tex[i10 + _U2]] + w01 * lut[tex[i01 + _U2]] + w11 * lut[tex[i11 + _U2]]
    return r, g, b


@nb.njit(inline="always", cache=True)
def _table_index(x, scale, n):  # pragma: no cover - numba
    """Sample index k and fraction r of x ≥ 0 in a table of n + 1 uniform samples (x·scale = index)."""
    f = x * scale
    if f >= n:
        return n - 1, 1.0
    k = int(f)
    return k, f - k


# Fast-math without nnan/ninf: misses are detected with isfinite.
_FAST = {"nsz", "arcp", "contract", "afn", "reassoc"}


# Pixels are shaded in blocks, in two passes: geometry (normal, footprint, mip level) first, then
# the texture fetches and the medium's tables. Each fetch then depends only on a few values already
# in the block's scratch arrays, not on a long chain of loads and divisions, so the CPU overlaps the
# fetches of consecutive pixels (_shade: 27 -> 18 ms per frame on 1 Xeon core, with the cheaper
# level and wrap below).
_SHADE_BLOCK = 256


@nb.njit(parallel=True, cache=True, fastmath=_FAST)
def _shade(rays, t_hit, prim, bary, pix_angle, valid, faces, uv, normals, face_mat, tex, tex_off, tex_w, tex_h,
           tex_levels, mat_texel, mat_wrap, lut, up, surface_d, ambient, tab_t, t_scale, tab_d,
           d_scale, miss, lod_bias, caus, caus_ax, out, depth_out):  # pragma: no cover - numba
    """Linear radiance out[i, rgb] and in-water path length depth_out[i] of every pixel ray.

    ``caus`` [n, n] is a periodic caustic irradiance map (mean 1; 1 × 1: none) that scales the
    downwelling (non-ambient) light at a hit point p; its cell is (p · caus_ax[0:3], p · caus_ax[3:6]).

    tab_t[k] = (exp(−β^D_c t_k), B_c (1 − exp(−β^B_c t_k))) for c = r, g, b at t_k = k / t_scale and
    tab_d[k, c] = E0_c exp(−K_d,c d_k) at depth d_k = k / d_scale: the exponentials of the image
    formation model, tabulated per frame (linear interpolation: relative error < 1e-5).
    """
    n = t_hit.shape[0]
    nt = tab_t.shape[0] - 1
    nd = tab_d.shape[0] - 1
    nblk = (n + _SHADE_BLOCK - 1) // _SHADE_BLOCK
    nc = caus.shape[0]
    for blk in nb.prange(nblk):
        i0 = blk * _SHADE_BLOCK
        i1 = min(n, i0 + _SHADE_BLOCK)
        s_m = np.empty(_SHADE_BLOCK, np.int32)        # material, −1: no texture (miss, invalid)
        s_l = np.empty(_SHADE_BLOCK, np.int32)        # finer mip level
        s_f = np.empty((_SHADE_BLOCK, 3))             # u, v, weight of the coarser level
        s_e = np.empty((_SHADE_BLOCK, 3))             # ray length t, depth, sky term
        # Pass 1: geometry and mip level; misses and invalid pixels are finished here.
        for i in range(i0, i1):
            j = i - i0
            t = t_hit[i]
            f = prim[i]
            s_m[j] = -1
            if not valid[i]:
                for c in range(3):
                    out[i, c] = 0.0
                depth_out[i] = np.inf
                continue
            if f == 0xFFFFFFFF or not np.isfinite(t):
                for c in range(3):
                    out[i, c] = miss[c]
                depth_out[i] = np.inf
                continue
            a = faces[f, 0]
            b = faces[f, 1]
            cidx = faces[f, 2]
            bu = bary[i, 0]
            bv = bary[i, 1]
            w0 = 1.0 - bu - bv
            tu = w0 * uv[a, 0] + bu * uv[b, 0] + bv * uv[cidx, 0]
            tv = w0 * uv[a, 1] + bu * uv[b, 1] + bv * uv[cidx, 1]
            nx = w0 * normals[a, 0] + bu * normals[b, 0] + bv * normals[cidx, 0]
            ny = w0 * normals[a, 1] + bu * normals[b, 1] + bv * normals[cidx, 1]
            nz = w0 * normals[a, 2] + bu * normals[b, 2] + bv * normals[cidx, 2]
            nn = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-20
            nx /= nn
            ny /= nn
            nz /= nn
            dx = rays[i, 3]
            dy = rays[i, 4]
            dz = rays[i, 5]
            cosi = nx * dx + ny * dy + nz * dz
            if cosi > 0:  # we see the back of the surface: shade the side facing the camera
                nx, ny, nz, cosi = -nx, -ny, -nz, -cosi
            cosi = -cosi
            # Footprint of the pixel on the surface (m) -> mip level (Williams, SIGGRAPH 1983).
            foot = t * pix_angle[i] / max(cosi, 0.2)
            m = face_mat[f]
            lod = _log2_approx(max(foot / mat_texel[m], 1e-6)) + lod_bias
            nl = tex_levels[m]
            if lod < 0.0:
                lod = 0.0
            if lod > nl - 1:
                lod = nl - 1.0
            l0 = int(lod)
            if mat_wrap[m] != 0:
                tu -= math.floor(tu)
                tv -= math.floor(tv)
            s_m[j] = m
            s_l[j] = l0
            s_f[j, 0] = tu
            s_f[j, 1] = tv
            s_f[j, 2] = lod - l0
            px = rays[i, 0] + t * dx
            py = rays[i, 1] + t * dy
            pz = rays[i, 2] + t * dz
            depth = surface_d - (px * up[0] + py * up[1] + pz * up[2])
            if depth < 0.0:
                depth = 0.0
            nup = nx * up[0] + ny * up[1] + nz * up[2]
            direct = (1.0 - ambient) * max(nup, 0.0)
            if nc > 1 and direct > 0.0:
                cx = px * caus_ax[0] + py * caus_ax[1] + pz * caus_ax[2] - 0.5
                cy = px * caus_ax[3] + py * caus_ax[4] + pz * caus_ax[5] - 0.5
                fx0 = math.floor(cx)
                fy0 = math.floor(cy)
                wx = cx - fx0
                wy = cy - fy0
                ia = int(fx0) % nc
                ja = int(fy0) % nc
                ib = (ia + 1) % nc
                jb = (ja + 1) % nc
                direct *= ((1 - wx) * (1 - wy) * caus[ja, ia] + wx * (1 - wy) * caus[ja, ib]
                           + (1 - wx) * wy * caus[jb, ia] + wx * wy * caus[jb, ib])
            sky = ambient + direct
            s_e[j, 0] = t
            s_e[j, 1] = depth
            s_e[j, 2] = sky
            depth_out[i] = t
        # Pass 2: trilinear albedo ρ and the medium's tables.
        for i in range(i0, i1):
            j = i - i0
            m = s_m[j]
            if m < 0:
                continue
            l0 = s_l[j]
            tu = s_f[j, 0]
            tv = s_f[j, 1]
            fl = s_f[j, 2]
            wrap = mat_wrap[m] != 0
            ar, ag, ab = _bilinear_rgb(tex, tex_off[m, l0], tex_w[m, l0], tex_h[m, l0], wrap, tu, tv, lut, 1.0 - fl)
            if fl > 0.0:
                l1 = min(l0 + 1, tex_levels[m] - 1)
                br, bg, bb = _bilinear_rgb(tex, tex_off[m, l1], tex_w[m, l1], tex_h[m, l1], wrap, tu, tv, lut, fl)
                ar += br
                ag += bg
                ab += bb
            # Akkaynak & Treibitz CVPR 2018, Eq. 1: direct signal + backscatter, with J = ρ E(depth).
            t = s_e[j, 0]
            kt, rt = _table_index(t, t_scale, nt)
            kd, rd = _table_index(s_e[j, 1], d_scale, nd)
            sky = s_e[j, 2]
            st = 1.0 - rt
            sd = 1.0 - rd
            for c in range(3):
                alb = ar if c == 0 else (ag if c == 1 else ab)
                E = (tab_d[kd, c] * sd + tab_d[kd + 1, c] * rd) * sky
                att = tab_t[kt, c] * st + tab_t[kt + 1, c] * rt
                back = tab_t[kt, 3 + c] * st + tab_t[kt + 1, 3 + c] * rt
                out[i, c] = alb * E * att + back


@nb.njit(inline="always", cache=True)
def _mix64(x):  # pragma: no cover - numba
    # splitmix64 finaliser (Steele, Lea & Flood, OOPSLA 2014): counter -> well-mixed 64-bit word.
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@nb.njit(cache=True)
def _splat_snow(lin, depth, px, ok, pc, f, size, defocus, brightness, B, beta_D):  # pragma: no cover - numba
    """Adds one Gaussian spot per visible particle (camera-frame ``pc``, pixel ``px``) to ``lin``, in place."""
    h, w = depth.shape
    amp = np.empty(3, np.float32)
    # Serial on purpose: overlapping spots must be summed in the same order every run (bit-identical
    # frames); ~100 small spots a frame cost far less than a thread launch. Rounding to float32 at the
    # spot weight, the amplitude and the quotient keeps frames bit-identical to those already rendered.
    for i in range(px.shape[0]):
        u, v = px[i, 0], px[i, 1]
        if not ok[i] or not (0.0 <= u < w and 0.0 <= v < h):
            continue
        r = math.sqrt(pc[i, 0] * pc[i, 0] + pc[i, 1] * pc[i, 1] + pc[i, 2] * pc[i, 2])
        if depth[int(v), int(u)] < r:
            continue
        # Apparent radius: the particle's size over range plus a defocus blur that grows as the
        # particle nears the port (blur circle ∝ aperture/range for a lens focused far away).
        rad = max(0.6, size * f / r + defocus * f / max(r, 1e-3) * 1e-3)
        # A particle scatters the ambient light (∝ the veiling light B) towards the camera,
        # attenuated like any direct signal on the way.
        for c in range(3):
            amp[c] = np.float32(brightness * B[c] * math.exp(-beta_D[c] * r))
        norm = np.float32(max(1.0, rad * rad / 4))
        x0, x1 = int(max(0.0, u - 3 * rad)), int(min(float(w), u + 3 * rad + 1))
        y0, y1 = int(max(0.0, v - 3 * rad)), int(min(float(h), v + 3 * rad + 1))
        two_r2 = 2 * rad * rad
        for y in range(y0, y1):
            dy2 = (y - v) ** 2
            for x in range(x0, x1):
                g = np.float32(math.exp(-((x - u) ** 2 + dy2) / two_r2))
                for c in range(3):
                    lin[y, x, c] += (g * amp[c]) / norm


# sRGB encoding through a table over linear values: 16384 steps keep the darkest codes within
# 0.2 of the exact value (the sRGB curve's slope is 12.92 there).
_ENC_N = 16384


def _encode_table() -> np.ndarray:
    v = np.arange(_ENC_N, dtype=np.float64) / (_ENC_N - 1)
    s = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1 / 2.4) - 0.055)
    return np.floor(s * 255.0 + 0.5).astype(np.uint8)


ENCODE_LUT = _encode_table()


@nb.njit(parallel=True, cache=True)
def _sensor(lin, vignette, exposure, full_well, read_noise, noise_dn, key, enc, out):  # pragma: no cover - numba
    """Linear radiance [H,W,3] -> noisy 8-bit sRGB BGR; the noise is a pure function of (key, pixel).

    ``noise_dn`` > 0 adds Gaussian noise of that σ (grey levels) after encoding: the noise floor
    of cheap cameras (ADC, fixed pattern, codec) that does not scale with the signal.
    """
    h, w = lin.shape[0], lin.shape[1]
    nenc = enc.shape[0] - 1
    rn2 = read_noise * read_noise
    for y in nb.prange(h):
        for x in range(w):
            for c in range(3):
                e = lin[y, x, c] * vignette[y, x] * exposure[c] * full_well      # electrons
                if e < 0.0:
                    e = 0.0
                r = _mix64(key ^ (np.uint64((y * w + x) * 3 + c) * np.uint64(0x9E3779B97F4A7C15)))
                # Irwin–Hall: the sum of four 16-bit uniforms, centred and scaled to unit variance,
                # is Gaussian to within 1 % in the body of the distribution and needs no log/cos.
                s = 0.0
                for k in range(4):
                    s += float((r >> np.uint64(16 * k)) & np.uint64(0xFFFF))
                g = (s / 65535.0 - 2.0) * 1.7320508075688772
                # Shot noise (Poisson, variance = e) and read noise, Gaussian approximation.
                e += g * math.sqrt(e + rn2)
                v = e / full_well
                if v < 0.0:
                    v = 0.0
                if v > 1.0:
                    v = 1.0
                q = enc[np.uint64(v * nenc + 0.5)]    # unsigned: no wraparound test
                if noise_dn > 0.0:
                    r2 = _mix64(r ^ np.uint64(0xD1B54A32D192ED03))
                    s2 = 0.0
                    for k in range(4):
                        s2 += float((r2 >> np.uint64(16 * k)) & np.uint64(0xFFFF))
                    qf = float(q) + (s2 / 65535.0 - 2.0) * 1.7320508075688772 * noise_dn
                    q = np.uint8(min(255.0, max(0.0, qf + 0.5)))
                out[y, x, 2 - c] = q


# --- renderer --------------------------------------------------------------------------------

def pixel_angles(camera: CameraModel, pixels: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Angular size of each pixel (rad, geometric mean of the u and v steps) of the (water) rays."""
    _, du = camera.unproject(pixels + [1.0, 0.0])
    _, dv = camera.unproject(pixels + [0.0, 1.0])
    au = np.arccos(np.clip(np.sum(dirs * du, axis=1), -1.0, 1.0))
    av = np.arccos(np.clip(np.sum(dirs * dv, axis=1), -1.0, 1.0))
    a = np.sqrt(au * av)
    return np.where(np.isfinite(a), a, np.nanmedian(a)).astype(np.float32)


def lens_of(camera: CameraModel):
    """The central lens (the camera itself, or a flat-port camera's lens)."""
    return getattr(camera, "lens", camera)


def focal_in_water(camera: CameraModel) -> float:
    """Pixels per radian of a small object in the water near the axis (the apparent size of a
    particle: size · f / range). Behind a flat port the lens sees angles in the water magnified by
    n_water / n_air (Snell, small angles), so it is the lens' fx times that ratio, as the no-port
    lens of the same field of view; a central camera's own fx."""
    housing = getattr(camera, "housing", None)
    f = float(getattr(lens_of(camera), "fx", 500.0))
    return f * float(housing.n_water) / float(housing.n_air) if housing is not None else f


class Renderer:
    """Renders frames of one camera in one scene; rays are computed once here."""

    def __init__(self, scene: Scene, camera: CameraModel, medium: Medium, sensor: Sensor,
                 lod_bias: float = 0.0, packed: PackedScene | None = None, raycaster=None):
        import open3d.core as o3c

        self._o3c = o3c
        self.scene = scene
        self.camera = camera
        self.medium = medium
        self.sensor = sensor
        self.lod_bias = float(lod_bias)
        self.packed = packed if packed is not None else scene.build()
        self.raycaster = raycaster if raycaster is not None else scene.raycasting_scene()
        w, h = camera.width, camera.height
        px = camera.pixel_grid()
        o, d = camera.unproject(px)
        self.valid = np.all(np.isfinite(o), axis=1) & np.all(np.isfinite(d), axis=1)
        self.o_cam = np.ascontiguousarray(np.where(self.valid[:, None], o, 0.0))
        self.d_cam = np.ascontiguousarray(np.where(self.valid[:, None], d, [0.0, 0.0, 1.0]))
        self.pix_angle = pixel_angles(camera, px, self.d_cam)
        # Natural vignetting: cos⁴ of the chief-ray angle inside the lens (Ray, Applied
        # Photographic Optics, ch. 31), scaled by ``sensor.vignetting``.
        lens = lens_of(camera)
        xy = lens.undistort(px)
        cos4 = 1.0 / (1.0 + np.sum(xy * xy, axis=1)) ** 2
        strength = sensor.vignetting
        if sensor.vignetting_corner is not None:   # the strength that loses that fraction at the darkest corner
            strength = sensor.vignetting_corner / max(1e-9, 1.0 - float(np.min(cos4)))
        self.vignette = (1.0 - strength * (1.0 - cos4)).reshape(h, w).astype(np.float32)
        self._rays = np.zeros((len(px), 6), np.float32)
        # Ray lengths and depths are tabulated over the scene's extent (a longer ray counts as
        # that long: its direct signal is gone and its backscatter saturated long before).
        V = self.packed.vertices
        span = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))) + 1.0
        depth_span = span + max(0.0, float(np.max((medium.surface - V) @ medium.up)))
        self._n_tab = 8192
        self._t_scale = (self._n_tab - 1) / (2.0 * span)
        self._d_scale = (self._n_tab - 1) / depth_span
        self.exposure = sensor.exposure
        self.white_balance: np.ndarray | None = None    # per-channel gains, set with the exposure
        self.caustics = None                             # a vbm.simulate.caustics.Caustics, or none
        self._no_caustics = np.ones((1, 1), np.float32)
        # Two horizontal axes (perpendicular to up) along which the caustic map is laid out.
        e1 = np.cross(medium.up, [0.0, 1.0, 0.0])
        if np.linalg.norm(e1) < 0.5:
            e1 = np.cross(medium.up, [1.0, 0.0, 0.0])
        e1 = -e1 / np.linalg.norm(e1) if e1 @ [1.0, 0.0, 0.0] < 0 else e1 / np.linalg.norm(e1)
        self._caus_axes = np.stack([e1, np.cross(medium.up, e1)])

    # The two stages are public so that motion blur (several radiance images) and the
    # calibration renders can share them.
    def radiance(self, T_wc: np.ndarray, t: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Linear radiance [H,W,3] float32 and in-water ray length [H,W] (inf on a miss) at pose T_wc.

        ``t`` (s) is the time of the caustics, when there are any.
        """
        T = np.asarray(T_wc, dtype=np.float64)
        _transform_rays(self.o_cam, self.d_cam, np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3]),
                        self._rays)
        res = self.raycaster.cast_rays(self._o3c.Tensor.from_numpy(self._rays))
        t_hit = res["t_hit"].numpy()
        prim = res["primitive_ids"].numpy()
        bary = res["primitive_uvs"].numpy()
        p, m = self.packed, self.medium
        n = len(t_hit)
        out = np.empty((n, 3), np.float32)
        depth = np.empty(n, np.float32)
        B_cam = m.veiling_light(T[:3, 3])
        miss = B_cam if m.in_water else m.miss_radiance
        surface_d = float(np.dot(m.surface, m.up))
        tab_t, tab_d = self._tables(B_cam)
        if self.caustics is not None:
            caus = self.caustics.irradiance(float(t))
            caus_ax = (self._caus_axes * (caus.shape[0] / self.caustics.tile_m)).ravel()
        else:
            caus, caus_ax = self._no_caustics, np.zeros(6)
        _shade(self._rays, t_hit, prim, bary, self.pix_angle, self.valid, p.faces, p.uv, p.normals,
               p.face_material, p.tex_data, p.tex_offset, p.tex_w, p.tex_h, p.tex_levels, p.mat_texel,
               p.mat_wrap, p.lut, m.up.astype(np.float64), surface_d, float(m.ambient), tab_t, self._t_scale,
               tab_d, self._d_scale, np.asarray(miss, np.float64), self.lod_bias, caus, caus_ax, out, depth)
        h, w = self.camera.height, self.camera.width
        return out.reshape(h, w, 3), depth.reshape(h, w)

    def _tables(self, B_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tables of the model's exponentials over ray length [n, 6] and depth [n, 3] (see ``_shade``).

        One row per sample holds every channel, so a pixel's lookups share a cache line.
        """
        m = self.medium
        t = np.arange(self._n_tab)[:, None] / self._t_scale
        d = np.arange(self._n_tab)[:, None] / self._d_scale
        tab_t = np.hstack([np.exp(-t * m.beta_D), B_cam * (1.0 - np.exp(-t * m.beta_B))])
        tab_d = m.E0 * np.exp(-d * m.K_d)
        return tab_t, tab_d

    def auto_white_balance(self, lin: np.ndarray) -> np.ndarray:
        """Per-channel gains (grey-world, Buchsbaum 1980) raised to ``sensor.awb_strength``; luminance kept."""
        mean = np.maximum(lin.reshape(-1, 3).mean(axis=0), 1e-9)
        lum = float(LUMA @ mean)
        gains = (lum / mean) ** self.sensor.awb_strength
        return gains * lum / float(LUMA @ (gains * mean))

    def auto_exposure(self, lin: np.ndarray) -> float:
        """Exposure that puts the ``ae_percentile`` of (vignetted) luminance at ``ae_target`` of full well."""
        lum = (lin @ LUMA.astype(np.float32)) * self.vignette
        ref = float(np.percentile(lum, self.sensor.ae_percentile))
        return self.sensor.ae_target / max(ref, 1e-9)

    def expose(self, lin: np.ndarray, noise_key: int) -> np.ndarray:
        """Optical blur, vignetting, exposure, sensor noise and sRGB encoding: BGR uint8 [H,W,3]."""
        if self.white_balance is None:
            self.white_balance = (self.auto_white_balance(lin) if self.sensor.awb_strength > 0 else np.ones(3))
        if self.exposure is None or not self.sensor.ae_lock:
            self.exposure = self.auto_exposure(lin * self.white_balance.astype(np.float32))
        if self.sensor.blur_sigma_px > 0:
            lin = cv2.GaussianBlur(lin, (0, 0), self.sensor.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
        out = np.empty(lin.shape, np.uint8)
        _sensor(np.ascontiguousarray(lin, np.float32), self.vignette, float(self.exposure) * self.white_balance,
                float(self.sensor.full_well), float(self.sensor.read_noise), float(self.sensor.noise_dn),
                np.uint64(noise_key & 0xFFFFFFFFFFFFFFFF), ENCODE_LUT, out)
        return out

    def render(self, poses: np.ndarray, noise_key: int, snow: dict | None = None,
               snow_time: float = 0.0) -> np.ndarray:
        """A frame: the mean radiance over ``poses`` [k,4,4] (k > 1: motion blur), then the sensor.

        ``snow_time`` is the frame's time (s), for the marine snow and the caustics.
        """
        poses = np.asarray(poses, float).reshape(-1, 4, 4)
        acc = None
        for T in poses:
            lin, depth = self.radiance(T, snow_time)
            acc = lin if acc is None else acc + lin
        lin = acc / len(poses) if len(poses) > 1 else acc
        if snow:
            # radiance() allocates its image on every call, so no copy is needed to draw into it.
            self.add_snow(lin, depth, poses[len(poses) // 2], snow, snow_time)
        return self.expose(lin, noise_key)

    def add_snow(self, lin: np.ndarray, depth: np.ndarray, T_wc: np.ndarray, p: dict, t: float) -> None:
        """Marine snow: small bright particles lit by the ambient light, blurred when out of focus, in place."""
        m = self.medium
        centre = T_wc[:3, 3] + T_wc[:3, 2] * p["max_range"] / 2
        P = snow_particles(centre, p["max_range"] / 2 + 0.05, p["cell"], p["density"], int(p["seed"]), t,
                           p["sink_speed"], m.up)
        if len(P) == 0:
            return
        Pc = (P - T_wc[:3, 3]) @ T_wc[:3, :3]
        rng_ok = (Pc[:, 2] > p["min_range"]) & (np.linalg.norm(Pc, axis=1) < p["max_range"])
        Pc = Pc[rng_ok]
        px, ok = self.camera.project(Pc)
        _splat_snow(lin, np.ascontiguousarray(depth, np.float32), np.ascontiguousarray(px, np.float64),
                    np.ascontiguousarray(ok), np.ascontiguousarray(Pc, np.float64),
                    focal_in_water(self.camera), float(p["size"]), float(p["defocus"]),
                    float(p["brightness"]), np.asarray(m.veiling_light(T_wc[:3, 3]), np.float64),
                    np.asarray(m.beta_D, np.float64))
