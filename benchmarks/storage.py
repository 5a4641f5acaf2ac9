r"""Reading scans through the path layer (rangeformer_jax/data/storage.py): local disk and
the two local object stores the tests use.

    python benchmarks/storage.py [--data DIR] [--reps 30] [--no-servers]

Local: `semantic_kitti.read_scan` (the reader, through `storage`) against the peer, a
bare `np.fromfile(path, np.float32).reshape(-1, 4)` of the same files, in the same run.
Target: the reader within 5% of the peer in CPU time (local paths keep their speed). Then, unless
`--no-servers`, the same scans uploaded to a GCS emulator (gcp-storage-emulator) and
moto's S3 server on 127.0.0.1 (tests/object_stores.py) and read through the reader:
scans/s of one reading thread, no injected latency (a loopback server's own cost, not a
cloud store's). Medians over the timed calls after a warm-up (`benchmarks/common.py`); the
local reader's and the peer's calls alternate.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/storage.py`
    import common

from rangeformer_jax.data import semantic_kitti as sk
from rangeformer_jax.data import storage


def _row(name, t, n, peer=None):
    ratio = f"{t.wall / peer.wall:7.3f}" if peer else f"{'':7s}"
    print(f"{name:44s} {t.wall / n * 1e3:8.3f} {t.cpu / n * 1e3:8.3f} {n / t.wall:8.1f} {ratio}")


def _interleaved(peer_fn, ours_fn, reps):
    """(peer, ours) `common.Timing`s, their calls alternating: on a shared machine the one
    timed second was up to 2x faster when each was timed in a block of its own."""
    peer, ours = [], []
    for _ in range(reps):
        peer.append(common.timed(peer_fn, 1, warmup=1 if not peer else 0))
        ours.append(common.timed(ours_fn, 1, warmup=1 if not ours else 0))
    med = lambda ts, k: float(np.median([getattr(t, k) for t in ts]))
    return tuple(common.Timing(med(ts, "wall"), med(ts, "cpu"), reps) for ts in (peer, ours))


def _servers(files, reps):
    sys.path.insert(0, str(common.REPO / "tests"))
    import object_stores

    servers = [object_stores.start("gcs"), object_stores.start("s3")]
    try:
        for server in servers:
            server.wait_ready(120)
            os.environ.update(server.environ())
        for server in servers:
            storage.filesystem(server.scheme).mkdir("bench")
            base = storage.path(f"{server.scheme}://bench/scans")
            urls = []
            for f in files:
                urls.append(base / f.name)
                urls[-1].write_bytes(f.read_bytes())
            t = common.timed(lambda urls=urls: [sk.read_scan(u) for u in urls], reps)
            _row(f"read_scan from {server.kind} on loopback", t, len(urls))
    finally:
        for server in servers:
            server.stop()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", "--root", default=None, help="SemanticKITTI root")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--no-servers", action="store_true", help="local disk only")
    args = ap.parse_args(argv)
    root = pathlib.Path(args.data) if args.data else common.kitti_root()
    files = sorted((root / "sequences" / "00" / "velodyne").glob("*.bin"))
    if not files:
        raise SystemExit(f"no scans under {common.shown(root)}/sequences/00/velodyne")
    n = len(files)
    sizes = [f.stat().st_size // 16 for f in files]
    print(f"{n} scans, {sizes} points, reps={args.reps}")
    print(f"{'case':44s} {'ms/scan':>8s} {'cpu ms':>8s} {'scans/s':>8s} {'x peer':>7s}")
    peer, ours = _interleaved(
        lambda: [np.fromfile(f, np.float32).reshape(-1, 4) for f in files],
        lambda: [sk.read_scan(f) for f in files],
        args.reps,
    )
    _row("peer: np.fromfile, local disk", peer, n)
    _row("read_scan (storage layer), local disk", ours, n, peer)
    # Judged on CPU time: the files are in the page cache, so a read is this process's own
    # work, and on a shared machine the wall time also counts the waits for a core.
    ratio = ours.cpu / peer.cpu
    wall = ours.wall / peer.wall
    print(f"target: local read_scan within 5% of np.fromfile in CPU time: "
          f"{common.verdict(ratio <= 1.05)} ({ratio:.3f}x; wall {wall:.3f}x)")  # fmt: skip
    if not args.no_servers:
        _servers(files, args.reps)


if __name__ == "__main__":
    main()
