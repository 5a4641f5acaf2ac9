"""The dataset registry: one object per dataset that knows everything dataset-specific.

    ds = datasets.get(config.data.dataset)      # semantic_kitti, scribble_kitti, nuscenes, ...
    records = ds.scan_records(config.data, "val")
    scan = ds.load(records[0])                  # {points (N,4), ring, semantic, instance, raw}
    ds.write_prediction(out_dir, split_name, records[0], semantic, instance)

A `Dataset` holds the label set, the input normalisation statistics, the vertical field
of view of its sensor, whether its files hold each point's ring (beam) index and how
its range images place rows by default (`data.rows`), the RangePaste tail classes (paper
§3.2), its index and reader, and its benchmark submission writer. Code outside this
module never compares a dataset name with a string: it asks the registry.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time
from collections.abc import Callable

import numpy as np

from rangeformer_jax.data import labels as labels_lib
from rangeformer_jax.data import nuscenes as nu
from rangeformer_jax.data import projection, storage
from rangeformer_jax.data import semantic_kitti as sk
from rangeformer_jax.data.semantic_kitti import DataError

log = logging.getLogger("rangeformer_jax")


def split_spec(data, split):
    """(reader split spec, frame range) of `split`: "train" / "val" ("valid") read the
    config's train_split / val_split (and frames); anything else goes to the reader as is
    (e.g. "test", ["11"])."""
    if isinstance(split, str) and split == "train":
        return data.train_split, data.get("train_frames")
    if isinstance(split, str) and split in ("val", "valid"):
        return data.val_split, data.get("val_frames")
    return split, None


def split_name(data, split) -> str:
    """A file-name-safe name of a split: the reader's split name, or seqNN-MM for lists."""
    spec = split_spec(data, split)[0] if isinstance(split, str) else split
    if isinstance(spec, str):
        return spec
    return "seq" + "-".join(str(s) for s in spec)


@dataclasses.dataclass(frozen=True)
class Dataset:
    """Everything dataset-specific (module docstring)."""

    name: str
    label_set: labels_lib.LabelSet
    mean: np.ndarray  # [5] x, y, z, depth, intensity: input normalisation (paper Eq. 1 channels)
    std: np.ndarray
    fov: tuple[float, float]  # vertical field of view (up, down) in degrees
    tail_classes: tuple[int, ...]
    _index: Callable  # (data, spec, frames, train, require_labels) -> records
    _load: Callable  # record -> {points, semantic, instance, raw}
    _write: Callable  # (out_dir, split_name, record, semantic, instance, label_set) -> path
    _finish: Callable | None = None  # (out_dir, split_name, panoptic) after the last scan
    generated: bool = False  # an empty data.root means: generate the scenes (synthetic)
    # Beams of the sensor when the files hold each point's ring index (nuScenes: 32), else
    # None; rows by ring need an image of that many rows.
    beams: int | None = None
    # Rows placed by "elevation" (Eq. 1) or "ring" unless data.rows says otherwise; chosen
    # by measurement (BENCHMARKS.md, rows).
    rows: str = "elevation"

    def scan_records(self, data, split, require_labels: bool = False) -> list:
        """The split's scan index (reader records, sorted)."""
        if not data.root:
            hint = " (or let training generate the scenes)" if self.generated else ""
            raise DataError(
                f"data.root is empty for dataset {self.name!r}: set --config.data.root{hint}"
            )
        spec, frames = split_spec(data, split)
        if isinstance(spec, (list, tuple)):
            spec = list(spec)
        train = isinstance(split, str) and split == "train"
        return self._index(data, spec, frames, train, require_labels)

    def load(self, record) -> dict:
        """{points (N,4) x, y, z, intensity in [0, 1]; ring (N,) int32 beam index, or None
        where the files hold none; semantic (N,) train ids or None; instance (N,) or None;
        raw (N,) raw semantic ids or None}."""
        return {"ring": None, **self._load(record)}

    def read_points(self, record) -> tuple[np.ndarray, np.ndarray | None]:
        """((N, 4) points, (N,) ring or None) of a record, labels not read (prediction)."""
        scan = self.load(dataclasses.replace(record, **_no_labels(record)))
        return scan["points"], scan["ring"]

    def scan_name(self, record) -> str:
        return getattr(record, "token", None) or f"{record.sequence}_{record.frame}"

    def write_prediction(self, out_dir, split_name: str, record, semantic, instance=None):
        """One scan's benchmark prediction file (atomic: whole or absent)."""
        return self._write(out_dir, split_name, record, semantic, instance, self.label_set)

    def finish_submission(self, out_dir, split_name: str, panoptic: bool) -> None:
        """What a submission needs besides the per-scan files (nuScenes: submission.json)."""
        if self._finish is not None:
            self._finish(out_dir, split_name, panoptic)


