"""PNG figures for ``describe --plot`` (matplotlib, the ``plot`` extra)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from motiond.errors import ConfigError
from motiond.trainer.describe import Description


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")  # files only; never needs a display
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError(
            "--plot needs matplotlib: install it with  pip install 'motiond[plot]'"
        ) from None
    return plt


def plot_description(desc: Description, out_dir: str | Path) -> list[Path]:
    """Write ``latent_curves.png`` and ``distances.png`` into ``out_dir``; return their paths."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = len(desc.motions)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig = plt.figure(figsize=(3.6 * cols, 3.4 * rows))
    for k, m in enumerate(desc.motions):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        x = m.latent
        ax.plot(x[:, 0], x[:, 1], x[:, 2], lw=1.0)
        ax.scatter(x[:1, 0], x[:1, 1], x[:1, 2], s=12, c="green")  # start
        ax.scatter(x[-1:, 0], x[-1:, 1], x[-1:, 2], s=12, c="red")  # end
        title = m.name if m.label is None else f"{m.name} ({m.label})"
        ax.set_title(title, fontsize=9)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"Latent curves ({desc.latent_method}, {desc.rate:g} Hz)")
    fig.tight_layout()
    curves = out / "latent_curves.png"
    fig.savefig(curves, dpi=110)
    plt.close(fig)

    names = [m.name for m in desc.motions]
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * n, 0.8 + 0.55 * n))
    image = ax.imshow(desc.distances, cmap="viridis")
    ax.set_xticks(range(n), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(n), names, fontsize=8)
    for i in range(n):
        for j in range(n):
            ax.text(
                j, i, f"{desc.distances[i, j]:.2f}", ha="center", va="center", fontsize=6, color="w"
            )
    fig.colorbar(image, ax=ax, shrink=0.8)
    ax.set_title("Normalised invariant distances")
    fig.tight_layout()
    heatmap = out / "distances.png"
    fig.savefig(heatmap, dpi=110)
    plt.close(fig)
    return [curves, heatmap]
