"""Bird's-eye figure of a case run, like the paper's bird views: road, reference path, trajectories over time."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..core import geometry  # noqa: E402
from ..core.paths import get_path  # noqa: E402


def _road(ax) -> None:
    seg = geometry.ROAD_EDGE_SEGMENTS.numpy()
    for x0, y0, x1, y1 in seg:
        ax.plot([x0, x1], [y0, y1], color="0.25", lw=1.2)
    j = geometry.JUNCTION_HALF
    for sign in (-1, 1):  # centre lines and lane lines on the arms
        for a, b in ((j, 70), (-70, -j)):
            ax.plot([0, 0], [a, b], color="0.5", lw=0.8)
            ax.plot([a, b], [0, 0], color="0.5", lw=0.8)
            for off in (geometry.LANE_WIDTH, 2 * geometry.LANE_WIDTH):
                ax.plot([sign * off] * 2, [a, b], color="0.8", lw=0.5, ls="--")
                ax.plot([a, b], [sign * off] * 2, color="0.8", lw=0.5, ls="--")


def draw(result, case, summary: dict, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 7))
    _road(ax)
    ref = get_path(case.route, case.exit_lane).points
    ax.plot(ref[:, 0], ref[:, 1], color="tab:green", lw=1, ls=":", label="reference path")
    snaps = result.snapshots
    t = np.array([s.t for s in snaps])
    ego = np.array([s.ego for s in snaps])
    sc = ax.scatter(ego[:, 3], ego[:, 4], c=t, cmap="viridis", s=8, label="ego", zorder=3)
    tracks: dict[str, list] = {}
    for s in snaps:
        for vid, x, y, _v, _phi in s.vehicles:
            tracks.setdefault(vid, []).append((s.t, x, y))
    for vid, pts in tracks.items():
        p = np.array(pts)
        ax.scatter(p[:, 1], p[:, 2], c=p[:, 0], cmap="viridis", s=8, marker="s", zorder=2)
        ax.annotate(vid, (p[0, 1], p[0, 2]), fontsize=7, color="tab:red")
    for k in range(0, len(snaps), 20):  # time labels every 2 s on the ego path
        ax.annotate(f"{t[k]:.0f}s", (ego[k, 3], ego[k, 4]), fontsize=7, xytext=(3, 3), textcoords="offset points")
    fig.colorbar(sc, ax=ax, shrink=0.7, label="time [s]")
    ax.set_xlim(-45, 45)
    ax.set_ylim(-65, 45)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (east)")
    ax.set_ylabel("y [m] (north)")
    ax.set_title(
        f"{summary['case']}: {summary['outcome']}, min distance {summary['min_distance_m']:.2f} m, "
        f"monitor {summary['monitor']} ({summary['monitor_interventions']} interventions)\n"
        f"policy {summary['policy']}; behaviours: {', '.join(summary['behaviors']) or 'none'}",
        fontsize=9,
    )
    ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
