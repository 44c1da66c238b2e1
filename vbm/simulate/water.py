"""Underwater image formation, the sensor, and the optional artefacts of real dive video.

Per colour channel c and in-water path length z (m) the camera sees (Akkaynak & Treibitz,
"A Revised Underwater Image Formation Model", CVPR 2018, Eq. 1–2):

    I_c = J_c · exp(−β^D_c · z) + B^∞_c · (1 − exp(−β^B_c · z)),

with different wide-band coefficients for the direct signal (β^D) and the backscatter
(β^B). The scene radiance J_c = ρ_c · E_c is the albedo ρ times the downwelling ambient
light at the point, E_c(d) = E0_c · exp(−K_d,c · d) at depth d below the surface (Beer–Lambert
diffuse attenuation; Akkaynak et al., "What is the space of attenuation coefficients in
underwater computer vision?", CVPR 2017), shaded for a sky-dome of diffuse light. The veiling
light B^∞ is scaled by the light at the camera's depth. Coefficient presets (clear, coastal,
turbid) are in ``configs/simulate/water.yaml``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vbm.errors import ConfigError


def _vec3(d: dict[str, Any], key: str, prefix: str, min_value: float = 0.0) -> np.ndarray:
    v = d.get(key)
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape == (1,):
        a = np.repeat(a, 3)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < min_value):
        raise ConfigError(f"expected three numbers ≥ {min_value:g} (red, green, blue), got {v!r}",
                          field=f"{prefix}.{key}")
    return a


@dataclass
class Medium:
    """The water (or air) between camera and scene and the ambient light.

    ``up`` is the world's upward unit vector and ``surface`` a point on the water surface, so
    a point's depth is ``dot(surface - p, up)``. In air all coefficients are zero.
    """

    beta_D: np.ndarray        # 1/m, direct-signal attenuation (R, G, B)
    beta_B: np.ndarray        # 1/m, backscatter coefficient
    B_inf: np.ndarray         # veiling light per unit ambient light at the camera
    K_d: np.ndarray           # 1/m, diffuse downwelling attenuation
    E0: np.ndarray            # ambient light just below the surface (relative units)
    ambient: float            # fraction of light reaching a surface facing sideways/down (sky-dome)
    up: np.ndarray
    surface: np.ndarray
    miss_radiance: np.ndarray  # what a ray that hits nothing sees in air (in water: B_inf)
    in_water: bool = True
    name: str = ""

    @classmethod
    def from_config(cls, water: dict[str, Any], light: dict[str, Any], up: np.ndarray, surface: np.ndarray,
                    prefix: str = "water") -> "Medium":
        """From a turbidity preset (``water.yaml`` entry) and a ``light:`` block."""
        if not isinstance(water, dict):
            raise ConfigError("expected a mapping of water coefficients", field=prefix)
        return cls(beta_D=_vec3(water, "beta_D", prefix), beta_B=_vec3(water, "beta_B", prefix),
                   B_inf=_vec3(water, "B_inf", prefix), K_d=_vec3(water, "K_d", prefix),
                   E0=_vec3(light, "E0", "light"), ambient=float(light.get("ambient", 0.4)),
                   up=np.asarray(up, float), surface=np.asarray(surface, float),
                   miss_radiance=np.zeros(3), in_water=True, name=str(water.get("name", "")))

    @classmethod
    def air(cls, light: dict[str, Any], up: np.ndarray, background: Any) -> "Medium":
        """No attenuation or backscatter; rays that miss see ``background`` radiance."""
        z = np.zeros(3)
        return cls(beta_D=z, beta_B=z, B_inf=z, K_d=z, E0=_vec3(light, "E0", "light"),
                   ambient=float(light.get("ambient", 0.4)), up=np.asarray(up, float), surface=np.zeros(3),
                   miss_radiance=np.asarray(background, float), in_water=False, name="air")

    def veiling_light(self, camera_position: np.ndarray) -> np.ndarray:
        """B^∞ at the camera's depth: the preset times the ambient light there."""
        if not self.in_water:
            return np.zeros(3)
        depth = max(0.0, float(np.dot(self.surface - camera_position, self.up)))
        return self.B_inf * self.E0 * np.exp(-self.K_d * depth)


