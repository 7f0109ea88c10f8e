"""Prediction where nothing is differentiated, on a CPU: numpy paths for the two parts of a model
whose many small torch operations dominate a batch-1 prediction, the loop closure's Gauss–Newton
step (in MuJoCo's kinematics) and the graph's adjacency, each the same to round-off
(tests/learn/test_models.py). Nothing takes them unless asked: ``numpy_paths()`` turns them on
for a block (evaluation's ``run_model``, ``Predictor``, the latency benchmark); training, and a
model called on its own, run the one torch path."""

from __future__ import annotations

import contextlib
import threading
import weakref

import mujoco
import numpy as np
import torch
import torch.nn.functional as F

from hybridmech.learn.kinematics import compile_mjcf

_STATE = threading.local()
_KINEMATICS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # LoopClosure -> per file (model, data, site pairs) or None


@contextlib.contextmanager
def numpy_paths():
    """Within the block (this thread), models predict through the numpy paths where they can."""
    previous = numpy_paths_on()
    _STATE.on = True
    try:
        yield
    finally:
        _STATE.on = previous


def numpy_paths_on() -> bool:
    return getattr(_STATE, "on", False)


def _kinematics(closure) -> list:
    """MuJoCo's model and data of each of ``closure``'s mechanisms, with its connects' site pairs;
    None for a mechanism whose loops are not all site connects."""
    if closure not in _KINEMATICS:
        out = []
        for text in closure.mjcf:
            model = compile_mjcf(text)
            active = [e for e in range(model.neq) if model.eq_active0[e]]
            site_connects = all(
                int(model.eq_type[e]) == int(mujoco.mjtEq.mjEQ_CONNECT) and int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE) for e in active
            )
            pairs = (model.eq_obj1id[active].astype(int), model.eq_obj2id[active].astype(int))  # the sites of each connect
            out.append((model, mujoco.MjData(model), pairs) if site_connects else None)
        _KINEMATICS[closure] = out
    return _KINEMATICS[closure]


def close(closure, dq: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
    """``LoopClosure``'s step in MuJoCo's kinematics and numpy, float64: ~3 µs a state and a dozen
    array operations where the torch tree's hundreds of small operations make a batch-1 prediction
    of ``full`` 4x slower; the same step to round-off. None where a file's loops are not
    site connects (the torch path handles those)."""
    kinematics = _kinematics(closure)
    if not all(k is not None or not passive for k, passive in zip(kinematics, closure.passive, strict=True)):
        return None
    files, dq_np = batch["meta"].numpy()[:, 0], dq.detach().numpy()
    q = batch["q_last"].numpy()[:, None].astype(np.float64) + dq_np  # (B, H, J) predicted angles
    history = batch["q_hist"].numpy()[:, -closure.offset_frames:].astype(np.float64)  # (B, K, J) measured
    step = np.zeros(q.shape)
    for f in set(files.tolist()):
        passive = closure.passive[f]
        if not passive:
            continue
        rows, nv = slice(None) if len(closure.passive) == 1 else np.flatnonzero(files == f), kinematics[f][0].nv
        residual, jac = _violation(kinematics[f], q[rows, :, :nv], jacobian=True)  # (n, H, C), (n, H, C, nv)
        residual -= _violation(kinematics[f], history[rows, :, :nv])[0].sum(1, keepdims=True) / closure.offset_frames  # − r₀
        jac_p = jac[..., passive]  # (n, H, C, P)
        normal = jac_p.swapaxes(-1, -2) @ jac_p  # (n, H, P, P)
        mu = closure.damping * np.maximum(np.trace(normal, axis1=-2, axis2=-1) / len(passive), 1e-30)
        normal += mu[..., None, None] * np.eye(len(passive))
        closed = step[rows, :, :nv] if isinstance(rows, slice) else np.zeros((len(rows), *q.shape[1:2], nv))  # (n, H, nv)
        closed[..., passive] = -np.linalg.solve(normal, jac_p.swapaxes(-1, -2) @ residual[..., None])[..., 0]
        step[rows, :, :nv] = closed
    return torch.from_numpy(dq_np + step.astype(dq_np.dtype))


def _violation(kinematics, q: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """MuJoCo's ``Dynamics.loop_residual`` of one file's mechanism (``kinematics``: its model, data
    and connect site pairs) at q (..., nv): the site gaps (..., C) and, with ``jacobian``, their
    Jacobian (..., C, nv)."""
    model, data, (first, second) = kinematics
    states = q.reshape(-1, model.nv)
    sites = np.concatenate([first, second])
    positions = np.empty((len(states), len(sites), 3))
    jac = np.empty((len(states), len(sites), 3, model.nv)) if jacobian else None
    qpos, site_xpos = data.qpos, data.site_xpos  # views of data's own arrays, fetched once
    for i, state in enumerate(states):
        qpos[:] = state
        mujoco.mj_kinematics(model, data)
        positions[i] = site_xpos[sites]
        if jacobian:
            mujoco.mj_comPos(model, data)
            for s, site in enumerate(sites.tolist()):
                mujoco.mj_jacSite(model, data, jac[i, s], None, site)
    pairs, lead = len(first), q.shape[:-1]
    residual = (positions[:, :pairs] - positions[:, pairs:]).reshape(*lead, 3 * pairs)  # 3 rows per connect
    if jacobian:
        jac = (jac[:, :pairs] - jac[:, pairs:]).reshape(*lead, 3 * pairs, model.nv)
    return residual, jac


def adjacency(graph, q: np.ndarray, files: np.ndarray) -> np.ndarray:
    """``DynamicGraph.adjacency`` in numpy: the same formula, ~20 array operations at ~1 µs where
    torch takes ~5 µs each."""
    A = graph._coupling_numpy(q, files) + float(F.softplus(graph.base)) * graph.topology_numpy[files][:, None]
    delta = A - np.concatenate([A[:, :1], A[:, :-1]], 1)
    A = A * (1 + np.tanh(float(graph.gain) * delta * graph.token_rate_hz)) + np.eye(A.shape[-1], dtype=A.dtype)
    scale = 1 / np.sqrt(A.sum(-1))
    return scale[..., :, None] * A * scale[..., None, :]
