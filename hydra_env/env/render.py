"""BEV image of the env's last step, in the ego frame: GT (green), final boxes (red), each agent's
true pose (filled) and reported pose (hollow, joined by a line), coloured by the route it took."""

from __future__ import annotations

from typing import Any

import numpy as np

from hydra_env.data.render import box_patches

__all__ = ["ROUTE_COLORS", "render_step", "show", "close"]

ROUTE_COLORS = {"DROP": "#7f7f7f", "LATE": "#1f77b4", "INTERMEDIATE": "#ff7f0e", None: "#9467bd"}
"""Agent colours by route (None: no route yet, e.g. right after reset)."""


def render_step(env: Any, size_px: int = 640) -> np.ndarray:
    """``(size_px, size_px, 3)`` uint8 image of ``env``'s current frame and its last step."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_facecolor("#f7f7f7")
    r = env.config.eval_range
    last = env.last
    if last is not None:
        box_patches(ax, last.gt.boxes, "#2ca02c", fill=False, z=3, lw=1.4)
        box_patches(ax, last.final.boxes, "#d62728", fill=False, z=4, lw=0.9)
        for agent, route in last.routes.items():
            _draw_agent(ax, last.true[agent], last.reported[agent], ROUTE_COLORS[route.name])
    else:
        for true, reported in env.collaborator_poses().values():
            _draw_agent(ax, true, reported, ROUTE_COLORS[None])
    ax.plot([0], [0], marker="*", markersize=16, color="#2ca02c", markeredgecolor="black", zorder=6)
    ax.set_xlim(-r, r)
    ax.set_ylim(-r, r)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    handles = [Line2D([], [], color="#2ca02c", label="ground truth"), Line2D([], [], color="#d62728", label="final")]
    handles += [Line2D([], [], marker="o", linestyle="none", color=c, label=k.lower()) for k, c in ROUTE_COLORS.items()
                if k is not None]
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    s, t = env.sequence, env.frame_index
    text = f"seq {s} frame {t}"
    if last is not None:
        text += f"  AP@{env.config.reward_iou:g} {last.score.reward:.3f}"
    ax.text(0.01, 0.99, text, transform=ax.transAxes, va="top", fontsize=9)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return image


def _draw_agent(ax: Any, true: np.ndarray, reported: np.ndarray, color: str) -> None:
    """One agent: its true pose (filled, with a heading arrow), its reported pose (hollow), a line between."""
    ax.plot([true[0]], [true[1]], marker="^", markersize=10, color=color, markeredgecolor="black", zorder=6)
    ax.plot([reported[0]], [reported[1]], marker="^", markersize=10, markerfacecolor="none", markeredgecolor=color,
            zorder=6)
    ax.plot([true[0], reported[0]], [true[1], reported[1]], color=color, lw=0.8, zorder=5)
    ax.arrow(true[0], true[1], 3 * np.cos(true[2]), 3 * np.sin(true[2]), width=0.2, color=color, zorder=6)


def show(image: np.ndarray, viewer: Any = None) -> Any:
    """Show ``image`` in a matplotlib window (only for ``render_mode="human"``)."""
    import matplotlib.pyplot as plt

    if viewer is None:
        fig, ax = plt.subplots()
        ax.axis("off")
        viewer = (fig, ax.imshow(image))
    else:
        viewer[1].set_data(image)
    plt.pause(0.001)
    return viewer


def close(viewer: Any) -> None:
    """Close the window :func:`show` opened."""
    import matplotlib.pyplot as plt

    plt.close(viewer[0])
