"""Several processes as one run: start-up, the share of a list each process takes, and
gathering results (training, evaluation and prediction on N hosts).

    distributed.initialize(config.mesh)    # --config.mesh.distributed=True, every process
    mine = distributed.shard(records)       # [(index, record), ...] of this process
    parts = distributed.allgather(obj)      # one object per process, in process order

Start-up reads, in order: the config (`mesh.coordinator_address`, `mesh.num_processes`,
`mesh.process_id`), then $JAX_COORDINATOR_ADDRESS / $JAX_NUM_PROCESSES / $JAX_PROCESS_ID,
then the cluster's own environment (SLURM, TPU pods, ...), which
`jax.distributed.initialize()` detects when nothing is given. A lost process is noticed
by the coordination service's heartbeat (`mesh.heartbeat_timeout_s`): the others are
stopped by jax with "The following tasks are unhealthy (stopped sending heartbeats): I",
so no run waits forever on a dead peer.

jax aborts the process (no Python exception) when the coordinator cannot be reached, so
`initialize` first checks the address itself: an address that does not parse, a host
that does not resolve, a coordinator port that is taken or that nothing answers on within
`mesh.initialization_timeout_s` is one `DistributedError` line naming the address and the
key to change. Evaluation and prediction split their scans with `shard` (process p takes
scans p, p+P, ...) and merge what each process found with `allgather`, in scan order, so
that their numbers equal one process's to the last digit.
"""

from __future__ import annotations

import os
import pickle
import socket
import time
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

import jax
import numpy as np

from rangeformer_jax.config import ConfigError

T = TypeVar("T")
DEFAULT_PORT = 8476  # jax's own default coordinator port on TPU pods and SLURM


class DistributedError(ConfigError):
    """The processes of a run cannot start together (address, port, timeout)."""


def options(mesh, environ: Mapping[str, str] | None = None) -> dict:
    """Keyword arguments for ``jax.distributed.initialize`` from the `mesh` config group
    and the environment (module docstring); keys left out are for jax to detect."""
    environ = os.environ if environ is None else environ
    out: dict[str, Any] = {
        "initialization_timeout": int(mesh.get("initialization_timeout_s", 300)),
        "heartbeat_timeout_seconds": int(mesh.get("heartbeat_timeout_s", 100)),
    }
    address = str(mesh.get("coordinator_address", "") or environ.get("JAX_COORDINATOR_ADDRESS", ""))
    if address:
        host, port = _split_address(address, int(mesh.get("coordinator_port", DEFAULT_PORT)))
        out["coordinator_address"] = f"{host}:{port}"
    for key, var in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        value = int(mesh.get(key, -1))
        if value < 0 and environ.get(var, "") != "":
            try:
                value = int(environ[var])
            except ValueError:
                raise DistributedError(f"${var}={environ[var]!r}: expected an integer") from None
        if value >= 0:
            out[key] = value
    n, i = out.get("num_processes"), out.get("process_id")
    if n is not None and (n < 1 or (i is not None and i >= n)):
        raise DistributedError(
            f"process id {i} of {n} processes: the id must be in [0, {n}) "
            "(config.mesh.process_id / $JAX_PROCESS_ID, config.mesh.num_processes / "
            "$JAX_NUM_PROCESSES)"
        )
    return out


def _split_address(address: str, default_port: int) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep:
        host, port = address, str(default_port)
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(
            f"coordinator address {address!r}: expected HOST:PORT, e.g. 127.0.0.1:{default_port} "
            "(config.mesh.coordinator_address / $JAX_COORDINATOR_ADDRESS)"
        )
    return host, int(port)


def check_coordinator(address: str, process_id: int | None, timeout_s: float) -> None:
    """DistributedError unless the coordinator at `address` can start (process 0: its port
    is free to bind) or be reached (the others: something accepts a connection there
    within `timeout_s`, retrying while process 0 starts)."""
    host, port = _split_address(address, DEFAULT_PORT)
    keys = "config.mesh.coordinator_address / $JAX_COORDINATOR_ADDRESS"
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise DistributedError(
            f"coordinator {address}: cannot resolve {host!r} ({e}); {keys}"
        ) from None
    if process_id == 0:
        with socket.socket(infos[0][0], socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("", port) if infos[0][0] == socket.AF_INET else infos[0][4])
            except OSError as e:
                raise DistributedError(
                    f"coordinator {address}: process 0 cannot listen on port {port} "
                    f"({e.strerror}); is another run using it? Choose another port ({keys})"
                ) from None
        return
    deadline = time.monotonic() + max(float(timeout_s), 0.0)
    while True:
        try:
            with socket.create_connection((host, port), timeout=2.0):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise DistributedError(
                    f"coordinator {address}: not reachable within {timeout_s:g} s ({e}); is "
                    f"process 0 running with the same address? ({keys}; the wait is "
                    "config.mesh.initialization_timeout_s)"
                ) from None
            time.sleep(0.5)


def initialize(mesh, environ: Mapping[str, str] | None = None) -> None:
    """Join the run's processes (``jax.distributed.initialize``) with the `mesh` group's
    address, process count and id, timeouts (module docstring); CPU processes reduce over
    gloo. Call before any other jax call, in every process; again, it does nothing."""
    if jax.distributed.is_initialized():
        return
    kwargs = options(mesh, environ)
    address = kwargs.get("coordinator_address")
    if address:
        check_coordinator(address, kwargs.get("process_id"), kwargs["initialization_timeout"])
    # XLA:CPU has no collectives across processes without it (GPUs and TPUs ignore it).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**kwargs)


def initialize_if_asked(config) -> None:
    """`initialize(config.mesh)` when the config asks for it (mesh.distributed), as every
    mode's entry point does; None or a config without the key: nothing."""
    mesh = None if config is None else config.get("mesh")
    if mesh is not None and bool(mesh.get("distributed", False)):
        initialize(mesh)


def is_primary() -> bool:
    """True in the process that writes the run's shared files (process 0)."""
    return jax.process_index() == 0


def shard(items: Sequence[T]) -> list[tuple[int, T]]:
    """This process's share of `items` with their indices: items p, p+P, ... for process p
    of P (all of them in one process)."""
    p, n = jax.process_index(), jax.process_count()
    return [(i, items[i]) for i in range(p, len(items), n)]


def allgather(obj: Any) -> list[Any]:
    """`obj` of every process, in process order (the object itself in one process). Every
    process must call it, the same number of times. Objects go as pickles between the
    processes of one run."""
    if jax.process_count() == 1:
        return [obj]
    from jax.experimental import multihost_utils

    data = np.frombuffer(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL), np.uint8)
    sizes = multihost_utils.process_allgather(np.array([data.size], np.int32))
    padded = np.zeros(int(np.max(sizes)), np.uint8)
    padded[: data.size] = data
    parts = multihost_utils.process_allgather(padded)
    return [pickle.loads(parts[i, : int(sizes[i][0])].tobytes()) for i in range(len(parts))]
