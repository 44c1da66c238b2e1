"""A quick planar-seabed clip with exact poses, for the tracker's tests and benches.

A random multi-scale texture lies on the plane z = 0 (world z up); each frame is rendered
exactly by the plane-induced homography H = K [r1 r2 t] A (Hartley & Zisserman §13.1), so
tests need neither the full simulator nor files. The camera looks down (optical axis −z).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator, NamedTuple

import cv2
import numpy as np

from vbm.camera.pinhole import PinholeCamera
from vbm.geometry.lie import so3_exp


class SynthFrame(NamedTuple):
    index: int
    timestamp: float
    image: np.ndarray


def seabed_texture(size: int = 2048, seed: int = 0) -> np.ndarray:
    """BGR uint8 texture: multi-octave noise plus random blobs and stones (good corners)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for octave, amp in ((8, 1.0), (32, 0.6), (128, 0.4), (512, 0.25)):
        small = rng.random((octave, octave)).astype(np.float32)
        img += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    img = (img - img.min()) / (img.max() - img.min())
    img8 = (img * 170 + 40).astype(np.uint8)
    for _ in range(size * size // 700):
        c = rng.integers(0, size, 2)
        r = int(rng.integers(2, 10))
        v = int(rng.integers(0, 255))
        if rng.random() < 0.3:
            cv2.circle(img8, (int(c[0]), int(c[1])), r, v, -1, lineType=cv2.LINE_AA)
        else:  # stones with corners: random triangles and quadrilaterals
            k = int(rng.integers(3, 5))
            pts = (c + rng.normal(0, r, (k, 2))).astype(np.int32)
            cv2.fillPoly(img8, [pts], v, lineType=cv2.LINE_AA)
    bgr = cv2.merge([np.clip(img8 * 1.0 + 20, 0, 255).astype(np.uint8), img8,
                     (img8 * 0.6).astype(np.uint8)])
    return cv2.GaussianBlur(bgr, (3, 3), 0.7)


@dataclass
class PlanarClip:
    """Frames rendered from camera poses T_wc over a textured plane; iterate for frames."""

    camera: PinholeCamera
    T_wc: np.ndarray            # [N,4,4]
    fps: float = 30.0
    texture_size: int = 2048
    metres_per_texel: float = 0.004
    seed: int = 0
    noise: float = 2.0
    dark: Callable[[int], float] | None = None   # frame -> brightness factor (0 = black)

    def __post_init__(self) -> None:
        self.texture = seabed_texture(self.texture_size, self.seed)
        self.failed: list[int] = []

    def __len__(self) -> int:
        return len(self.T_wc)

    def render(self, i: int) -> np.ndarray:
        T_cw = np.linalg.inv(self.T_wc[i])
        s = self.metres_per_texel
        o = self.texture_size * s / 2
        A = np.array([[s, 0, -o], [0, s, -o], [0, 0, 1.0]])
        H = self.camera.K @ np.column_stack([T_cw[:3, 0], T_cw[:3, 1], T_cw[:3, 3]]) @ A
        img = cv2.warpPerspective(self.texture, H, self.camera.image_size, flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=(60, 50, 20))
        rng = np.random.default_rng(self.seed * 100003 + i)
        f = 1.0 if self.dark is None else float(self.dark(i))
        out = img.astype(np.float32) * f + rng.normal(0, self.noise, img.shape).astype(np.float32)
        return np.clip(out, 0, 255).astype(np.uint8)

    def __iter__(self) -> Iterator[SynthFrame]:
        for i in range(len(self.T_wc)):
            yield SynthFrame(i, i / self.fps, self.render(i))


def look_down_pose(x: float, y: float, height: float, yaw: float = 0.0, roll: float = 0.0,
                   pitch: float = 0.0) -> np.ndarray:
    """T_wc of a camera at (x, y, height) looking straight down (then yawed/tilted, rad)."""
    R_down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera z -> world -z
    R = so3_exp(np.array([0, 0, yaw])) @ R_down @ so3_exp(np.array([pitch, roll, 0]))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [x, y, height]
    return T


def survey_path(n: int, speed: float = 0.01, height: float = 1.5, wobble: float = 0.03) -> np.ndarray:
    """A gently curving survey line: n poses, ``speed`` m/frame, small roll/pitch wobble."""
    t = np.arange(n)
    x = -1.5 + speed * t
    y = 0.3 * np.sin(t / max(n, 1) * np.pi)
    h = height + 0.1 * np.sin(t / 40.0)
    return np.array([look_down_pose(x[i], y[i], h[i], yaw=0.1 * np.sin(t[i] / 50.0),
                                    roll=wobble * np.sin(t[i] / 13.0), pitch=wobble * np.cos(t[i] / 17.0))
                     for i in range(n)])


def rotation_then_translation(n_rot: int, n_trans: int, height: float = 1.5, speed: float = 0.012) -> np.ndarray:
    """Pure rotation (yaw about the optical centre) for n_rot frames, then a translation."""
    poses = [look_down_pose(0.0, 0.0, height, yaw=0.004 * i, roll=0.003 * i) for i in range(n_rot)]
    yaw0, roll0 = 0.004 * (n_rot - 1), 0.003 * (n_rot - 1)
    # the translation curves gently, so that a Sim(3) alignment of the path is well posed
    poses += [look_down_pose(speed * (i + 1), 0.5 * speed * (i + 1) ** 2 / max(n_trans, 1), height,
                             yaw=yaw0, roll=roll0) for i in range(n_trans)]
    return np.array(poses)


def default_camera() -> PinholeCamera:
    """640×480 pinhole with a 70° horizontal field of view."""
    return PinholeCamera(640, 480, 457.0, 457.0, 319.5, 239.5)


def loop_path(n: int, radius: float = 1.0, height: float = 1.2, turns: float = 1.15) -> np.ndarray:
    """A circle flown ``turns`` times (> 1 revisits the start: a loop to close), heading along the path."""
    a = np.linspace(0, 2 * np.pi * turns, n)
    return np.array([look_down_pose(radius * np.cos(t), radius * np.sin(t), height + 0.05 * np.sin(3 * t),
                                    yaw=t + np.pi / 2, roll=0.02 * np.sin(5 * t)) for t in a])


def lawnmower_path(n: int, speed: float = 0.01, height: float = 1.5, line_m: float = 5.0,
                   spacing_m: float = 0.7, lines: int = 6) -> np.ndarray:
    """Back-and-forth survey lines (constant heading, as a crabbing ROV), repeated as needed.

    The pattern covers ``lines`` lines of ``line_m`` m, ``spacing_m`` apart, then flies back
    over them, so a long run keeps revisiting the same seabed (bounded map, loop closures).
    """
    seg = []  # corner points of one pass up and back
    for i in range(lines):
        y = -spacing_m * (lines - 1) / 2 + i * spacing_m
        xs = (-line_m / 2, line_m / 2) if i % 2 == 0 else (line_m / 2, -line_m / 2)
        seg += [(xs[0], y), (xs[1], y)]
    seg += seg[::-1][1:]
    pts = np.array(seg)
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0, np.cumsum(d)]
    t = (np.arange(n) * speed) % s[-1]
    x = np.interp(t, s, pts[:, 0])
    y = np.interp(t, s, pts[:, 1])
    k = np.arange(n)
    return np.array([look_down_pose(x[i], y[i], height + 0.05 * np.sin(k[i] / 60), yaw=0.0,
                                    roll=0.02 * np.sin(k[i] / 23), pitch=0.02 * np.cos(k[i] / 29))
                     for i in range(n)])


def write_dataset(out_dir, T_wc: np.ndarray, camera: PinholeCamera | None = None, fps: float = 30.0,
                  **clip_options) -> "Path":
    """Write a planar clip as a dataset folder like ``vbm simulate``'s: video.mp4,
    camera_true.yaml, ground_truth.csv (trajectory.csv columns) and dataset.json."""
    import json
    from pathlib import Path

    from vbm.io.atomic import atomic_write_text
    from vbm.io.camera_file import save_camera
    from vbm.io.trajectory import trajectory_table, write_trajectory_csv
    from vbm.io.video import VideoWriter

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cam = camera or default_camera()
    clip = PlanarClip(cam, T_wc, fps=fps, **clip_options)
    with VideoWriter(out / "video.mp4", fps, cam.image_size) as w:
        for f in clip:
            w.write(f.image)
    save_camera(out / "camera_true.yaml", cam)
    n = len(T_wc)
    write_trajectory_csv(out / "ground_truth.csv",
                         trajectory_table(np.arange(n), np.arange(n) / fps, T_wc, ["tracked"] * n))
    atomic_write_text(out / "dataset.json", json.dumps({"scenario": "planar-survey (vbm.slam.synthetic)",
                                                        "frames": n, "fps": fps}) + "\n")
    return out
