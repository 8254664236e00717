"""Streaming, mergeable feature statistics (mean, std, min, max, q01, q99, count).

Each ingest task summarises its own frames exactly (count, mean, M2, min, max and a 201-point quantile
grid); the merge combines task summaries in plan order (Chan et al. for mean/variance, a weighted quantile
over the grids for q01/q99). With one task the quantiles are exact (np.quantile, linear); with several
they are approximate to within the grid spacing of each part. Everything is float64 until written.
"""

from __future__ import annotations

from typing import Any

import numpy as np

GRID = np.linspace(0.0, 1.0, 201)  # quantile levels stored per part (0.5 % apart)
Q_LOW, Q_HIGH = 2, 198  # indices of 0.01 and 0.99 in GRID


def summarize(x: np.ndarray) -> dict[str, Any]:
    """x: [N, D] -> a part summary (JSON-serialisable)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    mean = x.mean(axis=0)
    return {
        "count": int(n),
        "mean": mean.tolist(),
        "m2": ((x - mean) ** 2).sum(axis=0).tolist(),
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "grid": np.quantile(x, GRID, axis=0).T.tolist(),  # [D, 201]
    }


def merge(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Combine part summaries (in the given order) into final statistics."""
    parts = [p for p in parts if p["count"] > 0]
    if not parts:
        raise ValueError("no frames to compute statistics from")
    n = 0
    mean = np.zeros(len(parts[0]["mean"]))
    m2 = np.zeros_like(mean)
    for p in parts:
        nb, mb, m2b = p["count"], np.asarray(p["mean"]), np.asarray(p["m2"])
        delta = mb - mean
        tot = n + nb
        mean = mean + delta * (nb / tot)
        m2 = m2 + m2b + delta**2 * (n * nb / tot)
        n = tot
    lo = np.min([p["min"] for p in parts], axis=0)
    hi = np.max([p["max"] for p in parts], axis=0)
    if len(parts) == 1:
        grid = np.asarray(parts[0]["grid"])
        q01, q99 = grid[:, Q_LOW], grid[:, Q_HIGH]
    else:
        q01, q99 = _weighted_quantiles(parts, (0.01, 0.99))
    return {
        "count": int(n),
        "mean": mean.tolist(),
        "std": np.sqrt(m2 / n).tolist(),
        "min": lo.tolist(),
        "max": hi.tolist(),
        "q01": np.asarray(q01).tolist(),
        "q99": np.asarray(q99).tolist(),
    }


def _weighted_quantiles(parts: list[dict[str, Any]], levels: tuple[float, ...]) -> list[np.ndarray]:
    grids = np.concatenate([np.asarray(p["grid"]) for p in parts], axis=1)  # [D, parts * 201]
    weights = np.concatenate([np.full(len(GRID), p["count"] / len(GRID)) for p in parts])
    out = [np.empty(grids.shape[0]) for _ in levels]
    for d in range(grids.shape[0]):
        order = np.argsort(grids[d], kind="stable")
        values, w = grids[d][order], weights[order]
        cdf = (np.cumsum(w) - 0.5 * w) / w.sum()
        for i, q in enumerate(levels):
            out[i][d] = np.interp(q, cdf, values)
    return out
