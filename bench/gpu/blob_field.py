"""The benchmarks' smooth field, numpy only (bench/gpu/harness.py and bench/bench_streaming.py)."""
import numpy as np


def blobs(p: np.ndarray) -> np.ndarray:
    """Two Gaussian blobs in the box [−½, ½]³."""
    c1, s1 = np.array([-0.18, -0.08, 0.06]), 0.17
    c2, s2 = np.array([0.2, 0.14, -0.1]), 0.12
    d1 = np.sum((p - c1) ** 2, axis=-1)
    d2 = np.sum((p - c2) ** 2, axis=-1)
    return np.exp(-d1 / (2 * s1 * s1)) + 0.8 * np.exp(-d2 / (2 * s2 * s2))
