"""Rendering of the platoon envs (matplotlib, imported only here)."""

from __future__ import annotations

import weakref

import numpy as np

from .errors import MissingExtraError
from .topology import paper_name

#: The figure of every env that rendered (dropped with the env).
_FIGURES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
SPACING_M = 10.0  # drawn gap between consecutive cars at zero distance error


def _pyplot(human: bool):
    try:
        import matplotlib

        if not human:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError("rendering needs matplotlib: pip install 'coalenv[plot]'") from None
    return plt


def render_platoon(env, mode: str):
    """Draw the cars (coloured by coalition, enabled links as arcs) and the topology timeline."""
    plt = _pyplot(mode == "human")
    cfg = env.config
    st = env.state
    n = cfg.n_cars
    fig = _FIGURES.get(env)
    if fig is None:
        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 3.6), gridspec_kw={"height_ratios": [2, 1]})
        _FIGURES[env] = fig
    ax1, ax2 = fig.axes
    ax1.clear()
    ax2.clear()
    dd = st["x"][0::3]
    pos = -SPACING_M * np.arange(1, n + 1) - np.cumsum(dd)
    colours = plt.get_cmap("tab10")
    coal = env.model.coalitions[st["topology"]]
    car_colour = {}
    for ci, group in enumerate(coal):
        for car in group:
            car_colour[car] = colours(ci % 10)
    ax1.plot([0.0], [0.0], marker=">", ms=14, color="black")
    ax1.text(0.0, 0.35, "leader", ha="center", fontsize=7)
    for i in range(n):
        ax1.plot([pos[i]], [0.0], marker="s", ms=14, color=car_colour[i + 1])
        ax1.text(pos[i], -0.45, f"{i + 1}\n{dd[i]:+.2f} m", ha="center", va="top", fontsize=7)
    for k, (a, b) in enumerate(cfg.links):
        if st["topology"] >> k & 1:
            xa, xb = pos[a - 1], pos[b - 1]
            t = np.linspace(0, np.pi, 30)
            ax1.plot((xa + xb) / 2 + (xa - xb) / 2 * np.cos(t), 0.15 + 0.25 * np.sin(t), color="grey", lw=1)
    ax1.set_ylim(-1.2, 1.0)
    ax1.set_xlim(pos.min() - SPACING_M, SPACING_M)
    ax1.set_yticks([])
    ax1.set_title(
        f"t = {st['k'] * cfg.ts:.1f} s   topology {paper_name(st['topology'], cfg)}   ρ = {st['rho']:.3g}",
        fontsize=9,
    )
    hist = env.topology_history or [st["topology"]]
    t = np.arange(len(hist) + 1) * cfg.period_steps * cfg.ts
    ax2.step(t, list(hist) + [hist[-1]], where="post", color="tab:blue")
    ax2.set_ylim(-0.5, env.n_topologies - 0.5)
    ax2.set_xlim(0, env.n_decisions * cfg.period_steps * cfg.ts)
    ax2.set_ylabel("mask", fontsize=8)
    ax2.set_xlabel("time [s]", fontsize=8)
    fig.tight_layout()
    if mode == "human":
        plt.pause(1.0 / env.metadata["render_fps"])
        return None
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def close_figure(env) -> None:
    fig = _FIGURES.pop(env, None)
    if fig is not None:
        import matplotlib.pyplot as plt

        plt.close(fig)
