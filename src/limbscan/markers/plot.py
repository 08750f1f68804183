"""The top view of a marker map (``map.png``)."""

from __future__ import annotations

import numpy as np

from limbscan.markers.map import MarkerMap


def plot_map(m: MarkerMap) -> bytes:
    """Top view (PNG bytes) of the tags and camera centres in the marker frame."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    for i in sorted(m.tags):
        c = m.tag_corners(i)
        ax.fill(c[:, 0], c[:, 1], color="0.2", alpha=0.8)
        ax.plot(c[[0, 1], 0], c[[0, 1], 1], color="tab:red", lw=1.5)
        ctr = c.mean(axis=0)
        ax.annotate(str(i), ctr[:2], color="tab:orange", ha="center", va="center", fontsize=8)
    if m.cameras:
        C = np.stack([m.camera_centre(n) for n in sorted(m.cameras)])
        sc = ax.scatter(C[:, 0], C[:, 1], c=C[:, 2], s=12, cmap="viridis")
        fig.colorbar(sc, ax=ax, shrink=0.7, label="camera height z (mm)")
    ax.plot([0], [0], "k+")
    ax.annotate("", (25, 0), (0, 0), arrowprops={"arrowstyle": "->", "color": "tab:red"})
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"marker map: {len(m.tags)} tags, {len(m.cameras)} cameras (top view)")
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
