"""What ``hybridmech info`` shows of a dataset, as plain data: its identity, composition per split,
structural configurations, signal statistics and schema. The CLI prints it as tables or, with
``--json``, as one JSON object; both read this one description."""

from __future__ import annotations

import numpy as np

from hybridmech.data.reader import Dataset

# the windows column of the composition: the default recipe's shape (T_in = 40, H = 10 at 100 Hz)
WINDOW = {"input_frames": 40, "horizon": 10, "rate_hz": 100.0}
SPLITS = ("train", "val", "test")
# (channel, label, unit, scale to the unit): the measured signals of Table 1
MODALITIES = (("q", "joint angle", "deg", np.rad2deg(1)), ("qd", "joint velocity", "deg/s", np.rad2deg(1)), ("tau", "driving torque", "N·m", 1.0))


def describe(ds: Dataset) -> dict:
    """The whole description of ``ds`` (reads every frame once, for the mean |x| of Table 1)."""
    a = ds.attrs
    return {
        "file": str(ds.path),
        "mechanism": a["mechanism"],
        "title": a["title"],
        "format": a["format"],
        "format_version": f"{int(a['format_version'])}.{int(a.get('format_minor', 0))}",
        "versions": {"hybridmech": a["hybridmech_version"], "mujoco": a["mujoco_version"], "numpy": a["numpy_version"]},
        "joints": [{"name": n, "actuated": bool(act)} for n, act in zip(ds.joint_names, ds.actuated, strict=True)],
        "frames_per_episode": int(ds.frames_per_episode),
        "composition": _composition(ds),
        "diverged": int(a.get("diverged", 0)),
        "configurations": _configurations(ds),
        "signals": _signals(ds),
        "per_joint": _per_joint(ds),
        "schema": [{"name": c["name"], "shape": list(c["shape"]), "unit": c["unit"], "description": c["description"]} for c in ds.schema],
    }


def _composition(ds: Dataset) -> dict:
    e, K = ds.episodes, ds.frames_per_episode
    decim = max(1, int(round(1 / WINDOW["rate_hz"] / float(ds.attrs["cycle_s"]))))
    per_episode = max(0, K // decim - WINDOW["input_frames"] - WINDOW["horizon"] + 1)
    out = {"window": dict(WINDOW)}
    for name in SPLITS:
        mask = ds.split(name)
        n = int(mask.sum())
        out[name] = {"episodes": n, "frames": n * K, "windows": n * per_episode, "configurations": len(set(e.config[mask].tolist()))}
    return out


def _configurations(ds: Dataset) -> list[dict]:
    e = ds.episodes
    out = []
    for k in range(ds.configs):
        attrs = ds.config_attrs(k)
        perts = [p["text"] for p in attrs["perturbations"]]
        out.append({"index": k, "id": attrs["config_id"], "perturbations": perts, "episodes": int((e.config == k).sum())})
    return out


def _signals(ds: Dataset) -> list[dict]:
    """Table 1: each measured signal pooled over the actuated joints, in its unit."""
    act = ds.actuated
    out = []
    for name, label, unit, scale in MODALITIES:
        s = ds.stats(name)
        mean, std = s["mean"][act] * scale, s["std"][act] * scale
        pooled_mean = mean.mean()
        out.append(
            {
                "channel": name,
                "label": label,
                "unit": unit,
                "mean": float(pooled_mean),
                "std": float(np.sqrt(np.mean(std**2 + (mean - pooled_mean) ** 2))),  # pooled over the joints
                "max": float((s["max"][act] * scale).max()),
                "min": float((s["min"][act] * scale).min()),
                "mean_abs": float(_mean_abs(ds, name, act) * scale),
            }
        )
    return out


def _per_joint(ds: Dataset) -> list[dict]:
    q, qd, tau = ds.stats("q"), ds.stats("qd"), ds.stats("tau")
    return [
        {
            "joint": name,
            "angle_mean_deg": float(np.rad2deg(q["mean"][j])),
            "angle_std_deg": float(np.rad2deg(q["std"][j])),
            "velocity_std_deg_s": float(np.rad2deg(qd["std"][j])),
            "torque_mean_nm": float(tau["mean"][j]),
            "torque_std_nm": float(tau["std"][j]),
        }
        for j, name in enumerate(ds.joint_names)
    ]


def _mean_abs(ds: Dataset, name: str, act) -> float:
    channel = ds.channel(name)
    total, count = 0.0, 0
    for start in range(0, channel.shape[0], 1 << 17):  # in blocks: a big file never sits in memory
        block = channel[start : start + (1 << 17)][:, act]
        total += np.abs(block).sum()
        count += block.size
    return total / max(count, 1)
