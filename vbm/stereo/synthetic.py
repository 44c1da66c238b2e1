"""Exact renderings of a textured seabed plane seen by a stereo rig, for tests and benchmarks.

A plane z_W = d carries a texture; each pinhole camera's image is the texture warped by the
plane-induced homography H = K (R_cw G + t_cw e3ᵀ), G mapping texture pixels to the plane,
which is exact for a plane. The default rig is the paper's (seed 000 §4.1): baseline 323.4 mm,
both cameras toed in 14°, f = 4.2 mm at 5.365 µm pixels (≈ 783 px), 800 mm to the seabed.
"""
from __future__ import annotations

import cv2
import numpy as np

from vbm.camera.base import CameraModel
from vbm.camera.pinhole import PinholeCamera
from vbm.camera.rig import StereoRig

PAPER_FOCAL_PX = 4.2 / 0.005365


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def paper_rig(width: int = 640, height: int = 480, baseline: float = 0.3234,
              toe_in_deg: float = 14.0, focal_px: float = PAPER_FOCAL_PX) -> tuple[StereoRig, np.ndarray, np.ndarray]:
    """The paper's rig: (StereoRig, T_HL, T_HR) with the cameras' poses in the rig-centre frame Σ_H."""
    cam = PinholeCamera(width, height, focal_px, focal_px, (width - 1) / 2.0, (height - 1) / 2.0)
    a = np.radians(toe_in_deg)
    T_HL = np.eye(4)
    T_HL[:3, :3] = rot_y(a)          # the left camera turns its axis towards +x (inwards)
    T_HL[:3, 3] = [-baseline / 2, 0.0, 0.0]
    T_HR = np.eye(4)
    T_HR[:3, :3] = rot_y(-a)
    T_HR[:3, 3] = [baseline / 2, 0.0, 0.0]
    T_RL = np.linalg.inv(T_HR) @ T_HL
    return StereoRig(cam, cam, T_RL[:3, :3], T_RL[:3, 3]), T_HL, T_HR


