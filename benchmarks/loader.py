"""The training loader reading from local disk and from object stores with a remote
store's latency: scans/s by grain worker processes, and the train loop's overhead.

    python benchmarks/loader.py [--delay-ms 20] [--settings 0x1,1x1,2x1,0x4,2x4] [--batches 12]

The shared SemanticKITTI sample (3 real scans with labels) is uploaded to a GCS emulator
and moto's S3 server on 127.0.0.1 (tests/object_stores.py), each behind a proxy that
holds every request `--delay-ms` before forwarding it (`object_stores.DelayProxy`: a
cloud store's per-request latency; the loopback servers alone answer in about a
millisecond). The training pipeline of configs/kitti.py:test (`pipeline.make_train_loader`:
read, CommonAug + RangeAug, projection, batch 2) then runs on each source with 0, 1 and 2
grain worker processes (`data.num_workers`) and 1 or 4 reading threads per process
(`data.read_threads`: records read ahead, `data.prefetch` 2): scans/s over `--batches`
batches after the first (which pays for the workers' start). A scan costs one request
per file (`storage.read_records`). Then the train loop (`train.run_steps`: data, transfer, metrics,
logging, a checkpoint) against its compiled step alone (benchmarks/train_throughput.py's
`loop_overhead`), with the data on local disk and in the delayed GCS bucket, 0 workers
and the configured 2 (target: the bucket's loop within 5% of the local loop's ratio).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/loader.py`
    import common


def _through(server, proxy) -> dict[str, str]:
    """The server's environment variables with its address replaced by the proxy's."""
    return {k: v.replace(server.url, proxy.url) for k, v in server.environ().items()}


def scans_per_s(data, workers: int, threads: int, batches: int) -> float:
    from rangeformer_jax.data import pipeline

    data.read_threads = threads
    loader = pipeline.make_train_loader(data, 2, num_workers=workers)
    try:
        next(loader)  # the workers' start and the first reads
        t0 = time.perf_counter()
        for _ in range(batches):
            next(loader)
        return 2 * batches / (time.perf_counter() - t0)
    finally:
        close = getattr(loader, "close", None)
        if close:
            close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delay-ms", type=float, default=20.0, help="per request, at the proxy")
    ap.add_argument("--settings", default="0x1,1x1,2x1,0x4,2x4",
                    help="worker processes x reading threads, comma-separated")  # fmt: skip
    ap.add_argument("--batches", type=int, default=12)
    ap.add_argument("--loop-steps", type=int, default=20)
    ap.add_argument("--no-loop", action="store_true", help="scans/s only")
    args = ap.parse_args(argv)
    settings = [tuple(int(x) for x in w.split("x")) for w in args.settings.split(",") if w]
    sys.path.insert(0, str(common.REPO / "tests"))
    import object_stores

    from benchmarks import train_throughput
    from configs import kitti
    from rangeformer_jax.data import pipeline, storage

    root = common.kitti_root()
    servers = [object_stores.start("gcs"), object_stores.start("s3")]
    proxies = []
    try:
        sources = {"local disk": (str(root), {})}
        for server in servers:
            server.wait_ready(120)
            os.environ.update(server.environ())
            storage.filesystem(server.scheme).mkdir("bench")
            url = storage.path(f"{server.scheme}://bench/semantickitti")
            storage.upload_tree(root, url)
            proxies.append(object_stores.DelayProxy(server.url, args.delay_ms / 1e3))
            label = f"{server.kind} + {args.delay_ms:g} ms a request"
            sources[label] = (str(url), _through(server, proxies[-1]))
        print(f"configs/kitti.py:test pipeline, batch 2, 3 real scans (sequence 00), "
              f"{args.batches} batches timed after the first")  # fmt: skip
        heads = [f"{w} workers x {t} threads" for w, t in settings]
        print("scans/s:\n\n| source | " + " | ".join(heads) + " |")
        print("|---|" + "---|" * len(settings))
        for label, (src, env) in sources.items():
            os.environ.update(env)
            c = kitti.get_config("test")
            c.data.root = src
            rates = [scans_per_s(c.data, w, t, args.batches) for w, t in settings]
            print(f"| {label} | " + " | ".join(f"{r:.1f}" for r in rates) + " |")
        if args.no_loop:
            return 0
        print(f"\ntrain loop over its compiled step alone ({args.loop_steps} steps x 3 rounds, "
              "kitti:test, batch 2):")  # fmt: skip
        print("| data | workers | read threads | step alone ms | loop ms | loop / step |")
        print("|---|---|---|---|---|---|")
        ratios = {}
        gcs = next(k for k in sources if k.startswith("gcs"))
        for label in ("local disk", gcs):
            src, env = sources[label]
            os.environ.update(env)
            for w in (0, 2):
                _, c = train_throughput.loop_configs(args.loop_steps)[1]
                c.data.root, c.data.num_workers = src, w
                with tempfile.TemporaryDirectory() as tmp:
                    r = train_throughput.loop_overhead(c, args.loop_steps, 3, pathlib.Path(tmp))
                ratios[label, w] = r["ratio"]
                alone = 1e3 * sorted(r["alone_s"])[1]
                loop = 1e3 * sorted(r["loop_s"])[1]
                threads = pipeline.REMOTE_READ_THREADS if storage.is_url(src) else 1
                print(f"| {label} | {w} | {threads} | {alone:.0f} | {loop:.0f} | "
                      f"{r['ratio']:.3f} |")  # fmt: skip
        worst = max(ratios[gcs, w] / ratios["local disk", w] for w in (0, 2))
        print(f"target: the delayed bucket's loop within 5% of the local loop's: "
              f"{common.verdict(worst <= 1.05)} (worst {worst:.3f}x)")  # fmt: skip
    finally:
        for p in proxies:
            p.stop()
        for server in servers:
            server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
