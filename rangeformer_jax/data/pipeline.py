"""Training and evaluation input pipeline on grain (paper §3.2 RangeAug, §3.3 STR, appendix).

Training record (one scan A):
  read A and a random scan B of the same split -> CommonAug both -> rasterize both (full W,
  or with STR one random azimuth view z of W/Z columns, the same z for A and B; rows by
  elevation or by each point's ring, `data.rows`) -> RangeAug (Mix, Paste, Union, Shift)
  -> normalise -> (panoptic targets).
Evaluation record (`eval_record` -> `EvalRecord`, one scan): all Z STR views of each of
  the `num_sub` RangePost sub-clouds, stacked along a leading view axis V = num_sub * Z
  (view index s * Z + z for sub-cloud s and azimuth view z), plus per-point lookups padded
  to N_max so the jitted forward never retraces. `points_from_views` puts predictions
  back on points. Scans, labels and normalisation come from the dataset registry
  (`data/datasets.py`).

Every record is a pure function of (seed, epoch, scan index): its generator is
`record_rng(seed, epoch, index)`, so batches do not depend on the number of workers, and
the grain iterator state (`get_state` / `set_state`) resumes the exact batch stream.

Training batch keys and `EvalRecord` fields (training: leading B = per-process batch;
evaluation: one scan, no batch axis; W' = width / str_views):

  key           shape            dtype    meaning
  ------------  ---------------  -------  ----------------------------------------------
  training
  range_image   [B,H,W',6]       float32  x,y,z,depth,intensity normalised with the dataset
                                          mean/std, existence 0/1; empty pixels 0
  label         [B,H,W']         int32    train ids, 0 = ignore (also every empty pixel)
  instance      [B,H,W']         int32    panoptic only: instance id, 0 = none
  heatmap       [B,H,W']         float32  panoptic only: centre heatmap (data.targets)
  offset        [B,H,W',2]       float32  panoptic only: XY offset to the instance centre (m)
  thing_mask    [B,H,W']         bool     panoptic only: label is a thing class
  evaluation / prediction (V = num_sub * str_views)
  range_image   [V,H,W',6]       float32  as above, one image per (sub-cloud, view)
  label         [V,H,W']         int32    label images (0 empty / ignore / unlabelled scan)
  range         [V,H,W']         float32  raw depth image in metres (0 empty), for kNN
  proj_idx      [V,H,W']         int32    index into the scan's points of each pixel's
                                          winner, -1 empty
  point_view    [N_max]          int32    view of each point, -1 for padding and for
                                          points that cannot be placed (non-finite/origin)
  point_v       [N_max]          int32    row of each point in its view, -1 as above
  point_u       [N_max]          int32    column of each point in its view, -1 as above
  point_range   [N_max]          float32  depth of each point (0 for padding / unplaced)
  point_label   [N_max]          int32    ground-truth train id (0 ignore / padding)
  point_mask    [N_max]          bool     True for the scan's real points (i < num_points)
  num_points    []               int32    number of points of the scan
  scan_index    []               int32    index of the scan in the split's scan list
  instance      [V,H,W']         int32    panoptic only
  point_instance [N_max]         int32    panoptic only
  points        [N_max,4]        float32  panoptic only: the raw points (instance grouping)
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import grain
import numpy as np

from rangeformer_jax.data import (
    allocator,
    augment,
    corruptions,
    datasets,
    projection,
    storage,
    targets,
)
from rangeformer_jax.data.semantic_kitti import DataError


@functools.lru_cache(maxsize=8)
def _norm_tiles(mean: bytes, std: bytes, num_pixels: int) -> tuple[np.ndarray, np.ndarray]:
    m, sd = np.frombuffer(mean, np.float32), np.frombuffer(std, np.float32)
    scale = np.concatenate([1.0 / sd, [1.0]]).astype(np.float32)
    bias = np.concatenate([-m / sd, [0.0]]).astype(np.float32)
    return np.tile(scale, num_pixels), np.tile(bias, num_pixels)


def normalize(image: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """(c - mean) / std on channels 0-4, existence kept, empty pixels 0, computed as flat
    contiguous multiply-adds (a broadcast over the small 6-channel axis is slower)."""
    image = np.asarray(image, np.float32)
    scale, bias = _norm_tiles(
        np.asarray(mean, np.float32).tobytes(), np.asarray(std, np.float32).tobytes(),
        image.size // projection.NUM_CHANNELS,
    )  # fmt: skip
    out = image.reshape(-1) * scale
    out += bias
    out = out.reshape(image.shape)
    # Existence is exactly 0 or 1: multiplying by it zeroes the empty pixels (faster than
    # a boolean scatter) and leaves the existence channel itself unchanged.
    out *= image[..., 5:6]
    return out


def record_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator of scan `index` in `epoch`: independent of workers and of order."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), int(index)]))


# ----------------------------------------------------------------------------- training


@dataclasses.dataclass(frozen=True)
class _TrainOptions:
    dataset: str
    height: int
    width: int
    fov_up: float
    fov_down: float
    rows: str
    str_views: int
    augment: bool
    common_aug_probs: tuple
    range_aug_probs: tuple
    k_mix: tuple
    k_union: float
    paste_classes: tuple
    checkerboard: float
    panoptic: bool
    heatmap_sigma_m: float
    seed: int
    thing_ids: tuple
    corruptions: tuple = ()
    corruption_severities: tuple = ()
    corruption_prob: float = 0.0

    @classmethod
    def from_config(cls, data, seed: int) -> _TrainOptions:
        ds = datasets.get(data.dataset)
        z = int(data.str_views)
        if z < 1 or data.width % z:
            raise ValueError(
                f"data.str_views: {z} must be >= 1 and divide data.width ({data.width})"
            )
        return cls(
            dataset=data.dataset,
            height=int(data.height),
            width=int(data.width),
            fov_up=float(data.fov_up),
            fov_down=float(data.fov_down),
            rows=datasets.rows(data),
            str_views=z,
            augment=bool(data.augment),
            common_aug_probs=augment._check_probs(
                data.common_aug_probs, 5, "data.common_aug_probs"
            ),
            range_aug_probs=augment._check_probs(data.range_aug_probs, 4, "data.range_aug_probs"),
            k_mix=tuple(int(k) for k in data.k_mix),
            k_union=float(data.k_union),
            paste_classes=tuple(
                int(c)
                for c in (data.paste_classes if data.paste_classes is not None else ds.tail_classes)
            ),
            checkerboard=float(data.checkerboard),
            panoptic=bool(data.panoptic),
            heatmap_sigma_m=float(data.heatmap_sigma_m),
            seed=int(seed),
            thing_ids=tuple(ds.label_set.thing_ids),
            **_corruption_options(data),
        )


def _corruption_options(data) -> dict:
    """data.corruptions / corruption_severities / corruption_prob, checked."""
    names = tuple(str(c) for c in (data.get("corruptions") or ()))
    if not names:
        return {}
    sev = tuple(str(s) for s in data.get("corruption_severities", corruptions.SEVERITIES))
    prob = float(data.get("corruption_prob", 0.5))
    bad = [c for c in names if c not in corruptions.AUGMENTATIONS]
    if bad:
        raise ValueError(
            f"data.corruptions: {bad} not available (one of {', '.join(corruptions.AUGMENTATIONS)})"
        )
    if not sev or any(s not in corruptions.SEVERITIES for s in sev):
        raise ValueError(
            f"data.corruption_severities: {sev}, expected some of light, moderate, heavy"
        )
    if not 0.0 <= prob <= 1.0:
        raise ValueError(f"data.corruption_prob: {prob} not in [0, 1]")
    if bool(data.panoptic):
        raise ValueError(
            "data.corruptions: not with data.panoptic (corruptions do not follow instances)"
        )
    corruptions.sensor_of(data.dataset)  # a dataset with corruption parameters
    return {"corruptions": names, "corruption_severities": sev, "corruption_prob": prob}


def corrupt_record(opts: _TrainOptions, rec: dict, epoch: int, index: int, role: int) -> dict:
    """A training scan (`Dataset.load`'s dict) under a Robo3D corruption drawn with
    probability `opts.corruption_prob` (module docstring of data/corruptions.py), or as it
    is. Its generator is its own, keyed by (seed, epoch, scan index, role: 0 = A, 1 = B)."""
    if not opts.corruptions:
        return rec
    rng = np.random.default_rng(np.random.SeedSequence([opts.seed, epoch, index, 0xC0, role]))
    if rng.random() >= opts.corruption_prob:
        return rec
    name = opts.corruptions[int(rng.integers(len(opts.corruptions)))]
    severity = opts.corruption_severities[int(rng.integers(len(opts.corruption_severities)))]
    sensor = corruptions.sensor_of(opts.dataset)
    pts = corruptions.to_file_points(rec["points"], rec.get("ring"), sensor)
    pts, sem = corruptions.corrupt(pts, rec["semantic"], name, severity, rng, sensor)
    points, ring = corruptions.from_file_points(pts, sensor)
    return {**rec, "points": points, "ring": ring, "semantic": sem.astype(np.int32),
            "instance": None, "raw": None}  # fmt: skip


def _rasterize_pair(opts: _TrainOptions, rec: dict, rng, view: int, source: str) -> dict:
    """CommonAug + rasterize one scan (file `source`) into a pair record (image, label[,
    instance]). With rows by ring, the ring of the points CommonAug keeps places them: its
    rotation, flips, scaling and jitter move a point, never its beam."""
    pts, sem, inst = rec["points"], rec["semantic"], rec["instance"]
    ring = datasets.require_ring(rec.get("ring"), source) if opts.rows == "ring" else None
    if opts.augment:
        pts, sem, inst, keep = augment.common_aug(pts, sem, inst, rng, opts.common_aug_probs)
        ring = None if ring is None else np.take(ring, keep)
    args = (opts.height, opts.width)
    if opts.str_views > 1:
        projs, _ = projection.rasterize_views(
            pts, *args, opts.str_views, opts.fov_up, opts.fov_down, labels=sem, views=[view],
            ring=ring,
        )  # fmt: skip
        proj = projs[0]
    else:
        proj = projection.rasterize(pts, *args, opts.fov_up, opts.fov_down, labels=sem, ring=ring)
    out = {"image": proj.image, "label": proj.label}
    if opts.panoptic:
        if inst is None:
            raise DataError(
                f"{source}: panoptic training needs instance labels; this scan has none "
                "(nuScenes: panoptic/ labels; SemanticKITTI: the .label's upper 16 bits)"
            )
        out["instance"] = projection.gather_image(np.asarray(inst, np.int32), proj.proj_idx, 0)
    return out


@functools.lru_cache(maxsize=4)
def _epoch_permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    # Our own per-epoch shuffle: grain's index_shuffle costs more than the record itself
    # at small sizes (benchmarks/pipeline.py).
    seq = np.random.SeedSequence([int(seed), int(epoch), 0x5EED])
    return np.random.default_rng(seq).permutation(n)


class TrainTransform:
    """Global stream position k -> one training example (numpy dict); the scan and epoch
    come from `scan_at(k)`, the grain element (the repeated range index) is ignored."""

    def __init__(self, data, records: Sequence, seed: int):
        self.opts = _TrainOptions.from_config(data, seed)
        self.records = list(records)
        self.shuffle = bool(data.shuffle)
        self.dataset = datasets.get(data.dataset)
        self.norm = datasets.normalization(data)

    def _read(self, index: int) -> dict:
        rec = self.dataset.load(self.records[index])
        if rec["semantic"] is None:
            raise DataError(f"training scan {self.records[index].scan_path} has no labels")
        return rec

    def example(self, index: int, epoch: int) -> dict:
        """The training example of scan `index` in `epoch` (pure function of both and seed)."""
        o = self.opts
        rng = record_rng(o.seed, epoch, index)
        view = int(rng.integers(o.str_views))
        ops = augment.sample_range_aug_ops(rng, o.range_aug_probs)
        b_index = int(rng.integers(len(self.records)))
        path = lambda i: str(getattr(self.records[i], "scan_path", i))
        rec_a = corrupt_record(o, self._read(index), epoch, index, 0)
        pair = _rasterize_pair(o, rec_a, rng, view, path(index))
        if o.augment:
            pair_b = None
            if augment.needs_b(ops):
                rec_b = corrupt_record(o, self._read(b_index), epoch, index, 1)
                pair_b = _rasterize_pair(o, rec_b, rng, view, path(b_index))
            pair = augment.range_aug(
                pair, pair_b, rng, ops, k_mix=o.k_mix, k_union=o.k_union,
                paste_classes=o.paste_classes, checkerboard=o.checkerboard,
            )  # fmt: skip
        out = {
            "range_image": normalize(pair["image"], *self.norm),
            "label": pair["label"].astype(np.int32, copy=False),
        }
        if o.panoptic:
            inst = pair["instance"].astype(np.int32, copy=False)
            heat, off, thing = targets.panoptic_targets(
                pair["image"][..., :3], out["label"], inst, o.thing_ids, o.heatmap_sigma_m
            )
            out.update(instance=inst, heatmap=heat, offset=off, thing_mask=thing)
        return out

    def scan_at(self, k: int) -> tuple[int, int]:
        """(scan index, epoch) at global stream position k: epoch k // n visits the scans
        in its own seeded permutation (identity without shuffling)."""
        n = len(self.records)
        epoch = int(k) // n
        if not self.shuffle:
            return int(k) % n, epoch
        return int(_epoch_permutation(self.opts.seed, epoch, n)[int(k) % n]), epoch

    def __call__(self, k: int, _element=None) -> dict:
        allocator.tune_allocator()  # once per process, grain workers included
        index, epoch = self.scan_at(k)
        return self.example(index, epoch)


class TrainLoader:
    """Infinite iterator of training batches with saveable state.

    `get_state()` returns a JSON-able dict; `set_state(state)` on a loader built from the
    same config resumes exactly after the batch the state was taken at.
    """

    def __init__(self, dataset: grain.IterDataset, num_scans: int, steps_per_epoch: int):
        self._dataset = dataset
        self._it = iter(dataset)
        self.num_scans = num_scans
        self.steps_per_epoch = steps_per_epoch
        self.skipped_scans: list[str] = []

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return next(self._it)

    def get_state(self) -> dict:
        return self._it.get_state()

    def set_state(self, state: dict) -> None:
        self._it.set_state(state)

    def close(self) -> None:
        close = getattr(self._it, "close", None)
        if close is not None:
            close()


class _ProcessBlock:
    """A process's element i -> the example at global position (i // b) * b * P + p * b
    + i % b: block p of every global step (b = the per-process batch)."""

    def __init__(self, transform: TrainTransform, per_process: int, index: int, count: int):
        self.transform, self.b, self.index, self.count = transform, per_process, index, count

    def position(self, i: int) -> int:
        return (i // self.b) * self.b * self.count + self.index * self.b + i % self.b

    def __call__(self, i: int, _element=None) -> dict:
        return self.transform(self.position(i))


def _process() -> tuple[int, int]:
    import jax

    return jax.process_index(), jax.process_count()


# Reading threads per process for data in a bucket (data.read_threads = -1).
REMOTE_READ_THREADS = 4


def _to_iter(ds: grain.MapDataset, data, num_workers: int | None) -> grain.IterDataset:
    from absl import flags

    # grain reads absl flags; outside an absl main (tests, notebooks) they are unparsed.
    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
    threads = int(data.get("read_threads", -1))
    if threads < 0:  # config.py: 1 locally, REMOTE_READ_THREADS for a bucket
        threads = REMOTE_READ_THREADS if storage.is_url(str(data.get("root", ""))) else 1
    prefetch = max(1, int(data.prefetch))
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=threads, prefetch_buffer_size=prefetch if threads else 0)
    )
    workers = int(data.num_workers if num_workers is None else num_workers)
    if workers < 0:
        raise ValueError(f"data.num_workers: must be >= 0, got {workers}")
    if workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=prefetch)
        )
    return it


def train_records(data) -> tuple[list, list[str]]:
    """(the training split's records, the bad files left out): `scan_check.checked` with
    data.on_bad_scan, before the first step."""
    from rangeformer_jax.data import scan_check

    records = datasets.get(data.dataset).scan_records(data, "train", require_labels=True)
    return scan_check.checked(records, data.get("on_bad_scan", "stop"))


def make_train_dataset(
    data, batch_size: int, seed: int | None = None, process: tuple[int, int] | None = None,
    records: list | None = None,
) -> tuple[grain.MapDataset, int, int]:  # fmt: skip
    """The training stream as a random-access grain.MapDataset of batches.

    The global stream position k (an infinite repeat of seeded per-epoch shuffles) maps to
    scan `perm_epoch[k % n]` with epoch k // n. Global step s is positions [s*B, (s+1)*B);
    process p of P takes its p-th block of B/P, so the P processes' batches, concatenated
    in process order as the mesh does, are one process's batch in the same order (each
    example's augmentation and dropout rows alike), and the batched dataset's index is the
    global step in every process count (the iterator state a checkpoint holds).

    Args:
      batch_size: global batch size (all processes); must divide by the process count.
      seed: defaults to data.seed.
      process: (index, count), default (jax.process_index(), jax.process_count()).
      records: the scans (default `train_records(data)`'s).
    Returns:
      (dataset of per-process batches, number of scans, steps per epoch).
    """
    seed = int(data.seed if seed is None else seed)
    p_index, p_count = _process() if process is None else process
    if batch_size < 1 or batch_size % p_count:
        raise ValueError(
            f"batch_size {batch_size} must be a positive multiple of the process count {p_count}"
        )
    records = train_records(data)[0] if records is None else records
    n = len(records)
    # Position k of the infinite stream -> (scan, epoch) inside TrainTransform.scan_at.
    local = batch_size // p_count
    transform = _ProcessBlock(TrainTransform(data, records, seed), local, p_index, p_count)
    ds = grain.MapDataset.range(n).repeat(None).map_with_index(transform)
    ds = ds.batch(local, drop_remainder=True)
    return ds, n, max(1, n // batch_size)


def make_train_loader(
    data,
    batch_size: int,
    seed: int | None = None,
    num_workers: int | None = None,
    process: tuple[int, int] | None = None,
) -> TrainLoader:
    """Infinite training loader over `data.train_split` (see `make_train_dataset`).

    Yields dicts with the training keys of the module table, leading axis
    batch_size // process_count. `num_workers` overrides data.num_workers.
    """
    records, skipped = train_records(data)
    ds, n, steps = make_train_dataset(data, batch_size, seed, process, records)
    loader = TrainLoader(_to_iter(ds, data, num_workers), n, steps)
    loader.skipped_scans = skipped  # data.on_bad_scan=skip: the files left out
    return loader


# ----------------------------------------------------------------------------- evaluation


@dataclasses.dataclass
class EvalRecord:
    """One scan rasterized for evaluation / prediction: V = num_sub * str_views stacked
    views (view index s * Z + z for sub-cloud s and azimuth view z) and the per-point
    lookups that put predictions back on the points (shapes in the module table)."""

    range_image: np.ndarray  # [V,H,W',6] float32, normalised
    label: np.ndarray  # [V,H,W'] int32 train ids (0: empty / ignore / unlabelled)
    range: np.ndarray  # [V,H,W'] float32 depth in metres (0 empty), for kNN / NLA
    proj_idx: np.ndarray  # [V,H,W'] int32 index of each pixel's winning point, -1 empty
    point_view: np.ndarray  # [N_max] int32 view of each point, -1 padding / unplaced
    point_v: np.ndarray  # [N_max] int32 row in its view, -1 as above
    point_u: np.ndarray  # [N_max] int32 column in its view, -1 as above
    point_range: np.ndarray  # [N_max] float32 depth (0 padding / unplaced)
    point_label: np.ndarray  # [N_max] int32 ground-truth train id (0 ignore / padding)
    point_mask: np.ndarray  # [N_max] bool, True for the scan's points
    num_points: int
    scan_index: int = 0
    instance: np.ndarray | None = None  # [V,H,W'] int32 (panoptic records only)
    point_instance: np.ndarray | None = None  # [N_max] int32 (panoptic)
    points: np.ndarray | None = None  # [N_max,4] raw points (panoptic grouping)

    @property
    def num_views(self) -> int:
        return int(self.proj_idx.shape[0])


def eval_record(
    points: np.ndarray,
    semantic: np.ndarray | None,
    data,
    instance: np.ndarray | None = None,
    scan_index: int = 0,
    num_sub: int = 1,
    str_views: int | None = None,
    panoptic: bool = False,
    ring: np.ndarray | None = None,
) -> EvalRecord:
    """One scan's stacked evaluation record, V = num_sub * str_views (default
    data.str_views) views; `panoptic` adds the instance images and the raw points.
    `ring` (N,): each point's beam index, which places the rows when data.rows is "ring"
    (required then, ignored otherwise); every sub-cloud takes its points' rings.

    Also the building block for test-time augmentation: transform `points`, call again
    with the same ring. Points that cannot be placed (non-finite, origin) get
    point_view = -1.
    """
    norm = datasets.normalization(data)
    allocator.tune_allocator()
    points = np.asarray(points)
    n = points.shape[0]
    n_max = int(data.n_max)
    if n > n_max:
        raise ValueError(f"scan {scan_index} has {n} points, more than data.n_max = {n_max}")
    if semantic is not None and len(semantic) != n:
        raise ValueError(f"semantic has {len(semantic)} labels for {n} points")
    if datasets.rows(data) != "ring":
        ring = None
    elif ring is None:
        raise ValueError("data.rows='ring': eval_record needs each point's ring (ring=...)")
    elif len(ring) != n:
        raise ValueError(f"ring has {len(ring)} entries for {n} points")
    z_views = int(data.str_views if str_views is None else str_views)
    h, w = int(data.height), int(data.width)
    if z_views < 1 or w % z_views:
        raise ValueError(f"str_views: {z_views} must be >= 1 and divide data.width ({w})")
    wz, n_views = w // z_views, int(num_sub) * z_views
    sem = np.zeros(n, np.int32) if semantic is None else np.asarray(semantic, np.int32)
    rec = EvalRecord(
        range_image=np.zeros((n_views, h, wz, projection.NUM_CHANNELS), np.float32),
        label=np.zeros((n_views, h, wz), np.int32),
        range=np.zeros((n_views, h, wz), np.float32),
        proj_idx=np.full((n_views, h, wz), -1, np.int32),
        point_view=np.full(n_max, -1, np.int32),
        point_v=np.full(n_max, -1, np.int32),
        point_u=np.full(n_max, -1, np.int32),
        point_range=np.zeros(n_max, np.float32),
        point_label=np.zeros(n_max, np.int32),
        point_mask=np.zeros(n_max, bool),
        num_points=n,
        scan_index=int(scan_index),
    )
    rec.point_label[:n] = sem
    rec.point_mask[:n] = True
    inst_all = None
    if panoptic:
        inst_all = np.zeros(n, np.int32) if instance is None else np.asarray(instance, np.int32)
        rec.instance = np.zeros((n_views, h, wz), np.int32)
        rec.point_instance = np.zeros(n_max, np.int32)
        rec.point_instance[:n] = inst_all
        # Panoptic grouping works on the raw point coordinates.
        rec.points = np.zeros((n_max, 4), np.float32)
        rec.points[:n] = points[:, :4]
    for s, idx in enumerate(projection.subcloud_indices(n, int(num_sub))):
        sub = points if num_sub == 1 else np.take(points, idx, axis=0)
        sub_ring = None if ring is None else np.take(ring, idx)
        projs, _ = projection.rasterize_views(
            sub, h, w, z_views, data.fov_up, data.fov_down, labels=np.take(sem, idx),
            ring=sub_ring,
        )  # fmt: skip
        for z, proj in enumerate(projs):
            _fill_view(rec, s * z_views + z, proj, idx, norm, inst_all)
    placed = np.flatnonzero(rec.point_view[:n] >= 0)
    xyz = np.take(points[:, :3], placed, axis=0).astype(np.float32)
    rec.point_range[placed] = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
    return rec


def _fill_view(rec: EvalRecord, k: int, proj, idx: np.ndarray, norm, inst_all) -> None:
    """View k of the record from one projection of the sub-cloud whose points are idx;
    `norm` the input's (mean, std)."""
    rec.range_image[k] = normalize(proj.image, *norm)
    rec.label[k] = proj.label
    rec.range[k] = proj.image[..., 3]
    occupied = proj.proj_idx >= 0
    rec.proj_idx[k][occupied] = np.take(idx, proj.proj_idx[occupied])
    sel = np.flatnonzero(proj.in_view)
    pts_sel = np.take(idx, sel)
    rec.point_view[pts_sel] = k
    rec.point_v[pts_sel] = np.take(proj.v, sel)
    rec.point_u[pts_sel] = np.take(proj.u, sel)
    if inst_all is not None:
        rec.instance[k] = projection.gather_image(np.take(inst_all, idx), proj.proj_idx, 0)


def points_from_views(values: np.ndarray, record: EvalRecord, fill=0) -> np.ndarray:
    """Per-point values from per-view pixel values: point i gets values[view_i, v_i, u_i].

    Args:
      values: [V, H, W', ...] predictions (logits, probabilities or labels) of the record's
        stacked views.
      record: the scan's evaluation record.
    Returns:
      (num_points, ...) with `fill` for points that could not be placed.
    """
    values = np.asarray(values)
    n = int(record.num_points)
    view = record.point_view[:n]
    shape = record.proj_idx.shape
    if values.shape[:3] != shape:
        raise ValueError(f"points_from_views: values {values.shape} do not match the views {shape}")
    _, h, w = shape
    ok = np.flatnonzero(view >= 0)
    pix = (np.take(view, ok).astype(np.int64) * h + np.take(record.point_v, ok)) * w
    pix += np.take(record.point_u, ok)
    flat = values.reshape((-1,) + values.shape[3:])
    out = np.full((n,) + values.shape[3:], fill, dtype=values.dtype)
    out[ok] = np.take(flat, pix, axis=0)
    return out
