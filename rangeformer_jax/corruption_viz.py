"""One scan under every Robo3D corruption and severity (data/corruptions.py), as Robo3D's
figures show them: per corruption and severity its range image (labels' colours, rows =
elevation) above its bird's-eye view. Points that a corruption turns into noise (ignore:
fog and snow returns, crosstalk) are drawn grey, so they stay visible.

    python docs/make_corruptions.py                      # docs/corruptions.png
    launch.py --mode=robustness --visualize              # WORKDIR/eval/viz/corruptions.png
"""

from __future__ import annotations

import pathlib

import numpy as np

from rangeformer_jax import viz
from rangeformer_jax.data import corruptions, datasets, projection, storage
from rangeformer_jax.data import labels as labels_lib

NOISE_RGB = (150, 150, 150)


def _rgb(labels: np.ndarray, label_set, empty: np.ndarray | None = None) -> np.ndarray:
    rgb = viz.colorize(labels, label_set)
    rgb[labels == labels_lib.IGNORE_ID] = NOISE_RGB
    if empty is not None:
        rgb[empty] = 255
    return rgb


def _bev(points, labels, label_set, extent=40.0, cell=0.2) -> np.ndarray:
    n = int(round(2 * extent / cell))
    row = np.floor((extent - points[:, 0]) / cell)
    col = np.floor((extent - points[:, 1]) / cell)
    ok = np.isfinite(row) & np.isfinite(col) & (row >= 0) & (row < n) & (col >= 0) & (col < n)
    idx = np.flatnonzero(ok)
    order = np.argsort(points[idx, 2], kind="stable")  # the highest point wins its cell
    img = np.full((n * n, 3), 255, np.uint8)
    cells = row[idx].astype(np.int64) * n + col[idx].astype(np.int64)
    img[cells[order]] = _rgb(labels[idx][order], label_set)
    return img.reshape(n, n, 3)


def corrupted_copies(points, ring, semantic, dataset: str, seed: int = 0, scan: int = 0):
    """{(corruption, severity): (points (M, 4) intensity in [0, 1], labels (M,)) or the
    reason it is missing}, plus ("clean", "") -> the scan itself."""
    sensor = corruptions.sensor_of(dataset)
    file_pts = corruptions.to_file_points(points, ring, sensor)
    out = {("clean", ""): (np.asarray(points)[:, :4], np.asarray(semantic))}
    for c in corruptions.CORRUPTIONS:
        for s in corruptions.SEVERITIES:
            rng = corruptions.corruption_rng(seed, scan, c, s)
            try:
                pts, lab = corruptions.corrupt(file_pts, semantic, c, s, rng, sensor)
            except NotImplementedError as e:
                out[(c, s)] = str(e).split(":")[0] + ": not generated"
                continue
            out[(c, s)] = (corruptions.from_file_points(pts, sensor)[0], lab)
    return out


def corruption_figure(copies: dict, label_set, height=64, width=1024, fov=projection.KITTI_FOV,
                      title: str = ""):  # fmt: skip
    """The figure of `corrupted_copies`' result: a row per corruption (clean first), a
    column per severity; each cell a range image above a bird's-eye view (±40 m)."""
    from matplotlib.figure import Figure
    from matplotlib.gridspec import GridSpec

    names = ["clean", *corruptions.CORRUPTIONS]
    fig = Figure(figsize=(13.5, 4.0 * len(names) + 1.5), dpi=60)
    grid = GridSpec(
        2 * len(names), 3, figure=fig, height_ratios=[0.55, 3.2] * len(names), hspace=0.25,
        wspace=0.04, top=0.985, bottom=0.03, left=0.01, right=0.99,
    )  # fmt: skip
    present = set()
    for r, c in enumerate(names):
        for k, s in enumerate(("",) if c == "clean" else corruptions.SEVERITIES):
            item = copies[(c, s)]
            top = fig.add_subplot(grid[2 * r, k])
            bottom = fig.add_subplot(grid[2 * r + 1, k])
            for ax in (top, bottom):
                ax.set_axis_off()
            head = (f"clean: {title}" if title else c) if c == "clean" else f"{c} / {s}"
            if isinstance(item, str):
                top.set_title(f"{head}: {item}", fontsize=11, loc="left")
                continue
            pts, lab = item
            proj = projection.rasterize(pts, height, width, fov[0], fov[1], labels=lab)
            empty = proj.image[..., 5] == 0
            top.imshow(_rgb(proj.label, label_set, empty), interpolation="nearest", aspect="auto")
            top.set_title(f"{head}  ({pts.shape[0]} points)", fontsize=11, loc="left")
            bottom.imshow(_bev(pts, lab, label_set), interpolation="nearest")
            present.update(int(i) for i in np.unique(lab))
    ids = [i for i in sorted(present) if i != labels_lib.IGNORE_ID]
    viz.add_legend(fig, label_set, ids, ncol=7)
    return fig


def dataset_figure(data, split: str, out_dir: pathlib.Path, seed: int = 0) -> pathlib.Path:
    """OUT_DIR/corruptions.png of the split's first labelled scan."""
    ds = datasets.get(data.dataset)
    found = None
    for i, rec in enumerate(ds.scan_records(data, split)):
        scan = ds.load(rec)
        if scan["semantic"] is not None:
            found = (i, rec, scan)
            break
    if found is None:
        raise datasets.DataError(f"split {split!r} has no labelled scan to draw")
    i, rec, scan = found
    copies = corrupted_copies(scan["points"], scan["ring"], scan["semantic"], ds.name, seed, i)
    fig = corruption_figure(copies, ds.label_set, int(data.height), 1024,
                            (data.fov_up, data.fov_down), title=ds.scan_name(rec))  # fmt: skip
    return viz.save_png(fig, storage.join(out_dir, "corruptions.png"))