def _no_labels(record) -> dict:
    names = ("label_path", "lidarseg_path", "panoptic_path")
    return {k: None for k in names if hasattr(record, k)}


def has_labels(record) -> bool:
    """Whether a scan record has a label file."""
    paths = ("label_path", "lidarseg_path", "panoptic_path")
    return any(getattr(record, name, None) is not None for name in paths)


# ----------------------------------------------------------------------------- readers


def _kitti_index(label_dir_train: str):
    def index(data, spec, frames, train, require_labels):
        # ScribbleKITTI's scribbles are training labels; every other split (validation on
        # sequence 08 above all) is scored against the full SemanticKITTI labels.
        label_dir = label_dir_train if train else "labels"
        frames = None if frames is None else (int(frames[0]), int(frames[1]))
        return sk.scan_index(data.root, spec, label_dir, frames, require_labels)

    return index


def _kitti_load(record) -> dict:
    return sk.load_record(record)


def _kitti_write(out_dir, split_name, record, semantic, instance, label_set):
    del split_name  # the sequence names the folder
    return sk.write_predictions(
        out_dir, record.sequence, record.frame, semantic, instance, label_set
    )


def _nuscenes_index(data, spec, frames, train, require_labels):
    del frames, train
    return nu.scan_index(data.root, data.version, spec, require_labels=require_labels)


def _nuscenes_write(out_dir, split_name, record, semantic, instance, label_set):
    del label_set
    return nu.write_prediction(out_dir, split_name, record.token, semantic, instance)


def _nuscenes_finish(out_dir, split_name, panoptic):
    nu.write_submission_json(out_dir, split_name)
    if panoptic:
        nu.write_submission_json(
            storage.join(out_dir, nu.PANOPTIC_SUBMISSION), split_name, "segmentation"
        )


_KITTI = dict(
    label_set=labels_lib.SEMANTIC_KITTI, mean=projection.KITTI_MEAN, std=projection.KITTI_STD,
    fov=projection.KITTI_FOV, tail_classes=labels_lib.KITTI_TAIL_CLASSES, _load=_kitti_load,
    _write=_kitti_write,
)  # fmt: skip

DATASETS: dict[str, Dataset] = {
    "semantic_kitti": Dataset(name="semantic_kitti", _index=_kitti_index("labels"), **_KITTI),
    "scribble_kitti": Dataset(name="scribble_kitti", _index=_kitti_index("scribbles"), **_KITTI),
    # Synthetic scenes are written in the SemanticKITTI layout (data/synthetic).
    "synthetic": Dataset(name="synthetic", _index=_kitti_index("labels"), generated=True, **_KITTI),
    "nuscenes": Dataset(
        name="nuscenes",
        label_set=labels_lib.NUSCENES,
        mean=projection.NUSCENES_MEAN,
        std=projection.NUSCENES_STD,
        fov=projection.NUSCENES_FOV,
        tail_classes=labels_lib.NUSCENES_TAIL_CLASSES,
        _index=_nuscenes_index,
        _load=nu.load_record,
        _write=_nuscenes_write,
        _finish=_nuscenes_finish,
        beams=32,
        rows="ring",
    ),  # fmt: skip
}


# Input statistics other than a dataset's own, by `data.normalization` name, in our channel
# order (x, y, z, depth, intensity). "cenet": CENet's senet-512.yml sensor statistics
# (img_means / img_stds, there ordered range, x, y, z, remission), which the SemanticKITTI
# models released by CENet's authors (and FIDNet trained with its code) expect.
NORMALIZATIONS: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "cenet": (
        np.array([-0.1023471, 0.4952, -1.0545, 11.71279, 0.2877], np.float32),
        np.array([12.295865, 9.4287, 0.8643, 10.24, 0.1450], np.float32),
    ),
    # lidar-bonnetal's arch configs (darknet21 / 53, squeezeseg / V2; SalsaNext's released
    # arch_cfg.yaml has the same): the statistics RangeNet++, SqueezeSeg and SalsaNext
    # models expect.
    "rangenet": (
        np.array([10.88, 0.23, -1.04, 12.12, 0.21], np.float32),
        np.array([11.47, 6.91, 0.86, 12.32, 0.16], np.float32),
    ),
}


