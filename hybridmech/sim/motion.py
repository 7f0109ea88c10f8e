"""Reference motions of the actuated joints: named, seeded families within limits and bounds.

Each family returns the reference angle, velocity and acceleration at the given times, in
closed form (so the derivatives are exact, not finite differences), starting at rest at home
through a smooth ramp, staying within ``home ± range_fraction·half-range`` and scaled so that
no joint exceeds the velocity and acceleration bounds.

- ``smooth``: a sum of a few random sinusoids (0.05–0.4 Hz) per joint;
- ``point_to_point``: synchronized minimum-jerk moves between random targets, with dwells;
- ``scan``: a periodic raster, as an antenna positioner runs: the first joint sweeps, the
  others follow at integer frequency ratios (a Lissajous pattern).
"""

from __future__ import annotations

import numpy as np

from hybridmech.sim import libm
from hybridmech.sim.scenario import Motion


def _smoothstep(t: np.ndarray, ramp: float):
    """w(t) rising 0 → 1 over [0, ramp] with zero 1st and 2nd derivatives at both ends (t
    before ramp: ``_ramped`` asks for no others, so a ramp of 0 asks for none)."""
    s = np.clip(t / ramp, 0.0, 1.0)
    inside = (t > 0) & (t < ramp)
    w = libm.power(s, 3) * (10 - 15 * s + 6 * s**2)
    dw = np.where(inside, 30 * s**2 * (1 - s) ** 2 / ramp, 0.0)
    ddw = np.where(inside, 60 * s * (1 - s) * (1 - 2 * s) / ramp**2, 0.0)
    return w, dw, ddw


def _sinusoids(t, amplitude, omega, phase):
    """Σ over the last axis of a·sin(ωt + φ) (parameters (na, n)) and its two derivatives, each
    (K, na); one harmonic at a time (numpy sums a short last axis slowly)."""
    f, df, ddf = (np.zeros((len(t), len(amplitude))) for _ in range(3))
    for h in range(amplitude.shape[1]):
        a, w = amplitude[:, h], omega[:, h]
        arg = t[:, None] * w + phase[:, h]
        sin = libm.sin(arg)
        f += a * sin
        df += a * w * libm.cos(arg)
        ddf -= a * w**2 * sin
    return f, df, ddf


def _ramped(t, f, df, ddf, ramp):
    """(w·f)(t) and its two derivatives, in place; from t = ramp on (t ascends) w = 1 and
    w' = w'' = 0 exactly, so only the ramp's rows change."""
    n = int(np.searchsorted(t, ramp))
    w, dw, ddw = (x[:, None] for x in _smoothstep(t[:n], ramp))
    g, dg, ddg = f[:n], df[:n], ddf[:n]  # views of the ramp's rows
    g[:], dg[:], ddg[:] = w * g, dw * g + w * dg, ddw * g + 2 * dw * dg + w * ddg
    return f, df, ddf


def _smooth(t, half, rng, m: Motion):
    na = len(half)
    n = 3
    omega = 2 * np.pi * rng.uniform(0.05, 0.4, (na, n))
    phase = rng.uniform(0, 2 * np.pi, (na, n))
    weight = rng.uniform(0.3, 1.0, (na, n))
    amplitude = half[:, None] * weight / weight.sum(1, keepdims=True)
    return _ramped(t, *_sinusoids(t, amplitude, omega, phase), m.ramp_s)


def _scan(t, half, rng, m: Motion):
    na = len(half)
    base = 2 * np.pi * rng.uniform(0.08, 0.2)
    ratio = np.concatenate([[1.0], rng.integers(2, 6, na - 1)]) if na > 1 else np.ones(1)
    omega = (base * ratio)[:, None]
    phase = rng.uniform(0, 2 * np.pi, (na, 1))
    amplitude = half[:, None] * rng.uniform(0.6, 1.0, (na, 1))
    return _ramped(t, *_sinusoids(t, amplitude, omega, phase), m.ramp_s)


def _point_to_point(t, half, rng, m: Motion):
    """Synchronized quintic (minimum-jerk) moves: peak speed 15/8·Δ/T, peak accel 10/√3·Δ/T²."""
    na, end = len(half), t[-1] if len(t) else 0.0
    knots, targets = [0.0], [np.zeros(na)]
    while knots[-1] <= end:
        goal = rng.uniform(-1, 1, na) * half
        delta = np.abs(goal - targets[-1]).max()
        duration = max(15 / 8 * delta / m.max_velocity, np.sqrt(10 / np.sqrt(3) * delta / m.max_acceleration), 0.2) * 1.05
        dwell = rng.uniform(0.1, 0.8)
        knots += [knots[-1] + dwell, knots[-1] + dwell + duration]
        targets += [targets[-1], goal]
    knots, targets = np.array(knots), np.array(targets)
    seg = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
    t0, t1 = knots[seg], knots[seg + 1]
    span = np.maximum(t1 - t0, 1e-12)
    s = np.clip((t - t0) / span, 0, 1)[:, None]
    a, b, T = targets[seg], targets[seg + 1], span[:, None]
    s3, s4, s5 = (libm.power(s, k) for k in (3, 4, 5))  # numpy's powers above 2 dispatch by CPU
    shape = 10 * s3 - 15 * s4 + 6 * s5
    dshape = (30 * s**2 - 60 * s3 + 30 * s4) / T
    ddshape = (60 * s - 180 * s**2 + 120 * s3) / T**2
    return a + (b - a) * shape, (b - a) * dshape, (b - a) * ddshape


FAMILIES = {"smooth": _smooth, "point_to_point": _point_to_point, "scan": _scan}


def reference(family: str, t: np.ndarray, home: np.ndarray, lower: np.ndarray, upper: np.ndarray, motion: Motion, rng: np.random.Generator):
    """(θ, θ̇, θ̈), each (K, na), of ``family`` at times ``t`` (K,) for the actuated joints.

    ``lower``/``upper`` are the joint limits (±inf where unlimited: a half-range of 1 is used).
    """
    if family not in FAMILIES:
        raise ValueError(f"unknown motion family {family!r}; choose one of {', '.join(FAMILIES)}")
    finite = np.isfinite(lower) & np.isfinite(upper)
    room = np.where(finite, np.minimum(home - lower, upper - home), 1.0)
    half = motion.range_fraction * np.maximum(room, 0.0)
    q, dq, ddq = FAMILIES[family](t, half, rng, motion)
    # one scale for the whole motion keeps its shape; shrinking only ever tightens the range bound
    peak_v, peak_a = np.abs(dq).max(initial=0.0), np.abs(ddq).max(initial=0.0)
    scale = min(1.0, motion.max_velocity / max(peak_v, 1e-12), motion.max_acceleration / max(peak_a, 1e-12))
    return home + scale * q, scale * dq, scale * ddq
