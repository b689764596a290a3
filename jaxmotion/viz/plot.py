"""Joint position / velocity / acceleration / jerk profiles of a plan, with the robot's limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_trajectory(plan, robot, path: str | Path, title: str = "") -> Path:
    """Save a 4-panel PNG of q, qd, qdd, qddd over time (limits dashed). Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = plan.trajectory()
    t = tr["t"]
    limits = [(np.asarray(robot.lower), np.asarray(robot.upper)), np.asarray(robot.velocity_limit),
              np.asarray(robot.acceleration_limit), np.asarray(robot.jerk_limit)]
    names = ["position (rad)", "velocity (rad/s)", "acceleration (rad/s$^2$)", "jerk (rad/s$^3$)"]
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    for ax, key, name, lim in zip(axes, ["q", "qd", "qdd", "qddd"], names, limits):
        y = tr[key]
        for j in range(y.shape[1]):
            ax.plot(t, y[:, j], label=robot.joint_names[j], lw=1.4)
        if key != "q":  # symmetric limits: the tightest joint's limit
            m = float(np.min(lim))
            ax.axhline(m, ls="--", c="k", lw=0.8)
            ax.axhline(-m, ls="--", c="k", lw=0.8)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=4, fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or f"{robot.name}: motion time {float(plan.motion_time):.2f} s")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