def seabed_texture(rng: np.random.Generator, width: int = 2400, height: int = 1800) -> np.ndarray:
    """A colourful multi-scale texture (BGR uint8): smooth colour fields plus blobs, like sand and weed."""
    img = np.zeros((height, width, 3), np.float32)
    for sigma, amp in ((60.0, 60.0), (18.0, 45.0), (5.0, 30.0), (1.5, 12.0)):
        small = (max(2, int(width / sigma / 2)), max(2, int(height / sigma / 2)))
        noise = rng.standard_normal((small[1], small[0], 3)).astype(np.float32)
        up = cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
        img += amp * up / (up.std() + 1e-6)
    img += np.array([110.0, 120.0, 90.0], np.float32)  # a greenish-brown base
    out = np.clip(img, 0, 255).astype(np.uint8)
    for _ in range(int(width * height / 20000)):
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        ax = (int(rng.integers(4, 30)), int(rng.integers(4, 30)))
        col = tuple(int(v) for v in rng.integers(0, 256, 3))
        cv2.ellipse(out, c, ax, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
    return cv2.GaussianBlur(out, (0, 0), 1.0)


class PlaneScene:
    """The plane z_W = ``depth`` textured with ``texture`` at ``resolution`` m per texture pixel, centred on the origin."""

    def __init__(self, texture: np.ndarray, resolution: float, depth: float, centre_xy: tuple[float, float] = (0.0, 0.0)):
        self.texture = texture
        self.resolution = float(resolution)
        self.depth = float(depth)
        h, w = texture.shape[:2]
        r = self.resolution
        # G: texture pixel (a, b, 1) -> plane point (X, Y, d)
        self.G = np.array([[r, 0.0, centre_xy[0] - r * (w - 1) / 2.0],
                           [0.0, r, centre_xy[1] - r * (h - 1) / 2.0],
                           [0.0, 0.0, self.depth]])

    def render(self, cam: CameraModel, T_wc: np.ndarray, noise_sigma: float = 0.0,
               rng: np.random.Generator | None = None, gain: float = 1.0) -> np.ndarray:
        """The image (BGR uint8) of camera ``cam`` at pose ``T_wc`` (camera-to-world).

        A pinhole camera by the plane's homography; any other model (a lens with distortion, a
        flat port) by casting every pixel's exact ray (``cam.unproject``) onto the plane.
        """
        if isinstance(cam, PinholeCamera):
            T_cw = np.linalg.inv(T_wc)
            M = T_cw[:3, :3] @ self.G
            M[:, 2] += T_cw[:3, 3]      # the plane point's homogeneous 1 carries the translation
            H = cam.K @ M
            img = cv2.warpPerspective(self.texture, H, (cam.width, cam.height), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        else:
            img = self._raycast(cam, T_wc)
        if gain != 1.0 or noise_sigma > 0:
            f = img.astype(np.float32) * gain
            if noise_sigma > 0:
                f += (rng or np.random.default_rng(0)).normal(0.0, noise_sigma, f.shape).astype(np.float32)
            img = np.clip(f + 0.5, 0, 255).astype(np.uint8)
        return img

    def _raycast(self, cam: CameraModel, T_wc: np.ndarray) -> np.ndarray:
        """Texture seen through each pixel's ray: origin o + λ d meets z_W = depth (bilinear, as the homography)."""
        w, h = cam.width, cam.height
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        o, d = cam.unproject(np.stack([u.ravel(), v.ravel()], axis=1))
        o = o @ T_wc[:3, :3].T + T_wc[:3, 3]
        d = d @ T_wc[:3, :3].T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (self.depth - o[:, 2]) / d[:, 2]
            X = o + np.where(lam > 0, lam, np.nan)[:, None] * d
        G = self.G
        a = np.nan_to_num((X[:, 0] - G[0, 2]) / G[0, 0], nan=-1e6).reshape(h, w).astype(np.float32)
        b = np.nan_to_num((X[:, 1] - G[1, 2]) / G[1, 1], nan=-1e6).reshape(h, w).astype(np.float32)
        return cv2.remap(self.texture, a, b, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))

    def render_pair(self, rig: StereoRig, T_HL: np.ndarray, T_wh: np.ndarray, noise_sigma: float = 0.0,
                    rng: np.random.Generator | None = None, right_gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) images with the rig centre Σ_H at world pose ``T_wh``."""
        T_wl = T_wh @ T_HL
        T_wr = T_wl @ np.linalg.inv(rig.T_right_left)
        return (self.render(rig.left, T_wl, noise_sigma, rng),
                self.render(rig.right, T_wr, noise_sigma, rng, gain=right_gain))


def rig_pose(x: float, y: float, z: float, e3: float) -> np.ndarray:
    """T_wh of the rig centre at (x, y, z) turned by ε3 (rad) about the viewing axis z."""
    T = np.eye(4)
    T[:3, :3] = rot_z(e3)
    T[:3, 3] = [x, y, z]
    return T


def paper_path(background: str, fps: float = 30.0, speed_m_s: float = 0.05, turn_deg_s: float = 10.0,
               hold_s: float = 0.5) -> np.ndarray:
    """Rig-centre poses [N,4] = (x, y, z, ε3) of the paper's motions (§4.1), starting at the origin.

    A: 250 mm +x, 150 mm +y, 250 mm −x, 150 mm −y; B: −20° then +40° about z, not moving.
    Constant speed on each leg, with ``hold_s`` still at the start and the end.
    """
    if background.upper() == "A":
        corners = [(0, 0, 0, 0), (0.25, 0, 0, 0), (0.25, 0.15, 0, 0), (0, 0.15, 0, 0), (0, 0, 0, 0)]
        rate = speed_m_s
    elif background.upper() == "B":
        corners = [(0, 0, 0, 0), (0, 0, 0, np.radians(-20)), (0, 0, 0, np.radians(20))]
        rate = np.radians(turn_deg_s)
    else:
        raise ValueError(f"background must be 'A' or 'B', got {background!r}")
    hold = int(round(hold_s * fps))
    out = [np.array(corners[0], float)] * (hold + 1)
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = np.array(a, float), np.array(b, float)
        length = np.linalg.norm(b[:3] - a[:3]) if background.upper() == "A" else abs(b[3] - a[3])
        n = max(1, int(round(length / rate * fps)))
        out += [a + (b - a) * k / n for k in range(1, n + 1)]
    out += [out[-1]] * hold
    return np.stack(out)


def make_paper_dataset(out_dir, background: str, seed: int = 0, fps: float = 30.0, noise_sigma: float = 2.0,
                       width: int = 640, height: int = 480) -> dict:
    """Render the paper's experiment as a dataset folder like ``vbm simulate``'s: video.mp4 (left),
    right.mp4, rig_true.yaml and ground_truth.csv (left-camera T_wc, world = the seabed frame
    under the rig's start). Returns {"path", "frames", "rig"}.
    """
    from pathlib import Path

    from vbm.io.camera_file import save_rig
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv
    from vbm.io.video import VideoWriter

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rig, T_HL, _ = paper_rig(width, height)
    # background A: coarse, colourful cloth; B: a finer, greyer one
    tex = seabed_texture(rng, 3000, 2200)
    if background.upper() == "B":
        tex = cv2.addWeighted(tex, 0.6, np.full_like(tex, 128), 0.4, 0)
    path = paper_path(background, fps)
    centre = (0.125, 0.075) if background.upper() == "A" else (0.0, 0.0)
    scene = PlaneScene(tex, 0.0005, 0.8, centre_xy=centre)
    T_wl = []
    with VideoWriter(out / "video.mp4", fps, (width, height)) as wl, \
            VideoWriter(out / "right.mp4", fps, (width, height)) as wr:
        for p in path:
            T_wh = rig_pose(*p)
            left, right = scene.render_pair(rig, T_HL, T_wh, noise_sigma, rng, right_gain=0.95)
            wl.write(left)
            wr.write(right)
            T_wl.append(T_wh @ T_HL)
    save_rig(out / "rig_true.yaml", rig)
    n = len(path)
    table = trajectory_table(np.arange(n), np.arange(n) / fps, np.stack(T_wl), ["tracked"] * n)
    write_trajectory_csv(out / "ground_truth.csv", table)
    return {"path": out, "frames": n, "rig": rig}
