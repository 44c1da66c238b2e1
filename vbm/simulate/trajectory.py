"""Smooth camera motions as continuous functions of time, so every frame's T_wc is exact.

Each motion has ``poses(t[N]) -> T_wc[N,4,4]`` (camera-to-world, OpenCV camera axes).
Hand-held motion is a clamped cubic spline through waypoints plus band-limited jitter
(a sum of sinusoids, like the 0.1–2 Hz sway of a hand); the manipulator moves of the
stereo experiment are minimum-jerk segments (Flash & Hogan, J. Neurosci. 1985); the AUV
follows a lawn-mower pattern at constant speed with terrain-following altitude.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy.interpolate import CubicSpline

from vbm.errors import ConfigError


def rot_x(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = 1
    R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = c, -s, s, c
    return R


def rot_y(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 1, 1] = 1
    R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2] = c, s, -s, c
    return R


def rot_z(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 2, 2] = 1
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    return R


# Camera looking straight down in a z-up world: x_c = +x, y_c = −y, z_c = −z.
LOOK_DOWN = np.diag([1.0, -1.0, -1.0])


def make_poses(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Stack rotations [N,3,3] and positions [N,3] into T [N,4,4]."""
    T = np.zeros((len(p), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


@dataclass
class Jitter:
    """Band-limited smooth noise: a sum of sinusoids with random frequencies in [f_lo, f_hi] Hz."""

    freqs: np.ndarray   # [k, dims]
    phases: np.ndarray  # [k, dims]
    amps: np.ndarray    # [dims], rms amplitude per dimension

    @classmethod
    def make(cls, rng: np.random.Generator, amps: np.ndarray, band: tuple[float, float], n: int = 6) -> "Jitter":
        amps = np.asarray(amps, float)
        f = np.exp(rng.uniform(np.log(band[0]), np.log(band[1]), (n, len(amps))))
        ph = rng.uniform(0, 2 * np.pi, (n, len(amps)))
        return cls(f, ph, amps)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)[:, None, None]
        # 1/f weighting: slow sway is larger than fast shake; normalised to unit rms per sinusoid sum.
        w = 1.0 / self.freqs
        w = w / np.sqrt(0.5 * np.sum(w * w, axis=0, keepdims=True))
        return np.sum(w * np.sin(2 * np.pi * self.freqs * t + self.phases), axis=1) * self.amps


class HandheldMotion:
    """A hand moving a camera over a scene: a spline through waypoints plus sway and shake.

    The camera looks down (``LOOK_DOWN``) tilted by ``tilt_deg`` jitter about its own x/y axes.
    """

    def __init__(self, waypoints: np.ndarray, duration: float, rng: np.random.Generator,
                 pos_jitter_m: float, tilt_deg: float, yaw_deg: float, band: tuple[float, float],
                 start_yaw_deg: float = 0.0):
        W = np.asarray(waypoints, float)
        if W.ndim != 2 or W.shape[1] != 3 or len(W) < 2:
            raise ConfigError("expected at least two [x, y, z] waypoints", field="motion.waypoints")
        # Waypoint times proportional to the distance between them: a roughly constant speed.
        seg = np.linalg.norm(np.diff(W, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(np.maximum(seg, 1e-6))])
        self.knots = s / s[-1] * duration
        self.spline = CubicSpline(self.knots, W, bc_type="clamped")
        self.duration = float(duration)
        self.pos_jitter = Jitter.make(rng, [pos_jitter_m] * 3, band)
        self.rot_jitter = Jitter.make(rng, np.radians([tilt_deg, tilt_deg, yaw_deg]), band)
        self.start_yaw = np.radians(start_yaw_deg)

    def poses(self, t: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        p = self.spline(t)
        # Fade the jitter in over the first second so the camera starts at the first waypoint.
        fade = np.clip(t / 1.0, 0.0, 1.0)[:, None]
        p = p + self.pos_jitter(t) * fade
        ang = self.rot_jitter(t) * fade
        yaw = self.start_yaw + ang[:, 2]
        R = rot_z(yaw) @ LOOK_DOWN @ rot_x(ang[:, 0]) @ rot_y(ang[:, 1])
        return make_poses(R, p)


def _smooth(x: np.ndarray, k: int) -> np.ndarray:
    """Moving average with edge padding (k odd)."""
    if len(x) < 3:
        return x
    k = min(k, len(x) - (1 - len(x) % 2))
    k = max(1, k | 1)
    pad = np.pad(x, k // 2, mode="edge")
    return np.convolve(pad, np.ones(k) / k, mode="valid")


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk profile 10s³ − 15s⁴ + 6s⁵ on s ∈ [0, 1] (zero velocity and acceleration at both ends)."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10 - 15 * s + 6 * s * s)


class SegmentMotion:
    """Rigid moves of a body frame: each segment translates by ``move`` (body-start frame, m) and/or
    rotates by ``rotate_deg`` about the body z axis, with a minimum-jerk profile, then dwells.

    ``T_world_body0`` is the start pose; ``T_body_camera`` places the camera on the body.
    """

    def __init__(self, T_world_body0: np.ndarray, segments: list[dict[str, Any]],
                 T_body_camera: np.ndarray | None = None, start_dwell: float = 1.0):
        self.T0 = np.asarray(T_world_body0, float)
        self.Tbc = np.eye(4) if T_body_camera is None else np.asarray(T_body_camera, float)
        self.segs = []
        t = float(start_dwell)
        for i, sg in enumerate(segments):
            move = np.asarray(sg.get("move", [0, 0, 0]), float)
            rot = np.radians(float(sg.get("rotate_deg", 0.0)))
            dur = float(sg.get("duration", 0))
            dwell = float(sg.get("dwell", 0.0))
            if move.shape != (3,) or dur <= 0:
                raise ConfigError("expected move: [x, y, z] (m) and duration > 0 (s)", field=f"motion.segments[{i}]")
            self.segs.append((t, dur, move, rot))
            t += dur + dwell
        self.duration = t

    def body_poses(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        pos = np.zeros((len(t), 3))
        yaw = np.zeros(len(t))
        for t0, dur, move, rot in self.segs:
            s = min_jerk((t - t0) / dur)
            pos += s[:, None] * move
            yaw += s * rot
        T_b0_b = make_poses(rot_z(yaw), pos)
        return self.T0 @ T_b0_b

    def poses(self, t: np.ndarray) -> np.ndarray:
        return self.body_poses(t) @ self.Tbc


class LawnmowerMotion:
    """An AUV survey: parallel track lines joined by turns, optional cross lines, constant speed,
    terrain-following altitude from ``ground(x, y)``, heading along the path, gentle roll/pitch."""

    def __init__(self, waypoints_xy: np.ndarray, speed: float, ground: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 altitude: tuple[float, float], altitude_period: float, rng: np.random.Generator,
                 turn_radius: float, tilt_deg: float, band: tuple[float, float], follow_window_m: float):
        W = np.asarray(waypoints_xy, float)
        self.path = _rounded_path(W, turn_radius)
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.speed = float(speed)
        self.duration = self.s[-1] / self.speed
        self.ground = ground
        self.alt = altitude
        self.alt_period = float(altitude_period)
        self.alt_phase = rng.uniform(0, 2 * np.pi)
        self.rot_jitter = Jitter.make(rng, np.radians([tilt_deg, tilt_deg, tilt_deg * 0.5]), band)
        self.window = float(follow_window_m)
        # Terrain-following: the vehicle tracks a low-passed ground height (it cannot follow every rock).
        ds = 0.05
        s_dense = np.arange(0.0, self.s[-1] + ds, ds)
        xy = self._xy(s_dense)
        g = ground(xy[:, 0], xy[:, 1])
        k = max(1, int(self.window / ds)) | 1
        self._s_dense = s_dense
        self._g_smooth = _smooth(g, k)
        # Never closer than the minimum altitude to the highest ground near the track.
        self._g_max = _max_filter(g, k)

    def _xy(self, s: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(s, self.s, self.path[:, 0]), np.interp(s, self.s, self.path[:, 1])], 1)

    def poses(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        s = np.clip(t * self.speed, 0.0, self.s[-1])
        xy = self._xy(s)
        lo, hi = self.alt
        mid, amp = (lo + hi) / 2, (hi - lo) / 2
        alt = mid + amp * np.sin(2 * np.pi * t / self.alt_period + self.alt_phase)
        gs = np.interp(s, self._s_dense, self._g_smooth)
        gm = np.interp(s, self._s_dense, self._g_max)
        z = np.maximum(gs + alt, gm + lo * 0.8)
        # Heading from the path tangent, smoothed (a vehicle turns gradually).
        eps = 0.25
        a = self._xy(np.clip(s - eps, 0, self.s[-1]))
        b = self._xy(np.clip(s + eps, 0, self.s[-1]))
        heading = np.unwrap(np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0]))
        ang = self.rot_jitter(t)
        # Image top towards the bow: camera −y = forward. LOOK_DOWN has −y_c = +y world, so
        # rotate by heading − 90°.
        R = rot_z(heading - np.pi / 2 + ang[:, 2]) @ LOOK_DOWN @ rot_x(ang[:, 0]) @ rot_y(ang[:, 1])
        return make_poses(R, np.column_stack([xy, z]))


def _max_filter(x: np.ndarray, k: int) -> np.ndarray:
    from scipy.ndimage import maximum_filter1d
    return maximum_filter1d(x, size=k, mode="nearest")


def _rounded_path(W: np.ndarray, r: float, n_arc: int = 24) -> np.ndarray:
    """A polyline through waypoints with each interior corner replaced by a circular arc of radius ≤ r."""
    out = [W[0]]
    for i in range(1, len(W) - 1):
        a, b, c = W[i - 1], W[i], W[i + 1]
        u = (a - b) / (np.linalg.norm(a - b) + 1e-12)
        v = (c - b) / (np.linalg.norm(c - b) + 1e-12)
        cosang = np.clip(np.dot(u, v), -1, 1)
        ang = np.arccos(cosang)
        if ang < 1e-3 or ang > np.pi - 1e-3:
            out.append(b)
            continue
        d = r / np.tan(ang / 2)
        d = min(d, 0.45 * np.linalg.norm(a - b), 0.45 * np.linalg.norm(c - b))
        p0, p1 = b + u * d, b + v * d
        # Quadratic Bézier through the corner: tangent-continuous and close to a circular arc.
        s = np.linspace(0, 1, n_arc)[:, None]
        out.extend((1 - s) ** 2 * p0 + 2 * (1 - s) * s * b + s ** 2 * p1)
    out.append(W[-1])
    P = np.asarray(out)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(P, axis=0), axis=1) > 1e-9])
    return P[keep]
