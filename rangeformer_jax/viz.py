"""PNG pictures of predictions: range images and bird's-eye views (`--visualize`, the notebook).

Colours come from `LabelSet.color_lut()` (SemanticKITTI / nuScenes palettes). Figures use
matplotlib's Agg backend (no display needed) and draw images with `imshow` of
precomputed RGB arrays, so they stay fast at 64×2048 and 120k points.
"""

from __future__ import annotations

import io
import os
import pathlib

import matplotlib

matplotlib.use("Agg")  # before pyplot: headless, no GUI toolkit

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from rangeformer_jax.data import labels as labels_lib  # noqa: E402
from rangeformer_jax.data import storage  # noqa: E402


def colorize(labels: np.ndarray, label_set: labels_lib.LabelSet) -> np.ndarray:
    """[..., 3] uint8 RGB of integer class ids (ids outside the palette are black)."""
    lut = label_set.color_lut()
    ids = np.asarray(labels).astype(np.int64)
    ok = (ids >= 0) & (ids < lut.shape[0])
    return np.where(ok[..., None], lut[np.where(ok, ids, 0)], 0).astype(np.uint8)


def present_classes(label_set: labels_lib.LabelSet, *arrays) -> list[int]:
    """Sorted class ids (ignore excluded) that occur in any of `arrays`."""
    ids = set()
    for a in arrays:
        if a is not None:
            ids.update(int(i) for i in np.unique(np.asarray(a)))
    return [i for i in sorted(ids) if i != labels_lib.IGNORE_ID and 0 <= i < label_set.num_classes]


def add_legend(fig: Figure, label_set: labels_lib.LabelSet, ids, ncol: int = 8) -> float:
    """A colour legend of classes `ids` (their names, the dataset's palette) along the
    bottom of `fig`; returns the fraction of the figure's height it takes."""
    from matplotlib.patches import Patch

    ids = list(ids)
    if not ids:
        return 0.0
    lut = label_set.color_lut()
    handles = [
        Patch(facecolor=lut[i] / 255.0, edgecolor="black", linewidth=0.3,
              label=label_set.class_names[i])
        for i in ids
    ]  # fmt: skip
    # As many columns as fit the figure's width (class names differ in length): a legend
    # wider than the figure is cut off at both edges.
    renderer = _renderer(fig)
    for n in range(min(ncol, len(ids)), 0, -1):
        legend = fig.legend(handles=handles, loc="lower center", ncol=n, fontsize=8,
                            frameon=False)  # fmt: skip
        box = legend.get_window_extent(renderer)
        if box.width <= 0.98 * fig.bbox.width or n == 1:
            break
        legend.remove()
    return min(0.6, (box.height + 4.0) / fig.bbox.height)


