"""Backends: each runs the pending chunks and yields (chunk number, results, sim steps done so
far or None) as chunks finish; (None, None, steps) is a progress heartbeat."""

from __future__ import annotations

import multiprocessing
import os
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from hybridmech.core.errors import UserError
from hybridmech.gen.workers import local_worker_init, run_chunk, worker_init


def run_local(pending, init, *, workers, address):
    if workers == 1:
        counter = multiprocessing.Value("q", 0)
        worker_init(*init, counter)
        for k, chunk in pending:
            yield (*run_chunk(k, chunk), counter.value)
        return
    context = multiprocessing.get_context(_start_method())
    context.set_forkserver_preload(["hybridmech.sim.chunk", "hybridmech.data.writer", "hybridmech.gen.workers"])
    counter = context.Value("q", 0)
    with ProcessPoolExecutor(workers, mp_context=context, initializer=local_worker_init, initargs=(os.getpid(), *init, counter)) as pool:
        futures = {pool.submit(run_chunk, k, chunk) for k, chunk in pending}
        while futures:
            finished, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
            for future in finished:
                try:
                    yield (*future.result(), counter.value)
                except BrokenProcessPool:
                    raise UserError("a generation worker died (out of memory, or killed); rerun the same command to resume") from None
            if not finished:
                yield (None, None, counter.value)


def _start_method() -> str:
    """fork where this process runs no other thread: workers start at once, with the simulator
    imported; else forkserver, whose workers fork from a clean server (a fork inherits no lock
    that another thread held) but wait for it to import the simulator (~0.2 s)."""
    return "fork" if threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods() else "forkserver"


def run_ray(pending, init, *, workers, address):
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        address = address or os.environ.get("RAY_ADDRESS")  # a given cluster: Ray refuses num_cpus
        options = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **options)
    try:
        remote = ray.remote(num_cpus=1)(_ray_chunk)
        futures = {remote.remote(init, k, chunk): k for k, chunk in pending}
        while futures:
            ready, _ = ray.wait(list(futures), num_returns=1)
            futures.pop(ready[0])
            yield (*ray.get(ready[0]), None)
    finally:
        if started_here:
            ray.shutdown()


def _ray_chunk(init, number, tasks):
    """One chunk as a Ray task: the worker state is built once per worker process."""
    worker_init(*init, None)
    return run_chunk(number, tasks)


def check_backend(backend: str, address: str | None) -> None:
    """Refuse a bad `backend` / `address` before anything is written."""
    if backend not in ("local", "ray"):
        raise UserError(f"unknown `backend` {backend!r}; choose local or ray")
    if backend == "local" and address:
        raise UserError("`address` needs `backend` ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise UserError("`backend` ray needs Ray: pip install 'hybridmech[cluster]'") from None
        address = address or os.environ.get("RAY_ADDRESS")
        if address:
            _probe(address)


def _probe(address: str) -> None:
    """Fail in seconds, not minutes, when nothing listens at a Ray address."""
    import socket

    text = address.removeprefix("ray://")
    if text == "auto":  # the cluster that 'ray start' left on this machine
        from ray._private.services import canonicalize_bootstrap_address_or_die

        try:
            text = canonicalize_bootstrap_address_or_die("auto")
        except ConnectionError:
            raise UserError("`address` auto: no Ray cluster runs on this machine; start one with 'ray start --head' or leave out `address`") from None
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise UserError(f"`address` {address!r}: expected HOST:PORT, e.g. 10.0.0.5:6379 (or 'auto' for a cluster started on this machine)")
    try:
        with socket.create_connection((host, int(port)), timeout=5):
            pass
    except OSError as exc:
        raise UserError(
            f"cannot reach a Ray cluster at {address} ({exc.strerror or exc}); start one with 'ray start --head' or leave out `address`"
        ) from None
