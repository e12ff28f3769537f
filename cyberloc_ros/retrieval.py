"""Global descriptors and image retrieval: VLAD over RootSIFT.

The VLAD vocabulary is learnt from the reference session's own descriptors (k-means), with
intra-normalisation and signed square-root (power) normalisation, which keeps it discriminative
under the appearance change between seasons.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# cv2 is imported in the function that uses it: `cyberloc --help` imports this module (the commands'
# configuration defaults), and must not pay for it.
__all__ = [
    "RetrievalDatabase",
    "RetrievalError",
    "VladVocabulary",
    "learn_vocabulary",
    "vlad",
]


class RetrievalError(ValueError):
    """Retrieval inputs that do not fit (empty database, wrong descriptor size)."""


@dataclass(frozen=True)
class VladVocabulary:
    """k visual words (k, D) float32 learnt by k-means on reference descriptors."""

    centroids: np.ndarray

    @property
    def dim(self) -> int:
        """Length of a VLAD vector (k * D)."""
        return int(self.centroids.size)


def learn_vocabulary(descriptors: np.ndarray, k: int = 64, seed: int = 0, max_samples: int = 100_000,
                     iterations: int = 20) -> VladVocabulary:
    """k-means (OpenCV, k-means++ init, seeded) on up to `max_samples` descriptors (N, D)."""
    import cv2

    d = np.asarray(descriptors, np.float32)
    if d.ndim != 2 or len(d) < k:
        raise RetrievalError(f"{d.shape=}: need at least k={k} descriptors (N, D) to learn a vocabulary")
    rng = np.random.default_rng(seed)
    if len(d) > max_samples:
        d = d[rng.choice(len(d), max_samples, replace=False)]
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, iterations, 1e-4)
    _, _, centers = cv2.kmeans(np.ascontiguousarray(d), k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return VladVocabulary(centers.astype(np.float32))


def vlad(descriptors: np.ndarray, vocabulary: VladVocabulary) -> np.ndarray:
    """Intra- and power-normalised, L2-normalised VLAD vector (k*D,) float32 of local descriptors."""
    c = vocabulary.centroids
    d = np.asarray(descriptors, np.float32)
    out = np.zeros_like(c)
    if len(d):
        if d.ndim != 2 or d.shape[1] != c.shape[1]:
            raise RetrievalError(f"{d.shape=} but the vocabulary expects (N, {c.shape[1]})")
        # Nearest centroid (|d|^2 is the same for every centroid of a row), then each centroid's residual sum
        # as one product with the assignment matrix (np.add.at over rows was two thirds of the time).
        assign = np.argmin((c * c).sum(1)[None, :] - 2.0 * d @ c.T, axis=1)
        onehot = np.zeros((len(d), len(c)), np.float32)
        onehot[np.arange(len(d)), assign] = 1.0
        out = onehot.T @ d - onehot.sum(0)[:, None] * c
        norms = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.where(norms > 0, out / np.maximum(norms, 1e-12), 0.0)
    v = out.reshape(-1)
    v = np.sign(v) * np.sqrt(np.abs(v))
    n = float(np.linalg.norm(v))
    return (v / n if n > 0 else v).astype(np.float32)


@dataclass(frozen=True)
class RetrievalDatabase:
    """Global descriptors (N, D) of a map's database frames, searched by cosine similarity."""

    descriptors: np.ndarray
    frame_ns: np.ndarray

    def __post_init__(self) -> None:
        if self.descriptors.ndim != 2 or len(self.descriptors) != len(self.frame_ns):
            raise RetrievalError(f"{self.descriptors.shape=} does not match {self.frame_ns.shape=}")

    def search(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k database rows and their similarities, best first (ties by row)."""
        if len(self.descriptors) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        q = np.asarray(query, np.float32).reshape(-1)
        if q.shape[0] != self.descriptors.shape[1]:
            raise RetrievalError(f"query descriptor has {q.shape[0]} values, database has {self.descriptors.shape[1]}")
        sims = self.descriptors @ q
        k = min(k, len(sims))
        top = np.argpartition(-sims, k - 1)[:k]
        order = np.lexsort((top, -sims[top]))
        return top[order].astype(np.int64), sims[top[order]]