@dataclass
class Sensor:
    """A small-pixel CMOS sensor: shot noise (Poisson ≈ Gaussian), read noise, 8-bit sRGB output.

    ``full_well`` electrons at saturation; ``read_noise`` electrons rms; ``exposure`` scales
    linear radiance to the fraction of full well (``None``: auto-exposure, set from the first frame
    so that the ``ae_percentile`` of luminance reaches ``ae_target``, then locked).
    """

    full_well: float
    read_noise: float
    exposure: float | None
    ae_target: float
    ae_percentile: float
    vignetting: float          # 0: none, 1: the full cos⁴ law of the lens
    blur_sigma_px: float       # optical point spread (Gaussian σ, px); also anti-aliases silhouettes
    awb_strength: float = 0.0  # auto white balance: 0 none, 1 full grey-world correction (locked after frame 0)
    vignetting_corner: float | None = None  # light lost at the image corner (0.35: 35 %); overrides ``vignetting``
    noise_dn: float = 0.0      # extra Gaussian noise σ in 8-bit grey levels after encoding (ADC, codec, fixed-pattern)
    ae_lock: bool = True       # auto-exposure set from the first frame and kept (video); False: metered every frame (stills)

    @classmethod
    def from_config(cls, d: dict[str, Any]) -> "Sensor":
        def f(key: str, lo: float = 0.0) -> float:
            v = d.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= lo:
                raise ConfigError(f"expected a number ≥ {lo:g}, got {v!r}", field=f"sensor.{key}")
            return float(v)
        exp = d.get("exposure", "auto")
        if exp != "auto" and (isinstance(exp, bool) or not isinstance(exp, (int, float)) or exp <= 0):
            raise ConfigError(f"expected 'auto' or a positive number, got {exp!r}", field="sensor.exposure")
        return cls(full_well=f("full_well", 1.0), read_noise=f("read_noise"),
                   exposure=None if exp == "auto" else float(exp), ae_target=f("ae_target", 1e-3),
                   ae_percentile=f("ae_percentile"), vignetting=f("vignetting"),
                   blur_sigma_px=f("blur_sigma_px"),
                   awb_strength=f("awb_strength") if "awb_strength" in d else 0.0,
                   vignetting_corner=f("vignetting_corner") if "vignetting_corner" in d else None,
                   noise_dn=f("noise_dn") if "noise_dn" in d else 0.0, ae_lock=_flag(d, "ae_lock", True))


def _flag(d: dict[str, Any], key: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise ConfigError(f"expected true or false, got {v!r}", field=f"sensor.{key}")
    return v


def load_water_presets(path) -> dict[str, dict[str, Any]]:
    """The turbidity presets of ``configs/simulate/water.yaml`` (name -> coefficients)."""
    from vbm.config import load_yaml

    d = load_yaml(path)
    presets = d.get("presets")
    if not isinstance(presets, dict) or not presets:
        raise ConfigError("expected a 'presets:' mapping of name -> coefficients", path=path, field="presets")
    return presets


def resolve_water(spec: Any, presets: dict[str, dict[str, Any]], field: str = "water") -> dict[str, Any]:
    """A water block: a preset name, or a mapping with optional ``preset:`` plus overriding coefficients."""
    if isinstance(spec, str):
        if spec not in presets:
            raise ConfigError(f"expected one of {', '.join(presets)}, got {spec!r}", field=field)
        return {"name": spec, **presets[spec]}
    if isinstance(spec, dict):
        base = {}
        if "preset" in spec:
            base = resolve_water(spec["preset"], presets, f"{field}.preset")
        return {**base, **{k: v for k, v in spec.items() if k != "preset"}}
    raise ConfigError(f"expected a preset name ({', '.join(presets)}) or a mapping, got {spec!r}", field=field)


# --- marine snow -----------------------------------------------------------------------------

def snow_particles(centre: np.ndarray, radius: float, cell: float, density: float, seed: int,
                   t: float, sink_speed: float, up: np.ndarray) -> np.ndarray:
    """World positions of marine-snow particles within ``radius`` of ``centre`` at time ``t``.

    Particles live on a hashed 3D grid of ``cell``-sized boxes (``density`` per m³), so the same
    particle is found again in every frame whatever the camera does; they sink at ``sink_speed``.
    """
    up = np.asarray(up, float)
    drift = -up * sink_speed * t
    c = np.asarray(centre, float) - drift               # particles' frame at t=0
    lo = np.floor((c - radius) / cell).astype(np.int64)
    hi = np.floor((c + radius) / cell).astype(np.int64)
    gx, gy, gz = np.meshgrid(*(np.arange(lo[i], hi[i] + 1) for i in range(3)), indexing="ij")
    cells = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1)
    per = max(1, int(round(density * cell ** 3)))
    out = []
    for k in range(per):
        h = _hash3(cells, seed * 1000 + k)
        u = (h[:, None] >> np.array([0, 21, 42], dtype=np.uint64)) & np.uint64(0x1FFFFF)
        frac = u.astype(np.float64) / float(0x1FFFFF)
        out.append((cells + frac) * cell)
    P = np.concatenate(out) + drift
    return P[np.linalg.norm(P - centre, axis=1) < radius]


def _hash3(cells: np.ndarray, seed: int) -> np.ndarray:
    """splitmix64 of the cell index and a seed: a reproducible random 64-bit word per cell."""
    with np.errstate(over="ignore"):
        x = (cells[:, 0].astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
             ^ cells[:, 1].astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
             ^ cells[:, 2].astype(np.uint64) * np.uint64(0x165667B19E3779F9)
             ^ np.uint64(seed & 0xFFFFFFFF) * np.uint64(0xD6E8FEB86659FD93))
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def timestamp_text(start_epoch: float, t: float) -> str:
    """A webcam-style date/time burn-in, e.g. ``2019-07-14 10:32:05.533``."""
    import datetime as _dt

    moment = _dt.datetime.fromtimestamp(start_epoch + t, tz=_dt.timezone.utc)
    return moment.strftime("%Y-%m-%d %H:%M:%S.") + f"{int(moment.microsecond / 1000):03d}"