def normalization(data) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) [5] of the input channels: `data.normalization` is "dataset" (the
    registry's statistics of data.dataset) or a name of :data:`NORMALIZATIONS`."""
    name = str(data.get("normalization") or "dataset")
    if name == "dataset":
        ds = get(data.dataset)
        return ds.mean, ds.std
    if name not in NORMALIZATIONS:
        raise ValueError(
            f"config.data.normalization={name!r}: 'dataset' or one of {sorted(NORMALIZATIONS)}"
        )
    return NORMALIZATIONS[name]


def rows(data) -> str:
    """How the range images of a `data` group place rows: "elevation" or "ring"
    (`projection.ROWS`). `data.rows` is "dataset" (the registry's choice for data.dataset)
    or one of those. ValueError for another value, for "ring" on a dataset whose files hold
    no ring index, and for an image height other than its beam count."""
    name = str(data.get("rows") or "dataset")
    ds = get(data.dataset)
    if name == "dataset":
        name = ds.rows
    if name not in projection.ROWS:
        raise ValueError(f"config.data.rows={name!r}: 'dataset' or one of {list(projection.ROWS)}")
    if name == "ring":
        if ds.beams is None:
            raise ValueError(
                f"config.data.rows='ring': the files of dataset {ds.name!r} hold no ring "
                "(beam) index per point; use data.rows='elevation'"
            )
        if int(data.height) != ds.beams:
            raise ValueError(
                f"config.data.rows='ring' gives each of {ds.name}'s {ds.beams} beams one row: "
                f"data.height must be {ds.beams}, got {data.height} (or data.rows='elevation')"
            )
    return name


def require_ring(ring, source) -> np.ndarray:
    """`ring` (a scan's (N,) beam indices), or a DataError naming `source` when it is None:
    rows by ring need one per point."""
    if ring is None:
        raise DataError(
            f"{source}: no ring (beam) index per point, and data.rows='ring' places the rows "
            "by it (nuScenes .pcd.bin files hold one; Predictor.predict takes ring=...); or "
            "set data.rows='elevation'"
        )
    return ring


def get(name: str) -> Dataset:
    """The registered dataset called `name`."""
    try:
        return DATASETS[name]
    except KeyError:
        raise ValueError(f"config.data.dataset={name!r}: choose from {sorted(DATASETS)}") from None


# ----------------------------------------------------------------------------- roots


def prepare_root(data, workdir: pathlib.Path, process_index: int = 0, timeout_s: float = 3600):
    """The data group with its root resolved: a generated dataset with an empty root gets
    WORKDIR/synthetic, written by process 0 (the others wait for its completion marker).
    Raises DataError, with a hint, when the root does not exist."""
    import ml_collections

    data = ml_collections.ConfigDict(data.to_dict(), type_safe=False)
    ds = get(data.dataset)
    if ds.generated and not data.root:
        root = storage.join(workdir, "synthetic")
        marker = root / "COMPLETE"
        if process_index == 0 and not marker.exists():
            _generate(data, root)
            marker.write_text("ok\n")
        deadline = time.monotonic() + timeout_s
        while not marker.exists():
            if time.monotonic() > deadline:
                raise DataError(f"{marker}: process 0 did not finish the synthetic dataset")
            time.sleep(1.0)
        data.root = str(root)
    root = storage.path(data.root)
    if not root.exists():
        storage.check_bucket(root)  # a missing bucket says so
        raise DataError(
            f"dataset root {root.absolute()} does not exist (config.data.root={data.root!r}). "
            "Point it at your dataset with --config.data.root=/path/to/dataset, or run the "
            "self-contained demo: python launch.py --config=configs/demo.py --workdir=/tmp/demo"
        )
    return data


def _generate(data, root: pathlib.Path) -> None:
    from rangeformer_jax.data import synthetic

    train_seqs = sk.sequence_list(data.train_split)
    seqs = train_seqs + [s for s in sk.sequence_list(data.val_split) if s not in train_seqs]
    counts = list(data.synthetic_scans)[: len(seqs)]
    log.info("generating synthetic scenes into %s", root)
    synthetic.write_dataset(root, sequences=seqs, scans_per_sequence=counts, seed=int(data.seed))
