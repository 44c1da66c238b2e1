"""Front end: underwater enhancement, static-overlay mask, bucketed ORB and undistortion.

CLAHE on the luminance (the grey image the tracker uses) lifts the low, blue-green contrast
of underwater video; a user mask hides burnt-in overlays (timestamps, logos) that would
otherwise be tracked as static features. ORB keypoints are spread evenly by keeping the
strongest per grid cell (ORB-SLAM's octree distribution, Mur-Artal et al. 2015 §III).
Pixels become undistorted normalised coordinates through the camera model; a flat-port
camera is tracked through its central approximation at the scene's working distance.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from vbm.camera.base import CameraModel, CentralCamera
from vbm.errors import ConfigError, InputError
from vbm.slam.clahe import Clahe


@dataclass
class CameraInfo:
    """How tracking sees the camera: the central model it uses and the approximation error.

    For a flat port, ``approx`` is the central model with its projection centre on the axis
    (``vbm.slam.refraction``); ``approximation_rms_px`` / ``approximation_max_px`` are its
    error over the whole ``depth_range_m`` (not only where it was fitted).
    """

    central: CentralCamera
    model: str
    approximation: str
    approximation_rms_px: float
    approximation_max_px: float = 0.0
    approx: Any = None
    depth_range_m: tuple[float, float] | None = None
    fit: str = "exact"


FLATPORT_FITS = ("one_plane", "depth_range", "exact")


def central_model(camera: CameraModel, working_distance: float, depth_range: tuple[float, float] | None = None,
                  fit: str = "depth_range") -> CameraInfo:
    """The central camera used for tracking.

    A central camera is used as it is. A flat port is replaced by its best central model:
    ``fit="one_plane"`` fits it on the plane at ``working_distance`` m with the centre at the
    lens (the old behaviour); ``"depth_range"`` and ``"exact"`` fit it over ``depth_range``
    (default 0.5×–2× the working distance) with the centre free along the axis (``"exact"``
    then adds exact corrections once the scale is metric, see ``vbm.slam.refraction``). The
    reported error is measured over the depth range for every fit.
    """
    name = getattr(camera, "model_name", type(camera).__name__)
    if camera.is_central:
        if not isinstance(camera, CentralCamera):
            raise ConfigError(f"camera model '{name}' is not supported by the tracker", field="model")
        return CameraInfo(camera, name, "exact (central camera)", 0.0)
    if not hasattr(camera, "central_approximation_range"):
        raise ConfigError(f"non-central camera '{name}' has no central approximation", field="model")
    if fit not in FLATPORT_FITS:
        raise ConfigError(f"expected one of {list(FLATPORT_FITS)}, got {fit!r}", field="camera.flatport_fit")
    wd = float(working_distance)
    lo, hi = depth_range if depth_range is not None else (0.5 * wd, 2.0 * wd)
    if fit == "one_plane":
        approx = camera.central_approximation_range(wd, wd)
        e = camera.range_errors(approx.camera, np.geomspace(lo, hi, 15), 0.0)
        e = e[~np.isnan(e)]
        approx = replace(approx, depth_range_m=(lo, hi), rms_px=float(np.sqrt(np.mean(e ** 2))),
                         max_px=float(np.max(e)))
        text = f"central approximation of the flat port fitted on the plane at {wd:g} m"
    else:
        approx = camera.central_approximation_range(lo, hi)
        text = (f"central approximation of the flat port fitted over {lo:g}-{hi:g} m, projection centre "
                f"{1000 * approx.axial_offset_m:+.2f} mm along the axis")
    return CameraInfo(approx.camera, name, text + " (rays in water fitted by an OpenCV model)",
                      approx.rms_px, approx.max_px, approx, (lo, hi), fit)


def detect_static_overlay(grays: list[np.ndarray], max_range: int, max_fraction: float,
                          dilate_px: int, extend: float = 0.5) -> np.ndarray | None:
    """A mask (255 = use) hiding pixels that stay constant while the scene moves, or None.

    Burnt-in overlays (timestamps, logos, depth read-outs) keep their pixels while the seabed
    slides under them: their temporal range over the sampled frames is ~0 where the scene's is
    not. Static pixels are grouped into text lines whose boxes are grown by ``dilate_px`` and
    sideways by ``extend`` × their width, to cover the changing digits next to the fixed ones.
    None when the mask would hide more than ``max_fraction`` of the image (a still camera: its
    static texture is everywhere) or nothing textured is static (a black video). Flat static
    pixels do not count: in turbid water most of a hazy frame varies by less than ``max_range``
    while the seabed moves, and the overlay is then all the more the one strong feature left.
    """
    if len(grays) < 3:
        return None
    # running max / min / AND frame by frame, not over a stack of the frames: the pass's memory
    # stays one frame's worth beside the frames themselves (at 3840×2160, 20 frames: ~350 MB less)
    hi, lo = grays[0].copy(), grays[0].copy()
    for g in grays[1:]:
        np.maximum(hi, g, out=hi)
        np.minimum(lo, g, out=lo)
    static = (hi.astype(np.int16) - lo.astype(np.int16)) <= max_range
    # flat static areas (black borders) hold no features either way; only textured ones matter,
    # textured in every sampled frame (an overlay's edges are; a seabed spot that happened to stay
    # within ``max_range`` in low-contrast water is not)
    kernel = np.ones((3, 3), np.uint8)
    texture = np.ones(grays[0].shape, bool)
    for g in grays:
        texture &= cv2.morphologyEx(g, cv2.MORPH_GRADIENT, kernel) > 20
    overlay = static & texture
    if overlay.sum() < 20:
        return None
    # characters -> text lines: close horizontal gaps, then take each line's bounding box
    k = 2 * int(dilate_px) + 1
    lines = cv2.morphologyEx(overlay.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((k, 4 * k), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(lines)
    mask = np.full(overlay.shape, 255, np.uint8)
    h, w = overlay.shape
    for x, y, bw, bh, area in stats[1:].tolist():
        if area < 20:
            continue
        # the changing digits (seconds, milliseconds) never look static: extend the line sideways
        ext = max(int(dilate_px), int(round(extend * bw)))
        mask[max(0, y - dilate_px):min(h, y + bh + dilate_px), max(0, x - ext):min(w, x + bw + ext)] = 0
    if np.mean(mask == 0) > max_fraction:
        return None
    return mask


def _median(a: np.ndarray) -> float:
    """``np.median`` of a finite array by ``np.partition`` (no NaN pass, no full copy-and-sort)."""
    a = a.ravel()
    n = a.size
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, [k - 1, k])
    return 0.5 * (float(p[k - 1]) + float(p[k]))


def _median_u8(a: np.ndarray) -> float:
    """``np.median`` of a uint8 array from its histogram (exact, one pass)."""
    c = np.cumsum(np.bincount(a.ravel(), minlength=256))
    n = int(c[-1])
    lo = int(np.searchsorted(c, (n - 1) // 2, side="right"))
    hi = int(np.searchsorted(c, n // 2, side="right"))
    return 0.5 * (lo + hi)


def downscale(gray: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``gray`` resampled to ``size`` (w, h) by area averaging, fast for any factor.

    OpenCV's INTER_AREA is a cheap block mean for integer factors but slow otherwise (27 ms
    for 2704 -> 960 px): take the largest whole factor k that divides the image by block
    means first, then the remaining factor (between k/(k+1) and 1, mild) bilinearly. Both
    keep cv2.resize's pixel-centre convention, so ``CameraModel.resized`` stays exact.
    """
    H, W = gray.shape[:2]
    w, h = size
    k = min(W // w, H // h)
    if k >= 2 and W % k == 0 and H % k == 0:
        gray = cv2.resize(gray, (W // k, H // k), interpolation=cv2.INTER_AREA)
        if (W // k, H // k) == (w, h):
            return gray
        return cv2.resize(gray, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.resize(gray, (w, h), interpolation=cv2.INTER_AREA)


class Frontend:
    """Image preparation and features for the tracker (one per run)."""

    def __init__(self, camera: CentralCamera, cfg: dict[str, Any], mask: np.ndarray | None = None,
                 input_size: tuple[int, int] | None = None):
        self.camera = camera
        self.cfg = cfg
        self.w, self.h = camera.width, camera.height
        # frames arrive at input_size and are tracked at the camera's (processing) size
        self.input_size = (int(input_size[0]), int(input_size[1])) if input_size else (self.w, self.h)
        c = cfg["clahe"]
        # OpenCV's CLAHE to the bit, faster and without the GIL (vbm.slam.clahe)
        self.clahe = Clahe(float(c["clip_limit"]), int(c["tiles"])) if c["enabled"] else None
        self.clip_limit = float(c["clip_limit"])
        ad = c.get("adaptive") or {}
        self.adaptive = bool(ad.get("enabled", False))
        self.target_contrast = float(ad.get("target_contrast", 0.0))
        self.max_clip = float(ad.get("max_clip_limit", self.clip_limit))
        self.min_texture_ratio = float(ad.get("min_texture_ratio", 0.5))
        self.min_median_grey = float(ad.get("min_median_grey", 0.0))
        self.clip_every = max(1, int(ad.get("every_n_frames", 1)))
        self.last_clip = self.clip_limit
        self.last_hazy = False     # the last preprocessed frame's texture contrast was below target (clip_for)
        o = cfg["orb"]
        self.orb = cv2.ORB_create(nfeatures=int(o["n_detect"]), scaleFactor=float(o["scale_factor"]),
                                  nlevels=int(o["levels"]), edgeThreshold=int(o["edge"]),
                                  patchSize=int(o["edge"]), fastThreshold=int(o["fast_threshold"]))
        # the denser set for frames located by descriptors (wide baseline: low frame rates, stills),
        # where two frames share only part of the view and every match counts
        self.orb_wide = cv2.ORB_create(nfeatures=int(o["n_detect_wide"]), scaleFactor=float(o["scale_factor"]),
                                       nlevels=int(o["levels"]), edgeThreshold=int(o["edge"]),
                                       patchSize=int(o["edge"]), fastThreshold=int(o["fast_threshold"]))
        self.n_features_wide = int(o["n_features_wide"])
        il = cfg.get("illumination") or {}
        self.normalise = bool(il.get("normalise", False))
        self.norm_sigma = float(il.get("sigma_px", 3.0))
        self.norm_offset = float(il.get("offset", 8.0))
        sp = cfg.get("specks") or {}
        self.specks = bool(sp.get("enabled", False))
        self.hazy = False          # set per frame by the tracker (its ``last_hazy``): the speck mask applies
        self.speck_kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(sp.get("size_px", 7)),) * 2)
        self.speck_factor = float(sp.get("factor", 4.0))
        r = int(sp.get("margin_px", 4))
        self.speck_grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)
        self._speck_cache: tuple[np.ndarray, np.ndarray] | None = None   # (image, its speck_free mask)
        self.grid = (int(o["grid_cols"]), int(o["grid_rows"]))
        self.n_features = int(o["n_features"])
        self.border = int(o["edge"]) + 1
        self.mask: np.ndarray | None = None
        self.set_mask(mask)
        # normalised-coordinate scale: mean focal length, for thresholds given in pixels
        self.f = 0.5 * (camera.fx + camera.fy)
        # flat port with a metric map: exact-refraction corrections (vbm.slam.refraction), else None
        self.refraction: Any = None
        # a flat port's central model has its centre c metres along the axis from the lens
        # (X_central = X_lens − c·e_z, c < 0: behind it); 0 for a central camera
        self.axial_offset_m = 0.0
        # the video's own radial falloff, removed before CLAHE (vbm.slam.flatfield), else None
        self.flat_field: Any = None

    def set_mask(self, mask: np.ndarray | None) -> None:
        """The detection mask (non-zero = use) at the processing size, or None; InputError on another size.

        Settable after construction: the static-overlay pre-pass (vbm.slam.run) runs beside the
        rest of the set-up and hands its mask over before the first frame.
        """
        if mask is None:
            self.mask = None
            return
        m = np.asarray(mask)
        if m.ndim == 3:
            m = m[..., 0]
        if m.shape != (self.h, self.w):
            raise InputError(f"mask is {m.shape[1]}×{m.shape[0]} px but the camera is {self.w}×{self.h}")
        self.mask = np.where(m > 0, 255, 0).astype(np.uint8)

    def warm_up(self) -> None:
        """Load the camera's and CLAHE's compiled kernels (numba, from their on-disk caches) before the first frame.

        The first undistortion of a process costs ~0.7 s of CPU (numba resolving and loading the
        cached machine code); paid here, at set-up, it is not charged to the first frame (on an
        80-frame clip it was a third of the tracking loop's time).
        """
        px = np.array([[0.5 * self.w, 0.5 * self.h]])
        self.to_pixels(self.normalize(px))
        if self.clahe is not None:   # the same for the CLAHE kernels (in the decode thread otherwise)
            self.clahe.warm_up()

    def preprocess(self, bgr: np.ndarray, clip: float | None = None) -> np.ndarray:
        """Grey (luminance) image at the processing size, with CLAHE; InputError on a frame of the wrong size.

        Grey first, then scaled: a third of the pixels to resample (colours are sampled from
        the input frame itself, see ``colors``). A frame decoded by PyAV (``frontend.decoder``)
        is made grey at the processing size in one swscale pass, without a full-size BGR image.
        ``clip``: the adaptive CLAHE clip limit to use instead of measuring this frame's
        (``clip_for``; a pass over a video measures every ``adaptive.every_n_frames``-th frame).
        """
        if (bgr.shape[1], bgr.shape[0]) != self.input_size:
            raise InputError(f"video frames are {bgr.shape[1]}×{bgr.shape[0]} px but the camera file "
                             f"says {self.input_size[0]}×{self.input_size[1]}")
        if hasattr(bgr, "gray_at"):   # a vbm.io.av_capture.DecodedFrame: swscale, straight from its luma plane
            g = bgr.gray_at((self.w, self.h))
        else:
            g = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
            if self.input_size != (self.w, self.h):
                g = downscale(g, (self.w, self.h))
        if self.flat_field is not None:   # vignetting removed before CLAHE (vbm.slam.flatfield)
            g = self.flat_field.apply(g)
        if self.normalise:
            g = self.normalise_illumination(g)
        if self.clahe is None:
            return g
        if self.adaptive:
            if clip is None:
                clip = self.clip_for(g)
            else:
                self.last_clip = float(clip)
            self.clahe.setClipLimit(float(clip))
        return self.clahe.apply(g)

    def normalise_illumination(self, gray: np.ndarray) -> np.ndarray:
        """``gray`` divided by its local mean (Gaussian ``sigma_px``), as 8 bits: 128 at the mean, ±50 % = ±127.

        Moving caustics multiply the seabed's albedo by bright nets that change from frame to frame;
        at a still's rate every ORB corner and KLT patch on them is a feature of the light, not of
        the floor. The ratio to a local mean a few pixels wide keeps what varies faster than the
        light (edges, grout, mottling, grains) and drops the light's own variation (a multiplicative
        illumination, Land's retinex; any smooth falloff of brightness goes with it). ``offset``
        grey levels on both sides keep dark pixels' noise from being divided up.
        """
        x = gray.astype(np.float32) + self.norm_offset
        m = cv2.GaussianBlur(x, (0, 0), self.norm_sigma)
        r = cv2.divide(x, m)
        return np.clip(r * 254.0 - 126.0 + 0.5, 0.0, 255.0).astype(np.uint8)

    def clip_for(self, gray: np.ndarray) -> float:
        """CLAHE clip limit for this frame: ``clip_limit``, raised where the texture's contrast is low.

        CLAHE's clip limit bounds its local contrast gain. In clear water the default (2) is
        ample, but haze (turbid water: backscatter over an attenuated seabed) leaves a fraction
        of a grey level of texture, 5-10x less than clear water, too little for FAST and KLT.
        The texture's contrast is the robust spread of a band-pass (Gaussian sigma 1.5 px minus
        its 9x9 box mean, on every other pixel): white sensor noise barely passes it, seabed texture does. The clip is
        scaled by ``target_contrast`` / that, up to ``max_clip_limit``, but only when the band
        holds more than ``min_texture_ratio`` x the pixel-scale spread (image minus its 3x3
        mean, the same pixels): a frame of noise alone (a black or blinded camera) is not boosted into features.
        Nor is a dark frame (median grey below ``min_median_grey``): haze is bright (backscattered
        light veils the seabed), whereas a dark frame's texture is a few quantisation levels, which
        a boost turns into features that give poses (and a map) of poor accuracy.
        """
        g2 = gray[::2, ::2]   # every other pixel: white noise stays white
        self.last_hazy = False
        if _median_u8(g2) < self.min_median_grey:
            self.last_clip = self.clip_limit
            return self.clip_limit
        x = g2.astype(np.float32)
        # the spreads' medians over every other pixel of these again: a median of ~30k samples is
        # as good as of ~130k for a gain, and numpy's float median/partition cost ~3 ms per 130k here
        # (1080p survey at 960 px: clip_for 12 -> ~3 ms/frame of the decode thread)
        fine = 1.4826 * _median(cv2.absdiff(x, cv2.blur(x, (3, 3)))[::2, ::2])
        b = cv2.GaussianBlur(x, (0, 0), 1.5)
        band = 1.4826 * _median(cv2.absdiff(b, cv2.blur(b, (9, 9)))[::2, ::2])
        clip = self.clip_limit
        # hazy: less texture contrast than the target (boosted, or too faint to tell from noise)
        self.last_hazy = band < self.target_contrast
        if band > self.min_texture_ratio * fine:
            clip = float(np.clip(self.clip_limit * self.target_contrast / max(band, 1e-3), self.clip_limit,
                                 self.max_clip))
        self.last_clip = clip
        return clip

    def detect(self, gray: np.ndarray, n: int | None = None, avoid: np.ndarray | None = None,
               avoid_radius: float = 0.0, wide: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """ORB keypoints px [K,2] and descriptors [K,32], bucketed over a grid, away from ``avoid`` px.

        ``wide``: the denser set (``orb.n_features_wide`` of ``n_detect_wide``) for descriptor tracking.
        """
        orb = self.orb_wide if wide else self.orb
        n = (self.n_features_wide if wide else self.n_features) if n is None else int(n)
        mask = self.mask
        if self.specks and self.hazy:
            # one mask per image: a new map's reference frame is detected twice (its KLT set and
            # the denser descriptor set), and the mask costs ~20 ms at 968x608
            sc = self._speck_cache
            if sc is not None and sc[0] is gray:
                keep = sc[1]
            else:
                keep = self.speck_free(gray)
                self._speck_cache = (gray, keep)
            mask = keep if mask is None else cv2.bitwise_and(mask, keep)
        if avoid is not None and len(avoid) and avoid_radius > 0:
            mask = np.full((self.h, self.w), 255, np.uint8) if mask is None else mask.copy()
            r = int(round(avoid_radius))
            for x, y in np.round(avoid).astype(int).tolist():
                cv2.circle(mask, (x, y), r, 0, -1)
        # keypoints and descriptors in one pass: one image pyramid instead of detect()'s and then
        # compute()'s own, for ~1 ms more descriptors; the kept ones' descriptors are those compute()
        # gives them (same pyramid, same keypoints; none is near enough the border for compute() to
        # drop it). 968x608: 24.0 -> 19.4 ms per extraction
        kps, desc_all = orb.detectAndCompute(gray, mask)
        if not kps or desc_all is None:
            return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
        pts = np.array([k.pt for k in kps])
        resp = np.array([k.response for k in kps])
        gc, gr = self.grid
        cell = (np.minimum((pts[:, 0] * gc / self.w).astype(int), gc - 1)
                + gc * np.minimum((pts[:, 1] * gr / self.h).astype(int), gr - 1))
        per_cell = max(1, int(np.ceil(n / (gc * gr))))
        # rank inside each cell by response (stable, deterministic)
        order = np.lexsort((-resp, cell))
        cs = cell[order]
        first = np.r_[0, np.flatnonzero(cs[1:] != cs[:-1]) + 1]
        rank = np.arange(len(cs)) - np.repeat(first, np.diff(np.r_[first, len(cs)]))
        keep = order[rank < per_cell]
        if len(keep) > n:  # fill cells evenly, then drop the weakest overall
            keep = keep[np.argsort(-resp[keep], kind="stable")[:n]]
        keep = np.sort(keep)
        return pts[keep].astype(float), desc_all[keep]

    def speck_free(self, gray: np.ndarray) -> np.ndarray:
        """Detection mask (255 = use) without the bright specks of particles in the water (marine
        snow, backscatter): blobs smaller than ``specks.size_px`` standing out of the white
        top-hat (image minus its grey opening) by more than ``specks.factor`` x the top-hat's
        robust spread (90th percentile minus median, over every other pixel), grown by
        ``margin_px``. A speck is the strongest corner in its cell, and in haze, where the
        seabed keeps a fraction of a grey level of texture, most FAST corners are specks
        (turbid survey: 3 in 4 ORB keypoints on 6 % of the image); they drift with the water,
        not the seabed, so their tracks are outliers and starve the map of points. Applied on hazy
        frames only (``hazy``: texture contrast below target): in clear water seabed corners outrank the
        specks, and the mask took legitimate small bright corners (sample_data 0.20 -> 0.29 mm ATE)."""
        g = gray.astype(np.float32)
        top = g - cv2.morphologyEx(g, cv2.MORPH_OPEN, self.speck_kernel)
        q50, q90 = np.percentile(top[::2, ::2], [50, 90])
        speck = (top > q50 + self.speck_factor * max(float(q90 - q50), 1.0)).astype(np.uint8)
        return np.where(cv2.dilate(speck, self.speck_grow) > 0, 0, 255).astype(np.uint8)

    def describe(self, gray: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """ORB descriptors at given positions: (descriptors [K,32], indices of px that got one)."""
        if not len(px):
            return np.zeros((0, 32), np.uint8), np.zeros(0, np.int64)
        kps = [cv2.KeyPoint(float(x), float(y), 31.0, -1, 0, 0, i) for i, (x, y) in enumerate(px.tolist())]
        kps, desc = self.orb.compute(gray, kps)
        if desc is None or not kps:
            return np.zeros((0, 32), np.uint8), np.zeros(0, np.int64)
        return desc, np.array([k.class_id for k in kps], np.int64)

    def normalize(self, px: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates [N,2] of pixels [N,2]."""
        if not len(px):
            return np.zeros((0, 2))
        return self.camera.undistort(np.asarray(px, float).reshape(-1, 2))

    def to_pixels(self, xn: np.ndarray) -> np.ndarray:
        """Distorted pixels [N,2] of normalised coordinates [N,2]."""
        if not len(xn):
            return np.zeros((0, 2))
        return self.camera.distort(np.asarray(xn, float).reshape(-1, 2))

    def in_image(self, px: np.ndarray, margin: float) -> np.ndarray:
        ok = np.all(np.isfinite(px), axis=1)
        p = np.where(ok[:, None], px, -1e9)
        return ok & (p[:, 0] >= margin) & (p[:, 0] <= self.w - 1 - margin) & \
            (p[:, 1] >= margin) & (p[:, 1] <= self.h - 1 - margin)

    def colors(self, bgr: np.ndarray, px: np.ndarray) -> np.ndarray:
        """RGB uint8 [N,3] sampled (nearest) at processing-size pixels ``px`` of ``bgr``.

        ``bgr`` may be the input frame at its own size: pixel centres map as
        u_in = (u + 0.5) W_in / w - 0.5, so map colours keep the input's full detail.
        """
        if not len(px):
            return np.zeros((0, 3), np.uint8)
        H, W = bgr.shape[:2]
        if (W, H) != (self.w, self.h):
            px = (np.asarray(px, float) + 0.5) * np.array([W / self.w, H / self.h]) - 0.5
        xy = np.clip(np.round(px).astype(int), 0, [W - 1, H - 1])
        c = bgr[xy[:, 1], xy[:, 0]]
        if c.ndim == 1:
            c = np.repeat(c[:, None], 3, 1)
        return c[:, ::-1].astype(np.uint8)
