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


def plot_confusion(report: Any, out_dir: str | Path) -> Path:
    """``evaluate --plot``: the confusion matrix of a :class:`~motiond.trainer.scores.Report`.

    Rows are true classes, columns predictions (the last one ``unknown``);
    cells show counts, shaded by the row's fraction (recall on the diagonal).
    """
    import numpy as np

    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    counts = np.asarray(report.confusion, dtype=float)
    rows = counts.sum(axis=1, keepdims=True)
    frac = np.divide(counts, rows, out=np.zeros_like(counts), where=rows > 0)
    labels = list(report.labels)
    fig, ax = plt.subplots(figsize=(1.0 + 0.7 * (len(labels) + 1), 1.0 + 0.6 * len(labels)))
    ax.imshow(frac, cmap="Blues", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(labels) + 1), [*labels, report.unknown], rotation=45, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(counts.shape[0]):
        for j in range(counts.shape[1]):
            if counts[i, j]:
                colour = "white" if frac[i, j] > 0.6 else "black"
                ax.text(j, i, f"{counts[i, j]:.0f}", ha="center", va="center", color=colour)
    ax.set_title(f"accuracy {report.accuracy:.3f}, macro-F1 {report.macro_f1:.3f}")
    fig.tight_layout()
    path = out / "confusion.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_bundle(model: Any, bundle_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """``inspect --plot``: per latent space, its training latent curve and the prototypes.

    One PNG per space (``space_<name>.png``): the GPDM's training latents
    (3-D, grey) and, for each class, the latent centroids of its prototype
    windows in that space (coloured points), when the descriptor has a
    centroid block; otherwise a scatter of the first two invariant columns.
    """
    import numpy as np

    from motiond.models.bundle import npz_to_arrays

    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    latents = npz_to_arrays((Path(bundle_dir) / "latents.npz").read_bytes())
    matcher = model.matcher
    spec = model.spec
    q = model.n_latent
    per_space = spec.width(1, q)
    protos = matcher.prototypes_ * matcher.scale_ + matcher.mean_
    cmap = plt.get_cmap("tab10")
    paths = []
    for i, space in enumerate(model.spaces):
        fig = plt.figure(figsize=(6, 5))
        ax = fig.add_subplot(projection="3d")
        x = latents.get(f"latent_{i}")
        if x is not None:
            ax.plot(x[:, 0], x[:, 1], x[:, 2], color="0.7", lw=0.6, label=f"{space} training")
        block = protos[:, i * per_space : (i + 1) * per_space]
        if "centroid" in spec.blocks:
            at = 4 if "invariants" in spec.blocks else 0  # blocks in BLOCKS order
            cen = block[:, at : at + q]
            for c, label in enumerate(matcher.classes_):
                pts = cen[matcher.proto_class_ == c]
                ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=4, color=cmap(c % 10), label=label)
        else:
            for c, label in enumerate(matcher.classes_):
                pts = block[matcher.proto_class_ == c]
                ax.scatter(pts[:, 0], pts[:, 1], np.zeros(len(pts)), s=4, color=cmap(c % 10))
                ax.plot([], [], "o", color=cmap(c % 10), label=label)
        ax.set_title(f"latent space {space}: training latents and prototype centroids")
        ax.legend(fontsize=6, loc="upper left")
        path = out / f"space_{space}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_timelines(ev: Any, out_dir: str | Path) -> Path:
    """``evaluate --continuous --plot``: ``timelines.png``, one strip per stream.

    Per stream (a :class:`~motiond.trainer.continuous.Timeline` of a
    :class:`~motiond.trainer.continuous.ContinuousEvaluation`), three rows
    of coloured segments against time, the annotation (``truth``), the
    published label and the raw window label (unannotated time and time
    before the first prediction left blank), and under them the latest
    window's confidence (its margin).
    """
    import numpy as np

    from motiond.trainer.segmental import NOTHING, segments

    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = ev.timelines
    names = sorted(
        {x for tl in lines for seq in (tl.truth, tl.published, tl.raw) for x in seq if x}
    )
    cmap = plt.get_cmap("tab10" if len(names) <= 10 else "tab20")
    colour = {c: cmap(i % cmap.N) for i, c in enumerate(names)}
    n = max(len(lines), 1)
    fig, axes = plt.subplots(
        2 * n, 1, figsize=(11, 1.9 * n + 0.6), squeeze=False, height_ratios=[1.3, 0.6] * n
    )
    for i, tl in enumerate(lines):
        ax, conf = axes[2 * i, 0], axes[2 * i + 1, 0]
        rows = (
            ("truth", [NOTHING if x is None else x for x in tl.truth]),
            ("published", tl.published),
            ("raw", tl.raw),
        )
        for r, (_, seq) in enumerate(rows):
            for s in segments(seq):
                if s.label != NOTHING:
                    ax.broken_barh(
                        [(s.start / tl.rate, (s.end - s.start) / tl.rate)],
                        (2 - r - 0.4, 0.8),
                        color=colour[s.label],
                    )
        ax.set_yticks([2, 1, 0], [name for name, _ in rows], fontsize=7)
        ax.set_xlim(0, len(tl.truth) / tl.rate)
        ax.set_title(Path(tl.file).name, fontsize=8, loc="left")
        ax.tick_params(labelsize=6)
        t = np.arange(len(tl.confidence)) / tl.rate
        conf.plot(t, tl.confidence, lw=0.7, color="0.3")
        conf.set_xlim(0, len(tl.truth) / tl.rate)
        conf.set_ylabel("margin", fontsize=6)
        conf.tick_params(labelsize=6)
    axes[-1, 0].set_xlabel("seconds")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colour[c]) for c in names]
    fig.legend(handles, names, loc="upper right", fontsize=7, ncol=min(len(names), 6))
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    path = out / "timelines.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
