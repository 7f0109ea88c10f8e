"""Running per-episode statistics of the logged channels: one pass per block, merged across
blocks (Chan et al.) and pooled across episodes, exact to rounding."""

from __future__ import annotations

import numpy as np

# channels whose exact statistics the file carries (the large M and joint_pos are left out)
STATS_CHANNELS = (
    "q",
    "qd",
    "tau",
    "q_exact",
    "qd_exact",
    "qdd_exact",
    "tau_exact",
    "ctrl_applied",
    "qfrc_bias",
    "qfrc_constraint",
    "ee_pos",
    "loop_gap",
)
MOMENTS = ("mean", "m2", "min", "max")  # a channel's running statistics besides its count


def partial_stats(x: np.ndarray) -> dict:
    """Per-episode, per-component count, mean, sum of squared deviations, min, max over the
    frames of x (E, B, ...), axis 1.

    Sums are taken about each episode's first frame, which keeps the one-pass variance accurate
    when the mean is far from zero.
    """
    E, B = x.shape[:2]
    shape = x.shape[2:]
    # (E, components, frames), a copy (shifted in place below): reductions along rows are ~4x faster
    rows = x.reshape(E, B, -1).transpose(0, 2, 1).copy()
    low, high = rows.min(axis=2), rows.max(axis=2)  # of the values themselves: (x − first) + first need not be x
    first = rows[:, :, :1].copy()
    rows -= first
    total = rows.sum(axis=2)
    squares = np.einsum("ecb,ecb->ec", rows, rows)
    mean = first[:, :, 0] + total / B
    m2 = np.maximum(squares - total**2 / B, 0.0)
    return {"count": B, **{key: value.reshape((E,) + shape) for key, value in (("mean", mean), ("m2", m2), ("min", low), ("max", high))}}


def merge_stats(parts: list[dict]) -> dict:
    """Chan et al.'s pairwise merge of partial statistics, in list order (deterministic); the
    arrays may carry leading per-episode axes."""
    total = None
    for p in parts:
        if total is None:
            total = {k: np.array(v, dtype=float) if k != "count" else v for k, v in p.items()}
            continue
        n_a, n_b = total["count"], p["count"]
        delta = np.asarray(p["mean"]) - total["mean"]
        n = n_a + n_b
        total["mean"] = total["mean"] + delta * (n_b / n)
        total["m2"] = total["m2"] + np.asarray(p["m2"]) + delta**2 * (n_a * n_b / n)
        total["min"] = np.minimum(total["min"], p["min"])
        total["max"] = np.maximum(total["max"], p["max"])
        total["count"] = n
    return total


def pool_stats(count: np.ndarray, mean: np.ndarray, m2: np.ndarray, low: np.ndarray, high: np.ndarray) -> dict:
    """The statistics of E parts pooled at once, each given stacked along axis 0 (count (E,),
    the others (E, ...)): mean = Σ nᵢ μᵢ / N and m2 = Σ m2ᵢ + Σ nᵢ (μᵢ − mean)², the two-pass form
    of ``merge_stats`` without its E sequential steps."""
    n = np.asarray(count, dtype=float).reshape((-1,) + (1,) * (np.ndim(mean) - 1))
    total = n.sum()
    pooled = (n * mean).sum(axis=0) / total
    return {
        "count": int(total),
        "mean": pooled,
        "m2": m2.sum(axis=0) + (n * (mean - pooled) ** 2).sum(axis=0),
        "min": low.min(axis=0),
        "max": high.max(axis=0),
    }