def _renderer(fig: Figure):
    """The renderer that measures `fig`'s artists (an Agg canvas if it has none)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    return fig.canvas.get_renderer()


def _depth_rgb(depth: np.ndarray, max_depth: float = 80.0) -> np.ndarray:
    d = np.asarray(depth, np.float32)
    occupied = np.isfinite(d) & (d > 0)
    t = np.clip(np.where(occupied, d, 0) / max_depth, 0, 1) ** 0.5  # sqrt: detail nearby
    rgb = (plt.get_cmap("viridis")(1.0 - t)[..., :3] * 255).astype(np.uint8)
    rgb[~occupied] = 0
    return rgb


def range_image_figure(
    depth: np.ndarray,
    pred: np.ndarray,
    gt: np.ndarray | None,
    label_set: labels_lib.LabelSet,
    title: str | None = None,
) -> Figure:
    """Rows: input depth, prediction, and with `gt` the ground truth and the errors.

    depth [H, W] metres (<= 0 empty), pred / gt [H, W] int class ids. Error row: red
    where pred != gt on labelled pixels (gt != ignore), grey where correct, black where
    unlabelled or empty.
    """
    depth = np.asarray(depth)
    pred = np.asarray(pred)
    if depth.ndim != 2 or pred.shape != depth.shape:
        raise ValueError(
            f"range_image_figure: depth {depth.shape} and pred {pred.shape} must be the same [H, W]"
        )
    rows = [("input depth", _depth_rgb(depth)), ("prediction", colorize(pred, label_set))]
    if gt is not None:
        gt = np.asarray(gt)
        if gt.shape != depth.shape:
            raise ValueError(f"range_image_figure: gt {gt.shape} != depth {depth.shape}")
        labelled = gt != labels_lib.IGNORE_ID
        err = np.zeros(gt.shape + (3,), np.uint8)
        err[labelled & (pred == gt)] = (110, 110, 110)
        err[labelled & (pred != gt)] = (255, 40, 40)
        wrong = int((labelled & (pred != gt)).sum())
        acc = 1.0 - wrong / max(int(labelled.sum()), 1)
        rows += [("ground truth", colorize(gt, label_set)), (f"errors (acc {acc:.3f})", err)]
    h, w = depth.shape
    width_in = float(np.clip(w / 100.0, 6.0, 20.0))
    # A 64-row scan is 32 times wider than tall: rows are drawn at least 1.2 inches high
    # (pixels stretched vertically), so that classes stay readable at 64x2048.
    row_in = max(width_in * h / w, 1.2) + 0.35
    # about 1.15 inches per legend column at fontsize 8 (the longest class names)
    ncol = max(1, min(8, int(width_in / 1.15)))
    legend_in = 0.3 * -(-len(present_classes(label_set, pred, gt)) // ncol) + 0.2
    fig = Figure(figsize=(width_in, len(rows) * row_in + legend_in + 0.3), dpi=100)
    for i, (name, img) in enumerate(rows):
        ax = fig.add_subplot(len(rows), 1, i + 1)
        ax.imshow(img, interpolation="nearest", aspect="auto")
        ax.set_title(f"{name} ({h}x{w}; columns = azimuth, rows = elevation)" if i == 0 else name,
                     fontsize=9, loc="left")  # fmt: skip
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    bottom = add_legend(fig, label_set, present_classes(label_set, pred, gt), ncol=ncol)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return fig


def bev_figure(
    points: np.ndarray,
    labels: np.ndarray,
    label_set: labels_lib.LabelSet,
    extent: float = 50.0,
    resolution: float = 0.1,
    title: str | None = None,
) -> Figure:
    """Bird's-eye view of points (N, >=2) coloured by class (N,) over ±`extent` metres.

    Rasterized to `resolution`-metre cells (the highest point wins a cell), x forward =
    up, y left = left. Ignore-class and out-of-range points are not drawn.
    """
    pts = np.asarray(points)
    lab = np.asarray(labels).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] < 2 or pts.shape[0] != lab.shape[0]:
        raise ValueError(
            f"bev_figure: points {pts.shape} must be (N, >=2) with N = len(labels) = {lab.shape[0]}"
        )
    n_cells = int(round(2 * extent / resolution))
    x, y = pts[:, 0], pts[:, 1]
    z = pts[:, 2] if pts.shape[1] > 2 else np.zeros_like(x)
    with np.errstate(invalid="ignore"):
        row = np.floor((extent - x) / resolution)
        col = np.floor((extent - y) / resolution)
    ok = np.isfinite(row) & np.isfinite(col) & np.isfinite(z) & (lab != labels_lib.IGNORE_ID)
    ok &= (row >= 0) & (row < n_cells) & (col >= 0) & (col < n_cells)
    idx = np.flatnonzero(ok)
    cell = row[idx].astype(np.int64) * n_cells + col[idx].astype(np.int64)
    order = np.argsort(z[idx], kind="stable")  # later writes (higher points) win
    img = np.full((n_cells * n_cells, 3), 255, np.uint8)
    img[cell[order]] = colorize(lab[idx][order], label_set)
    present = present_classes(label_set, lab[idx])
    fig = Figure(figsize=(7, 7.4 + 0.3 * -(-len(present) // 5)), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(
        img.reshape(n_cells, n_cells, 3),
        interpolation="nearest",
        extent=(extent, -extent, -extent, extent),
    )
    ax.set_xlabel("y (m, left +)")
    ax.set_ylabel("x (m, forward +)")
    ax.set_title(title or "bird's-eye view", fontsize=10)
    bottom = add_legend(fig, label_set, present, ncol=5)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return fig


def save_png(fig: Figure, path: str | os.PathLike) -> pathlib.Path:
    """Write `fig` as a PNG (parent folders created; or a gs:// / s3:// URL) and release
    it; returns the path."""
    path = storage.path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"save_png: {path} does not end in .png")
    if storage.is_url(path):
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        path.write_bytes(buf.getvalue())
    else:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png")
    fig.clf()
    return path
