"""Place recognition with a bag of binary words trained online (DBoW2-style scoring).

The vocabulary is a flat set of ORB descriptors sampled from the first keyframes of the run
(no file to ship, adapted to the dive's own seabed); each descriptor maps to its nearest word
by Hamming distance. Keyframes are tf-idf vectors scored with DBoW2's L1 similarity
s = 1 − ½ |v₁/|v₁| − v₂/|v₂||₁ (Gálvez-López & Tardós 2012), found via an inverted index.
Vectors are sorted word/weight arrays and the index holds 32-bit keyframe ids, ~5 KB per
keyframe (Python dicts and sets took ~66 KB: 0.5 GB over an hour of keyframes).
"""
from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np


@dataclass(frozen=True)
class BowVector:
    """A sparse L1-normalised tf-idf vector: sorted word ids and their weights."""

    words: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))

    def __len__(self) -> int:
        return len(self.words)


class Vocabulary:
    """Online flat binary vocabulary with an inverted index over keyframes."""

    def __init__(self, cfg: dict[str, Any]):
        self.size = int(cfg["words"])
        self.min_word_distance = int(cfg["min_word_distance"])
        self.words = np.zeros((0, 32), np.uint8)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.inverted: dict[int, array] = {}      # word -> ids of the keyframes that have it
        self.vectors: dict[int, BowVector] = {}
        self.n_docs = 0
        self.df = np.zeros(self.size, np.int64)

    @property
    def ready(self) -> bool:
        return len(self.words) >= self.size

    def train(self, desc: np.ndarray) -> None:
        """Add distinct descriptors as words until the vocabulary is full."""
        if self.ready or not len(desc):
            return
        if len(self.words):
            d = self.matcher.match(desc, self.words)
            dist = np.array([x.distance for x in d])
            desc = desc[dist >= self.min_word_distance]
        need = self.size - len(self.words)
        # spread the pick over the image (descriptors arrive in grid order)
        if len(desc) > need:
            desc = desc[np.linspace(0, len(desc) - 1, need).astype(int)]
        self.words = np.concatenate([self.words, desc])

    def quantize(self, desc: np.ndarray, matcher: Any = None) -> np.ndarray:
        """Word index of each descriptor.

        ``matcher``: a ``cv2.BFMatcher(NORM_HAMMING)`` of the caller's own, for a call from another
        thread (the words do not change once the vocabulary is ready; a matcher object is not
        shared across threads). The tracker quantizes a keyframe's descriptors in its ORB thread.
        """
        if not len(desc) or not len(self.words):
            return np.zeros(0, np.int64)
        return np.array([x.trainIdx for x in (matcher or self.matcher).match(desc, self.words)], np.int64)

    def transform(self, desc: np.ndarray, words: np.ndarray | None = None) -> BowVector:
        """Sparse L1-normalised tf-idf vector of a descriptor set (``words``: its ``quantize``, if done)."""
        w = self.quantize(desc) if words is None else words
        if not len(w):
            return BowVector()
        u, c = np.unique(w, return_counts=True)
        idf = np.log((self.n_docs + 1) / (self.df[u] + 1)) + 1e-3
        v = c / c.sum() * idf
        v /= v.sum()
        return BowVector(u.astype(np.int32), v.astype(np.float32))

    def add(self, kf_id: int, desc: np.ndarray, words: np.ndarray | None = None) -> BowVector:
        """Index a keyframe's descriptors (``words``: their ``quantize``, if done); returns its vector."""
        v = self.transform(desc, words)
        for w in v.words.tolist():
            self.inverted.setdefault(w, array("i")).append(kf_id)
        self.df[v.words] += 1
        self.n_docs += 1
        self.vectors[kf_id] = v
        return v

    def remove(self, kf_id: int) -> None:
        v = self.vectors.pop(kf_id, None)
        if v is None:
            return
        for w in v.words.tolist():
            lst = self.inverted.get(w)
            if lst is not None and kf_id in lst:
                lst.remove(kf_id)
        self.df[v.words] -= 1

    @staticmethod
    def score(a: BowVector, b: BowVector) -> float:
        """DBoW2 L1 score in [0, 1]; for L1-normalised vectors it is Σ over shared words of
        |a|+|b|−|a−b|, halved."""
        _, ia, ib = np.intersect1d(a.words, b.words, assume_unique=True, return_indices=True)
        x = a.weights[ia].astype(np.float64)
        y = b.weights[ib].astype(np.float64)
        return float(0.5 * np.sum(np.abs(x) + np.abs(y) - np.abs(x - y)))

    def query(self, v: BowVector, top: int, exclude: set[int] | None = None,
              only: set[int] | None = None) -> list[tuple[int, float]]:
        """Best ``top`` (kf_id, score) by shared words then L1 score, deterministic order.

        ``exclude`` keyframes are never returned; with ``only``, only those are (one map's).
        """
        lists = [np.frombuffer(self.inverted[w], np.int32) for w in v.words.tolist()
                 if w in self.inverted and len(self.inverted[w])]
        if not lists:
            return []
        ids, n_common = np.unique(np.concatenate(lists), return_counts=True)
        if exclude:
            keep = ~np.isin(ids, np.fromiter(exclude, np.int64, len(exclude)))
            ids, n_common = ids[keep], n_common[keep]
        if only is not None:
            keep = np.isin(ids, np.fromiter(only, np.int64, len(only)))
            ids, n_common = ids[keep], n_common[keep]
        if not len(ids):
            return []
        ids = ids[n_common >= 0.6 * n_common.max()]      # DBoW2/ORB-SLAM pre-filter
        scored = sorted(((int(k), self.score(v, self.vectors[int(k)])) for k in ids.tolist()),
                        key=lambda t: (-t[1], t[0]))
        return scored[:top]

    def typical_scores(self, ids: list[int], against: list[int]) -> dict[int, tuple[float, float]]:
        """Mean and standard deviation of each keyframe's score against the keyframes ``against``
        (those of the other maps): how much any keyframe there looks like it."""
        out: dict[int, tuple[float, float]] = {}
        ref = [self.vectors[k] for k in against if k in self.vectors]
        for c in ids:
            v = self.vectors.get(c)
            if v is None or len(ref) < 2:
                continue
            s = np.array([self.score(v, r) for r in ref])
            out[c] = (float(s.mean()), float(s.std()))
        return out

    def query_standardised(self, v: BowVector, top: int, only: set[int],
                           typical: dict[int, tuple[float, float]], min_score: float = 0.0
                           ) -> list[tuple[int, float]]:
        """Best ``top`` (kf_id, standardised score) of the keyframes ``only``, ranked by how much more
        each one resembles ``v`` than it resembles keyframes in general: (score − its mean) / its
        standard deviation, the statistics from ``typical_scores`` (keyframes without them keep the
        plain score's order after those with them). Raw scores below ``min_score`` are left out.

        Why: a small vocabulary trained on the dive itself quantises most of a keyframe's
        descriptors to words every keyframe of the seabed has (1 fps reef survey: ~460 of ~615
        words shared with almost any keyframe), so some keyframes (low over fine texture, many
        words) score high against every query — hubs — and the plain score's top ten of the other
        map were all hubs for every keyframe of a return line: its true overlaps (60-80 % of the
        image) ranked 22nd-62nd, none verified. Standardised by each candidate's own statistics
        (Jégou et al. 2007's cure for hubness in retrieval) they rank 0-8th (17 of 18 keyframes)."""
        scored = []
        for k in only:
            w = self.vectors.get(k)
            if w is None:
                continue
            s = self.score(v, w)
            if s < min_score:
                continue
            mu_sd = typical.get(k)
            z = (s - mu_sd[0]) / max(mu_sd[1], 1e-6) if mu_sd is not None else -np.inf
            scored.append((int(k), float(z), s))
        scored.sort(key=lambda t: (-t[1], -t[2], t[0]))
        return [(k, z) for k, z, _ in scored[:top]]

