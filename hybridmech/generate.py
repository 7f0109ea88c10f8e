"""``hybridmech gen``: structural configurations × episodes → one crash-safe HDF5 file.

Episodes are simulated in fixed chunks (``chunk_sizes``: ``scenario.chunk_episodes``, tapering
towards the end), so every array depends only on the scenario, the seed and the episode index:
1 worker or 8 give the same file. Each worker writes its chunk's bytes into the pre-laid-out
``OUT.partial`` (``dataset.py``) and the journal records the chunk once its data is on disk;
rerunning the same command skips the journaled chunks. The last step writes the episode table,
statistics and splits, sets the complete flag and renames the file into place.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import errno
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import shlex
import shutil
import signal
import sys
import threading
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridmech import __version__, dataset, fieldbus
from hybridmech.errors import UserError
from hybridmech.lifetime import exit_with_parent
from hybridmech.mechanism import Mechanism, build
from hybridmech.scenario import Scenario
from hybridmech.schema import CHANNELS
from hybridmech.simulate import MOMENTS, STATS_CHANNELS, EpisodeTask, chunk_memory, pool_stats, simulate_chunk, tasks_for


@dataclass
class Summary:
    out: Path
    episodes: int
    diverged: int
    configurations: int
    frames: int
    sim_steps: int
    seconds: float
    bytes: int
    resumed_chunks: int = 0
    already_complete: bool = False

    @property
    def steps_per_second(self) -> float:
        return self.sim_steps / max(self.seconds, 1e-9)


def variants(base: Mechanism, scenario: Scenario) -> list[tuple[str, ...]]:
    """The perturbation lists of configurations 1…n−1 (configuration 0 is nominal)."""
    wanted = scenario.structure.configurations - 1
    if scenario.structure.variants != "auto":
        return [tuple(v) for v in scenario.structure.variants[:wanted]]
    m = base.model
    in_loop = {m.body(m.jnt_bodyid[m.joint(j.name).id]).name for j in base.joints if j.loop}
    loop_links = [link.name for link in base.info.links if link.body in in_loop] or [link.name for link in base.info.links]
    passive = [j.name for j in base.joints if not j.actuated and j.range is not None]
    pool: list[tuple[str, ...]] = []
    for severity in range(1, 100):
        step = 0.02 * severity
        if loop_links:
            pool.append((f"link:{loop_links[0]}={1 + step:g}",))
            pool.append((f"link:{loop_links[-1]}={1 - step:g}",))
        pool.append((f"payload={0.25 * severity:g}",))
        pool.append((f"range:{passive[0]}={max(0.5, 1 - 0.2 * severity):g}",) if passive else (f"damping:*={0.1 * severity:g}",))
        if len(pool) >= wanted:
            break
    return pool[:wanted]


CHUNK_MEMORY = 2 << 30  # bytes one worker holds for a chunk (simulate.chunk_memory)
JOURNAL_VERSION = 2  # 2: statistics as one base64 blob per episode (_jsonable); a journal of another version is another run's


def chunk_size(scenario: Scenario, mech: Mechanism) -> int:
    """Episodes per chunk: the scenario's ``chunk_episodes``, fewer when they would not fit in
    CHUNK_MEMORY. It depends on the scenario and the mechanism only (never on the workers),
    so the arrays stay the same whatever runs them."""
    return max(1, min(scenario.chunk_episodes, CHUNK_MEMORY // max(1, chunk_memory(1, scenario.cycles, mech))))


def chunk_sizes(episodes: int, size: int) -> list[int]:
    """Episodes in each chunk, in order: a quarter of those left (rounded up), at most ``size``
    (guided scheduling), so the chunks taper down to single episodes and the workers run out of
    work within about an episode of each other instead of one idling through another's last
    full chunk. It depends on the scenario only, never on the workers: the chunk is also the
    journal's unit of resume."""
    sizes, left = [], episodes
    while left:
        sizes.append(min(left, size, -(-left // 4)))
        left -= sizes[-1]
    return sizes


def configurations(dof, model, scenario: Scenario) -> list[Mechanism]:
    base = build(dof=dof, path=model)
    wanted, auto = scenario.structure.configurations, scenario.structure.variants == "auto"
    out = [base]
    for k, v in enumerate(variants(base, scenario), 1):
        try:
            out.append(build(dof=dof, path=model, perturbations=v))
        except UserError as exc:
            if not auto:
                raise
            # the edits grow with the number of configurations asked for: say where this one came from
            raise UserError(
                f"structure.configurations = {wanted}: automatic variant {k} ({', '.join(v)}) cannot be built ({exc}); ask for fewer configurations or list structure.variants"
            ) from None
    if len(out) < wanted:
        raise UserError(f"structure.configurations = {wanted}: only {len(out)} automatic variants exist; ask for fewer or list structure.variants")
    return out


def _fingerprint(scenario: Scenario, configs: list[Mechanism]) -> str:
    text = json.dumps(
        {"scenario": scenario.to_json(), "configs": [c.config_id for c in configs], "format": dataset.FORMAT_VERSION, "version": __version__}
    )
    return hashlib.sha256(text.encode()).hexdigest()[:20]


# ---------------------------------------------------------------------------------------------
# workers


_WORKER: dict = {}


def _worker_init(dof, model, scenario_json, partial, layout, counter):
    from hybridmech.scenario import from_json

    init = (dof, model, scenario_json, partial, layout)
    if _WORKER.get("init") != init:  # a forked worker inherits the generator's (see _generate)
        scenario = from_json(scenario_json)
        _WORKER.update(scenario=scenario, configs=configurations(dof, model, scenario), partial=partial, layout=layout, init=init)
    _WORKER["counter"] = counter


def _local_worker_init(parent: int, *args):
    exit_with_parent(parent)
    # Ctrl-C reaches the whole process group: the parent reports it; a worker leaves quietly
    # (SystemExit, not a KeyboardInterrupt traceback on the terminal when it was waiting for work)
    signal.signal(signal.SIGINT, _leave_quietly)
    _worker_init(*args)


def _leave_quietly(signum, frame):
    raise SystemExit(130)


def _progress(counter):
    def report(steps):
        if counter is not None:
            with counter.get_lock():
                counter.value += steps

    return report


def _run_chunk(number: int, tasks: list[EpisodeTask]) -> tuple[int, list[dict]]:
    w = _WORKER
    writer = dataset.RawWriter(w["partial"], w["layout"])
    try:
        # No fsync here: bytes handed to the kernel survive the process being killed; only the
        # finished file is synced (power loss is not among the faults guarded against).
        with _quiet_mujoco():
            results = simulate_chunk(
                w["configs"], tasks, w["scenario"], writer=writer, slots=[t.index for t in tasks], progress=_progress(w["counter"])
            )
    finally:
        writer.close()
    out = [_jsonable(r) for r in results]
    return number, out


@contextlib.contextmanager
def _quiet_mujoco():
    """MuJoCo prints every warning and appends it to MUJOCO_LOG.TXT in the current folder; the
    simulator detects a diverging episode itself and the run reports it, so while chunks run
    the warnings go nowhere (the previous handler is restored after)."""
    import mujoco

    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(_drop_warning)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _drop_warning(message: str) -> None:
    pass


def _jsonable(result: dict) -> dict:
    """A chunk result as the journal keeps it. The statistics go as one base64 blob of float64
    per episode (every channel's mean, m2, min, max in turn): exact, and ~20× cheaper for the
    parent to journal than lists of floats, which had cost ~1 % of a run's CPU."""
    out = {"status": result["status"], "reason": result["reason"]}
    if "crc32" in result:
        out["crc32"] = result["crc32"]
    if "stats" in result:
        stats = result["stats"]
        blob = np.concatenate([s[key] for s in stats.values() for key in MOMENTS], axis=None, dtype="<f8")
        out["stats"] = {
            "count": {name: s["count"] for name, s in stats.items()},
            "shape": {name: np.shape(s["mean"]) for name, s in stats.items()},
            "f8": base64.b64encode(blob).decode(),
        }
    return out


def _pooled_stats(results: list[dict]) -> dict[str, dict]:
    """Each channel's statistics over all frames of ``results`` (journal form, same mechanism)."""
    table = np.stack([np.frombuffer(base64.b64decode(r["stats"]["f8"]), "<f8") for r in results])  # (E, every statistic)
    pooled, at = {}, 0
    for name, shape in results[0]["stats"]["shape"].items():
        width = math.prod(shape)
        moments = [table[:, at + m * width : at + (m + 1) * width].reshape(len(results), *shape) for m in range(len(MOMENTS))]
        at += len(MOMENTS) * width
        pooled[name] = pool_stats(np.array([r["stats"]["count"][name] for r in results]), *moments)
    return pooled


# ---------------------------------------------------------------------------------------------
# backends: each yields (chunk number, results, sim steps done so far or None) as chunks finish


def _run_local(pending, init, *, workers, address):
    if workers == 1:
        counter = multiprocessing.Value("q", 0)
        _worker_init(*init, counter)
        for k, chunk in pending:
            yield (*_run_chunk(k, chunk), counter.value)
        return
    context = multiprocessing.get_context(_start_method())
    context.set_forkserver_preload(["hybridmech.simulate", "hybridmech.dataset", "hybridmech.mechanism"])
    counter = context.Value("q", 0)
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_local_worker_init, initargs=(os.getpid(), *init, counter)) as pool:
        futures = {pool.submit(_run_chunk, k, chunk) for k, chunk in pending}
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


def _run_ray(pending, init, *, workers, address):
    import ray

    started_here = not ray.is_initialized()
    if started_here:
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
    _worker_init(*init, None)
    return _run_chunk(number, tasks)


def _check_backend(backend: str, address: str | None) -> None:
    """Refuse a bad --backend / --address before anything is written."""
    if backend not in ("local", "ray"):
        raise UserError(f"unknown --backend {backend!r}; choose local or ray")
    if backend == "local" and address:
        raise UserError("--address needs --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise UserError("--backend ray needs Ray: pip install 'hybridmech[cluster]'") from None
        if address:
            _probe(address)


def _probe(address: str) -> None:
    """Fail in seconds, not minutes, when nothing listens at a Ray address."""
    import socket

    text = address.removeprefix("ray://")
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise UserError(f"--address {address!r}: expected HOST:PORT, e.g. 10.0.0.5:6379 (or 'auto' for a cluster started on this machine)")
    try:
        with socket.create_connection((host, int(port)), timeout=5):
            pass
    except OSError as exc:
        raise UserError(
            f"cannot reach a Ray cluster at {address} ({exc.strerror or exc}); start one with `ray start --head` or leave out --address"
        ) from None


# ---------------------------------------------------------------------------------------------
# journal


def _read_journal(path: Path, fingerprint: str, sizes: list[int]) -> dict[int, list[dict]] | None:
    """Finished chunks of the run with ``fingerprint`` cut into chunks of ``sizes``; None if the
    journal is another run's."""
    lines = path.read_text().splitlines()
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError:
        return None
    if header.get("journal") != JOURNAL_VERSION or header.get("fingerprint") != fingerprint or header.get("chunks") != sizes:
        return None
    done = {}
    for line in lines[1:]:
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill: that chunk is simply redone
            continue
        done[int(entry["chunk"])] = entry["results"]
    return done


def _append(path: Path, entry: dict) -> None:
    with open(path, "a") as f:  # one write() per line: a kill leaves whole lines or a cut last one
        f.write(json.dumps(entry) + "\n")


# ---------------------------------------------------------------------------------------------


def generate(
    *,
    dof: int | None,
    model: str | None,
    scenario: Scenario,
    out: Path,
    workers: int | None = None,
    backend: str = "local",
    address: str | None = None,
    command: str | None = None,
    on_progress=None,
) -> Summary:
    """Generate (or resume, or recognise as done) the dataset ``out``.

    ``backend`` "local" runs chunks in a process pool of ``workers`` (all cores by default);
    "ray" runs them as Ray tasks, on a local Ray instance or the cluster at ``address`` (whose
    workers must see ``out``'s folder). ``on_progress(done_episodes, total_episodes, sim_steps)``
    is called as work finishes (about five times a second locally)."""
    out = Path(out)
    fieldbus.library()  # built once here, before the workers load it
    try:
        return _generate(dof, model, scenario, out, workers, backend, address, command, on_progress)
    except OSError as exc:
        if not _no_space(exc):
            raise
        raise UserError(
            f"{out}: no space left on device in {out.parent.resolve()}; free some space and rerun the same command (finished chunks are kept: it resumes)"
        ) from None


def _no_space(exc: OSError) -> bool:
    """ENOSPC or EDQUOT, from os or from h5py (which puts errno in the message)."""
    text = str(exc)
    return exc.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or "errno = 28," in text or "Disk quota exceeded" in text


def _check_size(out: Path, scenario: Scenario, mech: Mechanism, workers: int | None, *, fresh: bool) -> None:
    """Refuse, before anything is simulated or written, a run whose data cannot fit on the disk
    (fresh runs) or whose chunk cannot fit in memory (an extra zero typed into a scenario
    should be a message, not a swapping machine or a run that dies hours later)."""
    frame = dataset.frame_bytes(mech)
    K = scenario.cycles
    if fresh:
        need, free = scenario.episodes * K * frame, shutil.disk_usage(out.parent).free
        if need > free:
            raise UserError(
                f"{out}: needs about {need / 1e6:,.1f} MB on disk, {free / 1e6:,.1f} MB are free in {out.parent.resolve()}; free space, or choose another --out, fewer --episodes or a shorter --duration"
            )
    available = _available_memory()
    episodes = min(chunk_size(scenario, mech), scenario.episodes)
    per_chunk = chunk_memory(episodes, K, mech)
    parallel = max(1, min(workers or os.cpu_count() or 1, -(-scenario.episodes // episodes)))
    if available and per_chunk * parallel > available:
        raise UserError(
            f"a chunk of {episodes} episodes × {scenario.duration_s:g} s needs about {per_chunk / 1e9:.1f} GB of memory "
            f"per worker ({parallel} workers), {available / 1e9:.1f} GB are available; use a shorter --duration or fewer --workers"
        )


def _available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _writable_bytes(path: Path) -> int:
    """Bytes a created (sparse) file still needs on disk to be written in full."""
    st = path.stat()
    return max(0, st.st_size - getattr(st, "st_blocks", 0) * 512)


def _resumable(partial: Path, layout: dataset.Layout) -> str | None:
    """Why ``partial`` cannot take the rest of its run (None if it can)."""
    try:
        with dataset.h5py.File(partial, "r") as f:
            for key, offset in layout.offsets.items():
                if key in f and f[key].id.get_offset() != offset:
                    return f"/{key} is not where the journal put it"
    except (OSError, KeyError, RuntimeError, ValueError) as exc:  # what h5py raises on damaged files
        return dataset._h5_reason(exc)
    return None


def _generate(dof, model, scenario: Scenario, out: Path, workers, backend, address, command, on_progress) -> Summary:
    started = time.perf_counter()
    if out.is_dir() or not out.name:
        raise UserError(f"--out {out} is a folder; give a file name such as {out / 'data.h5'}")
    if not out.parent.is_dir():
        raise UserError(f"{out}: folder {out.parent} does not exist; create it or choose another --out")
    _check_backend(backend, address)
    configs = configurations(dof, model, scenario)
    fingerprint = _fingerprint(scenario, configs)
    partial = out.with_name(out.name + ".partial")
    journal = out.with_name(out.name + ".partial.journal")
    _check_size(out, scenario, configs[0], workers, fresh=not (partial.exists() and journal.exists()) and not out.exists())
    tasks = tasks_for(scenario)
    sizes = chunk_sizes(len(tasks), chunk_size(scenario, configs[0]))
    chunks = [tasks[a:b] for a, b in itertools.pairwise(itertools.accumulate(sizes, initial=0))]
    command = command or " ".join(shlex.quote(a) for a in ["hybridmech", *sys.argv[1:]])

    if out.exists():
        try:
            with dataset.open_dataset(out) as existing:
                same = existing.attrs.get("fingerprint") == fingerprint
                valid = int(existing.episodes.valid.sum())
        except UserError as exc:
            raise UserError(
                f"{out} already exists and is not a usable dataset ({str(exc).removeprefix(f'{out}: ')}); choose another --out or delete it"
            ) from None
        if not same:
            raise UserError(f"{out} already exists and holds another dataset; choose another --out or delete it")
        # a run killed between its rename and its clean-up leaves these behind
        if journal.exists() and _read_journal(journal, fingerprint, sizes) is not None:
            for leftover in (journal, partial, partial.with_name(partial.name.replace(".partial", ".compact.partial"))):
                leftover.unlink(missing_ok=True)
        return Summary(
            out,
            valid,
            len(tasks) - valid,
            len(configs),
            valid * scenario.cycles,
            0,
            time.perf_counter() - started,
            out.stat().st_size,
            already_complete=True,
        )

    # an empty journal: the run was killed while starting (before its header was written)
    started_before = journal.exists() and partial.exists() and journal.stat().st_size > 0
    done = _read_journal(journal, fingerprint, sizes) if started_before else None
    if done is None:
        if started_before:
            raise UserError(
                f"{partial} belongs to another run (different scenario, seed or model); delete it and {journal.name}, or choose another --out"
            )
        layout = dataset.create(
            partial,
            mechanism=configs[0],
            configs=configs,
            scenario=scenario,
            episodes=len(tasks),
            command=command,
            attrs={"fingerprint": fingerprint},
        )
        need, free = _writable_bytes(partial), shutil.disk_usage(partial.parent).free
        if need > free:
            partial.unlink()
            raise UserError(
                f"{out}: needs {need / 1e6:.1f} MB more on disk, {free / 1e6:.1f} MB are free in {out.parent.resolve()}; free space, or choose another --out, fewer --episodes or a shorter --duration"
            )
        with open(journal, "w") as f:
            header = {"journal": JOURNAL_VERSION, "fingerprint": fingerprint, "chunks": sizes, "layout": dataclasses.asdict(layout)}
            f.write(json.dumps(header) + "\n")
            f.flush()
            os.fsync(f.fileno())
        done = {}
    else:
        layout = dataset.Layout(**json.loads(journal.read_text().splitlines()[0])["layout"])
        damage = _resumable(partial, layout)
        if damage:
            raise UserError(f"{partial} is damaged ({damage}) and cannot be resumed; delete it and {journal.name}, and rerun")
    resumed = len(done)
    pending = [(k, c) for k, c in enumerate(chunks) if k not in done]
    workers = max(1, min(workers or os.cpu_count() or 1, len(pending) or 1))

    episodes_done = sum(len(chunks[k]) for k in done)
    steps_done = 0
    init = (dof, str(model) if model else None, scenario.to_json(), partial, layout)
    # what a worker builds from init, built already: workers that fork from here start with it
    _WORKER.update(scenario=scenario, configs=configs, partial=partial, layout=layout, init=init)
    runner = {"local": _run_local, "ray": _run_ray}[backend]
    for k, results, steps in runner(pending, init, workers=workers, address=address):
        if k is not None:  # (None, None, steps) is a progress heartbeat
            _append(journal, {"chunk": k, "results": results})
            done[k] = results
            episodes_done += len(chunks[k])
        steps_done = steps if steps is not None else steps_done + len(chunks[k]) * scenario.cycles * scenario.fieldbus.substeps
        if on_progress:
            on_progress(episodes_done, len(tasks), steps_done)
    total_steps = steps_done
    results = [r for k in range(len(chunks)) for r in done[k]]
    if not any(r["status"] == "ok" for r in results):
        # an empty dataset helps nobody: say why, and leave the folder as it was
        partial.unlink(missing_ok=True)
        journal.unlink(missing_ok=True)
        raise UserError(
            f"{out}: all {len(results)} episodes diverged (episode {tasks[0].index}: {results[0]['reason']}); nothing was written: "
            "the scenario is unstable, lower controller.bandwidth_hz or fieldbus.cycle_s, or check the perturbations"
        )
    final = _finalize(partial, layout, scenario, configs, tasks, results, fingerprint, command)
    os.replace(final, out)
    journal.unlink(missing_ok=True)
    if final != partial:
        partial.unlink(missing_ok=True)
    valid = sum(r["status"] == "ok" for r in results)
    return Summary(
        out,
        valid,
        len(tasks) - valid,
        len(configs),
        valid * scenario.cycles,
        total_steps,
        time.perf_counter() - started,
        out.stat().st_size,
        resumed_chunks=resumed,
    )


def _finalize(partial: Path, layout: dataset.Layout, scenario: Scenario, configs, tasks, results, fingerprint: str, command: str) -> Path:
    """Write the episode table, statistics, splits, checksums and the complete flag; returns the
    finished file (``partial`` itself, or a compacted copy when episodes diverged)."""
    try:
        return _write_final(partial, layout, scenario, configs, tasks, results, fingerprint, command)
    except BaseException:
        # a compacted copy is rebuilt from ``partial`` by the rerun: do not leave it taking space
        partial.with_name(partial.name.replace(".partial", ".compact.partial")).unlink(missing_ok=True)
        raise


def _write_final(partial, layout, scenario, configs, tasks, results, fingerprint, command) -> Path:
    valid = [i for i, r in enumerate(results) if r["status"] == "ok"]
    target, target_layout = partial, layout
    if len(valid) < len(results):
        rejected = [
            {"episode": tasks[i].index, "config": tasks[i].config, "family": tasks[i].family, "reason": results[i]["reason"]}
            for i in range(len(results))
            if i not in set(valid)
        ]
        target = partial.with_name(partial.name.replace(".partial", ".compact.partial"))
        target_layout = dataset.create(
            target,
            mechanism=configs[0],
            configs=configs,
            scenario=scenario,
            episodes=len(valid),
            command=command,
            attrs={"fingerprint": fingerprint, "diverged": len(rejected), "diverged_episodes": json.dumps(rejected)},
        )
        source = dataset.h5py.File(partial, "r")
        writer = dataset.RawWriter(target, target_layout)
        try:
            K = scenario.cycles
            for slot, i in enumerate(valid):
                writer.episode(slot, {name: source["data"][name][i * K : (i + 1) * K] for name in source["data"]})
        finally:
            source.close()
            writer.close()
        tasks, results = [tasks[i] for i in valid], [results[i] for i in valid]
    K = scenario.cycles
    writer = dataset.RawWriter(target, target_layout)
    try:
        rows = len(tasks)
        writer.array("episodes/index", np.array([t.index for t in tasks]))
        writer.array("episodes/config", np.array([t.config for t in tasks]))
        writer.array(
            "episodes/seed",
            np.array([np.random.SeedSequence([scenario.seed, t.index]).generate_state(1, np.uint64)[0] for t in tasks], dtype=np.uint64),
        )
        writer.array("episodes/status", np.array([dataset.STATUS[r["status"]] for r in results], dtype=np.uint8))
        writer.array("episodes/start", np.arange(rows) * K)
        writer.array("episodes/length", np.full(rows, K))
        writer.array("episodes/family", np.array([t.family.encode() for t in tasks], dtype=f"S{dataset.FAMILY_BYTES}"))
        writer.array("episodes/reason", np.array([r["reason"].encode()[: dataset.REASON_BYTES] for r in results], dtype=f"S{dataset.REASON_BYTES}"))
        if rows:
            pooled = _pooled_stats(results)
            for name in STATS_CHANNELS:
                total = pooled[name]
                for what, value in (
                    ("mean", total["mean"]),
                    ("std", np.sqrt(total["m2"] / total["count"])),
                    ("min", total["min"]),
                    ("max", total["max"]),
                ):
                    writer.array(f"stats/{name}/{what}", np.asarray(value, dtype=float))
        for name, mask in split_masks(rows, scenario.seed).items():
            writer.array(f"splits/{name}", mask.astype(np.uint8))
        writer.array("checksums/data", _data_crcs(target, results, rows, K))
        if "checksums/meta" in target_layout.offsets:
            with dataset.h5py.File(target, "r") as f:  # reads the bytes just pwritten (same page cache)
                digest = dataset.metadata_digest(f)
            writer.array("checksums/meta", np.frombuffer(digest, np.uint8))
        writer.array("complete", np.ones((), np.uint8))  # last: pwrites reach the file in order
    finally:
        writer.close()
    return target


def _data_crcs(target: Path, results, rows: int, K: int) -> np.ndarray:
    """The (rows, channels) CRC-32 table; episodes whose worker sent none (a journal written
    before checksums existed) are read back from ``target``."""
    table = np.zeros((rows, len(CHANNELS)), np.uint32)
    missing = [row for row, r in enumerate(results) if "crc32" not in r]
    for row, r in enumerate(results):
        if "crc32" in r:
            table[row] = r["crc32"]
    if missing:
        with dataset.h5py.File(target, "r") as f:
            for row in missing:
                table[row] = [zlib.crc32(np.ascontiguousarray(f["data"][c.name][row * K : (row + 1) * K]).tobytes()) for c in CHANNELS]
    return table


def split_masks(rows: int, seed: int) -> dict[str, np.ndarray]:
    """8:1:1 episode masks from a seeded permutation; val and test get one episode each as soon
    as there are three."""
    order = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED])).permutation(rows)
    n_val = n_test = max(1 if rows >= 3 else 0, int(round(rows * 0.1)))
    masks = {name: np.zeros(rows, bool) for name in ("train", "val", "test")}
    masks["test"][order[:n_test]] = True
    masks["val"][order[n_test : n_test + n_val]] = True
    masks["train"][order[n_test + n_val :]] = True
    return masks
