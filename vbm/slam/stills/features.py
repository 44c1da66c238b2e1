"""The stills mode's features: each still's SIFT keypoints kept compactly for the whole dive, and
the bag of words that proposes its loop pairs.

A dive of thousands of stills keeps every still's features until the mapper has run (each still is
matched to its successors and to its loop candidates). As RootSIFT float32 that was ~1 MB a still
(2000 keypoints x 128 x 4 bytes): 1 GB for 1000 stills. OpenCV's SIFT descriptors are whole numbers
0-255 even as float32 (``SIFT::compute`` rounds them, as COLMAP's ``FeatureDescriptorsToUnsignedByte``
does), so they are kept as uint8, losslessly, and RootSIFT is made from them when a pair is matched
(``StillsFeatures.rootsift``: the same float32 values as made at extraction, so the same matches);
the keypoints as float32, OpenCV's own precision. That is 139 bytes a keypoint instead of 531.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vbm.slam.sift_pair import rootsift


@dataclass
class StillsFeatures:
    """One still's SIFT: keypoints ``px`` [K,2] (processing-size pixels, float32), OpenCV's SIFT
    descriptors ``sift`` [K,128] uint8 (RootSIFT by ``rootsift()``), keypoint colours ``rgb`` [K,3]
    uint8, and with ``--scale-markers`` the layout's fiducials seen in it (``fiducials``: a
    ``vbm.markers.detection.Observations`` in processing-size pixels)."""

    index: int
    timestamp: float
    px: np.ndarray
    sift: np.ndarray
    rgb: np.ndarray
    fiducials: Any = None

    def rootsift(self) -> np.ndarray:
        """The descriptors as RootSIFT [K,128] float32 (made anew: a still's is not kept)."""
        return rootsift(self.sift)


class _Descriptors:
    """The ``.px`` / ``.desc`` pair ``vbm.slam.sift_pair.match_sift`` matches."""

    __slots__ = ("px", "desc")

    def __init__(self, px: np.ndarray, desc: np.ndarray):
        self.px, self.desc = px, desc


def matchable(s: StillsFeatures) -> _Descriptors:
    """A still's keypoints with their RootSIFT, for ``match_sift``."""
    return _Descriptors(s.px, s.rootsift())


def still_features(index: int, timestamp: float, image: np.ndarray, fe: Any, cfg: dict[str, Any],
                   detector: Any = None) -> StillsFeatures:
    """SIFT of one still on its illumination-normalised grey image at the processing size; with a
    fiducial ``detector`` (``--scale-markers``) also the fiducials on the tracking front end's grey
    image (``fe.preprocess``, what tracking detects them on)."""
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    if (g.shape[1], g.shape[0]) != (fe.w, fe.h):
        g = cv2.resize(g, (fe.w, fe.h), interpolation=cv2.INTER_AREA)
    if fe.flat_field is not None:
        g = fe.flat_field.apply(g)
    if bool(cfg["normalise"]):
        g = fe.normalise_illumination(g)
    sift = cv2.SIFT_create(nfeatures=int(cfg["n_features"]), contrastThreshold=float(cfg["contrast_threshold"]))
    kps, desc = sift.detectAndCompute(g, fe.mask)
    if not kps or desc is None:
        px, d8 = np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8)
    else:
        px = np.array([k.pt for k in kps], np.float32)
        d8 = np.clip(np.rint(desc), 0, 255).astype(np.uint8)     # already whole numbers 0-255: lossless
    if image.ndim == 3 and len(px):
        sx, sy = image.shape[1] / fe.w, image.shape[0] / fe.h
        u = np.clip(np.round(px[:, 0].astype(float) * sx).astype(int), 0, image.shape[1] - 1)
        v = np.clip(np.round(px[:, 1].astype(float) * sy).astype(int), 0, image.shape[0] - 1)
        rgb = image[v, u, ::-1].astype(np.uint8)
    else:
        rgb = np.full((len(px), 3), 128, np.uint8)
    fid = detector.detect(fe.preprocess(image)) if detector is not None else None
    return StillsFeatures(int(index), float(timestamp), px, d8, rgb, fid)


def retrieval_pairs(stills: list[StillsFeatures], cfg: dict[str, Any], block: int = 1024) -> list[tuple[int, int]]:
    """Loop candidates: for each still the ``loop_candidates`` most similar stills farther apart in
    time than ``neighbours``, by a bag of RootSIFT words.

    As vbm's place recognition (``vbm.slam.bow``), the vocabulary is trained on the dive itself (no
    file to ship): k-means of descriptors sampled from every still into ``vocabulary_words`` words;
    each still is a tf-idf histogram (L2-normalised), compared by cosine (Sivic & Zisserman 2003).
    A revisit of the same floor (the next lane, the way back) is proposed here and only kept if
    its pair verifies geometrically. The similarities are computed ``block`` stills at a time (the
    n x n matrix of 3000 stills would be 36 MB; a block of rows is enough for their top candidates).
    """
    k_top = int(cfg["loop_candidates"])
    n = len(stills)
    gap = int(cfg["neighbours"])
    if k_top <= 0 or n <= gap + 1:
        return []
    rng = np.random.default_rng(0)
    per = max(1, int(cfg["vocabulary_sample"]) // n)
    sample = np.concatenate([rootsift(s.sift[rng.choice(len(s.sift), min(per, len(s.sift)), replace=False)])
                             for s in stills if len(s.sift)])
    words = min(int(cfg["vocabulary_words"]), len(sample) // 4)
    if words < 8:
        return []
    cv2.setRNGSeed(0)
    _, _, centres = cv2.kmeans(sample.astype(np.float32), words, None,
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 15, 1e-3), 1, cv2.KMEANS_PP_CENTERS)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    H = np.zeros((n, words), np.float32)
    for i, s in enumerate(stills):
        if len(s.sift):
            w = np.array([m.trainIdx for m in bf.match(s.rootsift(), centres)], np.int64)
            H[i] = np.bincount(w, minlength=words)
    df = np.count_nonzero(H, axis=0)
    V = H * np.log(n / np.maximum(df, 1))[None, :]
    V /= np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-12)
    idx = np.arange(n)
    out = set()
    for s0 in range(0, n, block):
        S = V[s0:s0 + block] @ V.T
        S[np.abs(idx[s0:s0 + block, None] - idx[None, :]) <= gap] = -np.inf
        for r in range(len(S)):
            i = s0 + r
            for j in np.argsort(-S[r])[:k_top]:
                if np.isfinite(S[r, j]):
                    out.add((min(i, int(j)), max(i, int(j))))
    return sorted(out)
