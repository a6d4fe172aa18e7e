"""The paper's four figures (matplotlib is optional and imported here only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import save_figure
from .errors import MissingExtraError
from .experiment import Trajectory
from .topology import n_topologies, paper_name

_STYLE = {
    "coalitional": {"color": "tab:blue", "ls": "-"},
    "centralized": {"color": "tab:green", "ls": "--"},
    "decentralized": {"color": "tab:red", "ls": ":"},
}


def pyplot_module():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError(
            "plots need matplotlib: pip install 'coalenv[plot]' (or pip install matplotlib)"
        ) from None
    return plt


def plot_reproduction(results: dict[str, Trajectory], outdir: str | Path, config) -> list[Path]:
    """Write distance error, relative speed, acceleration and topology timeline PNGs."""
    plt = pyplot_module()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    n = config.n_cars
    paths = []
    for idx, (fname, label) in enumerate(
        [
            ("distance_error.png", r"distance error $\Delta d_i$ [m]"),
            ("relative_speed.png", r"relative speed $\Delta v_i$ [m/s]"),
            ("acceleration.png", r"acceleration $a_i$ [m/s$^2$]"),
        ]
    ):
        fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n), sharex=True)
        axes = np.atleast_1d(axes)
        for car in range(n):
            ax = axes[car]
            for scheme, tr in results.items():
                ax.plot(tr.t, tr.X[:, 3 * car + idx], label=scheme, lw=1.3, **_STYLE.get(scheme, {}))
            ax.set_ylabel(f"car {car + 1}")
            ax.grid(alpha=0.3)
        axes[0].set_title(label)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[-1].set_xlabel("time [s]")
        fig.tight_layout()
        paths.append(save_figure(fig, outdir / fname, dpi=110))
        plt.close(fig)
    tr = results["coalitional"]
    fig, ax = plt.subplots(figsize=(7, 2.4))
    dt = tr.period_steps * config.ts
    t = np.arange(len(tr.topologies)) * dt
    # y position: the paper's index Λk where the paper names the topology, else the mask
    all_masks = list(range(n_topologies(config)))
    names = [paper_name(m, config) for m in all_masks]
    ypos = {m: (int(nm[1:]) if nm.startswith("Λ") else m) for m, nm in zip(all_masks, names)}
    y = np.array([ypos[m] for m in tr.topologies])
    ax.step(np.append(t, t[-1] + dt), np.append(y, y[-1]), where="post", color="tab:blue")
    ax.set_yticks([ypos[m] for m in all_masks])
    ax.set_yticklabels(names, fontsize=7)
    ax.set_xlabel("time [s]")
    ax.set_title("topology chosen by the LMI switcher")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths.append(save_figure(fig, outdir / "topologies.png", dpi=110))
    plt.close(fig)
    return paths
