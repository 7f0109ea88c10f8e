"""The plots of ``hybridmech eval``: drawn from a ``learn.evaluate.Evaluation``."""

from __future__ import annotations

import numpy as np

from hybridmech.learn.evaluate import Evaluation


def write_plots(ev: Evaluation) -> None:
    """PNG plots of an evaluation into its folder: the end-effector path of its first episode in 3-D
    and over time, per-joint errors, and the error against the horizon."""
    out, pred, detail, spec, joint_names, model_name = ev.out, ev.pred, ev.detail, ev.spec, ev.joint_names, ev.model
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    e, ee_pred = detail["ee_error"], detail["ee_pred"]
    # one test episode, predictions tiled every H frames: the trajectory a reader can follow
    episode = pred.meta[0, 2]  # the first window's episode row (of its file)
    rows = np.flatnonzero((pred.meta[:, [0, 2]] == pred.meta[0, [0, 2]]).all(1))
    rows = rows[np.argsort(pred.meta[rows, 3])][:: spec.horizon]
    true_path = pred.ee_true[rows].reshape(-1, 3) * 1e3
    pred_path = ee_pred[rows].reshape(-1, 3) * 1e3
    t = (pred.meta[rows, 3][:, None] + np.arange(1, spec.horizon + 1)).reshape(-1) / spec.rate_hz

    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*true_path.T, color="tab:blue", label="true")
    ax.plot(*pred_path.T, "--", color="tab:red", label=f"{model_name} (every {spec.horizon}-step forecast)")
    ax.scatter(*true_path[0], color="green", label="start")
    ax.scatter(*true_path[-1], color="black", label="end")
    ax.set_xlabel("x [mm]"), ax.set_ylabel("y [mm]"), ax.set_zlabel("z [mm]")
    ax.legend(fontsize=7)
    ax.set_title(f"end-effector trajectory, test episode {episode}")
    fig.tight_layout()
    fig.savefig(out / "ee_trajectory_3d.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for i, axis in enumerate("xyz"):
        axes[i].plot(t, true_path[:, i], color="tab:blue", label="true")
        axes[i].plot(t, pred_path[:, i], "--", color="tab:red", label="predicted")
        axes[i].set_ylabel(f"{axis} [mm]")
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("end-effector position: x / y / z time response")
    fig.tight_layout()
    fig.savefig(out / "ee_xyz_time.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4))
    joint_e = detail["joint_error"]
    data = [joint_e[:, :, j][pred.mask[:, j]].ravel() for j in range(len(joint_names)) if pred.mask[:, j].any()]
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(data) + 1), [n for j, n in enumerate(joint_names) if pred.mask[:, j].any()], rotation=30)
    ax.set_ylabel("joint position error [mm]")
    ax.set_title("per-joint position error (forward kinematics), all windows and steps")
    fig.tight_layout()
    fig.savefig(out / "joint_error_box.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    steps = np.arange(1, e.shape[1] + 1)
    ax.plot(steps * 1e3 / spec.rate_hz, np.sqrt((e**2).mean(0)), "o-", label="RMSE at step k")
    ax.plot(steps * 1e3 / spec.rate_hz, e.mean(0), "s-", label="MAE at step k")
    ax.set_xlabel("horizon [ms]")
    ax.set_ylabel("end-effector error [mm]")
    ax.set_title("error vs horizon")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "error_vs_horizon.png", dpi=120)
    plt.close(fig)
