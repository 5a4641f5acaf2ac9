"""Bad training files found before the first step, from their sizes alone.

A truncated scan otherwise stops a run when the loader reaches it, which at
SemanticKITTI's 19k training scans in a bucket can be hours in (and again after each
resume). Here every training scan's size is checked against its point format (a positive
multiple of 16 bytes for KITTI's 4 floats, 20 for nuScenes' 5) and against its label
file's size (4 bytes per point for a KITTI .label, 1 for a nuScenes lidarseg .bin), from
one listing per folder (listed in parallel): no point is read. `data.on_bad_scan`
decides: "stop" (one line naming the files, exit status 2) or "skip" (train without them;
the run's metrics count them).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from rangeformer_jax.data import storage
from rangeformer_jax.data.semantic_kitti import DataError

log = logging.getLogger("rangeformer_jax")

ON_BAD_SCAN = ("stop", "skip")


def _layout(record) -> tuple[int, object, int]:
    """(bytes per point of the scan, its label file or None, bytes per label)."""
    if hasattr(record, "lidarseg_path"):  # nuScenes: panoptic .npz is compressed, unchecked
        return 20, record.lidarseg_path, 1
    return 16, record.label_path, 4


def bad_scans(records: Sequence) -> list[tuple[int, str]]:
    """(index, problem) of each record whose scan or label file has the wrong size."""
    files = []
    for r in records:
        _, label, _ = _layout(r)
        files += [r.scan_path] + ([label] if label is not None else [])
    sizes = storage.sizes({storage.path(f).parent for f in files})
    out = []
    for i, r in enumerate(records):
        per_point, label, per_label = _layout(r)
        size = sizes.get(str(r.scan_path))
        if size is None:
            out.append((i, f"{r.scan_path}: scan file not found"))
        elif size == 0 or size % per_point:
            out.append((i, f"{r.scan_path}: truncated or not a {per_point // 4}-float point "
                           f"file ({size} bytes is not a multiple of {per_point})"))  # fmt: skip
        elif label is not None and sizes.get(str(label)) != size // per_point * per_label:
            got = sizes.get(str(label))
            count = "missing" if got is None else f"{got // per_label} labels"
            out.append((i, f"{label}: {count} for a scan of {size // per_point} points"))
    return out


def checked(records: Sequence, on_bad_scan: str = "stop") -> tuple[list, list[str]]:
    """(the records to train on, the problems of those left out). "stop": a DataError
    naming how many and which, when there is any."""
    if on_bad_scan not in ON_BAD_SCAN:
        raise DataError(f"data.on_bad_scan={on_bad_scan!r}: choose one of {ON_BAD_SCAN}")
    bad = bad_scans(records)
    if not bad:
        return list(records), []
    problems = [p for _, p in bad]
    if on_bad_scan == "stop":
        more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
        raise DataError(
            f"{len(bad)} of {len(records)} training scans are bad: {'; '.join(problems[:3])}"
            f"{more}; fix them or set --config.data.on_bad_scan=skip"
        )
    drop = {i for i, _ in bad}
    for p in problems:
        log.warning("skipping training scan %s", p)
    log.warning("training without %d of %d scans (data.on_bad_scan=skip)", len(bad), len(records))
    return [r for i, r in enumerate(records) if i not in drop], problems
