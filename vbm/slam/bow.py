"""Place recognition with a bag of binary words trained online (DBoW2-style scoring).

The vocabulary is a flat set of ORB descriptors sampled from the first keyframes of the run
(no file to ship, adapted to the dive's own seabed); each descriptor maps to its nearest word
by Hamming distance. Keyframes are tf-idf vectors scored with DBoW2's L1 similarity
s = 1 − ½ |v₁/|v₁| − v₂/|v₂||₁ (Gálvez-López & Tardós 2012), found via an inverted index.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Any

import cv2
import numpy as np


class Vocabulary:
    """Online flat binary vocabulary with an inverted index over keyframes."""

    def __init__(self, cfg: dict[str, Any]):
        self.size = int(cfg["words"])
        self.min_word_distance = int(cfg["min_word_distance"])
        self.words = np.zeros((0, 32), np.uint8)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.inverted: dict[int, set[int]] = defaultdict(set)
        self.vectors: dict[int, dict[int, float]] = {}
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

    def quantize(self, desc: np.ndarray) -> np.ndarray:
        """Word index of each descriptor."""
        if not len(desc) or not len(self.words):
            return np.zeros(0, np.int64)
        return np.array([x.trainIdx for x in self.matcher.match(desc, self.words)], np.int64)

    def transform(self, desc: np.ndarray) -> dict[int, float]:
        """Sparse L1-normalised tf-idf vector of a descriptor set."""
        w = self.quantize(desc)
        if not len(w):
            return {}
        u, c = np.unique(w, return_counts=True)
        idf = np.log((self.n_docs + 1) / (self.df[u] + 1)) + 1e-3
        v = c / c.sum() * idf
        v /= v.sum()
        return dict(zip(u.tolist(), v.tolist()))

    def add(self, kf_id: int, desc: np.ndarray) -> dict[int, float]:
        """Index a keyframe's descriptors; returns its vector."""
        v = self.transform(desc)
        for w in v:
            self.inverted[w].add(kf_id)
            self.df[w] += 1
        self.n_docs += 1
        self.vectors[kf_id] = v
        return v

    def remove(self, kf_id: int) -> None:
        for w in self.vectors.pop(kf_id, {}):
            self.inverted[w].discard(kf_id)
            self.df[w] -= 1

    @staticmethod
    def score(a: dict[int, float], b: dict[int, float]) -> float:
        """DBoW2 L1 score in [0, 1]; for L1-normalised vectors it is Σ over shared words of
        |a|+|b|−|a−b|, halved."""
        s = 0.0
        for w, x in a.items():
            y = b.get(w)
            if y is not None:
                s += abs(x) + abs(y) - abs(x - y)
        return 0.5 * s

    def query(self, v: dict[int, float], top: int, exclude: set[int] | None = None) -> list[tuple[int, float]]:
        """Best ``top`` (kf_id, score) by shared words then L1 score, deterministic order."""
        exclude = exclude or set()
        cand: dict[int, int] = defaultdict(int)
        for w in v:
            for k in self.inverted.get(w, ()):
                if k not in exclude:
                    cand[k] += 1
        if not cand:
            return []
        max_common = max(cand.values())
        keep = [k for k, n in cand.items() if n >= 0.6 * max_common]  # DBoW2/ORB-SLAM pre-filter
        scored = sorted(((k, self.score(v, self.vectors[k])) for k in keep), key=lambda t: (-t[1], t[0]))
        return scored[:top]
