"""``hybridmech gen``: structural configurations × episodes → one crash-safe HDF5 file.

Episodes are simulated in fixed chunks (``scenario.chunk_episodes``), so every array depends
only on the scenario, the seed and the episode index: 1 worker or 8 give the same file. Each
worker writes its chunk's bytes into the pre-laid-out ``OUT.partial`` (``dataset.py``) and
the journal records the chunk once its data is on disk; rerunning the same command skips the
journaled chunks. The last step writes the episode table, statistics and splits, sets the
complete flag and renames the file into place.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing
import os
import shlex
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridmech import __version__, dataset
from hybridmech.errors import UserError
from hybridmech.mechanism import Mechanism, build
from hybridmech.scenario import Scenario
from hybridmech.simulate import STATS_CHANNELS, EpisodeTask, merge_stats, simulate_chunk, tasks_for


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


def configurations(dof, model, scenario: Scenario) -> list[Mechanism]:
    base = build(dof=dof, path=model)
    return [base] + [build(dof=dof, path=model, perturbations=v) for v in variants(base, scenario)]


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

    scenario = from_json(scenario_json)
    _WORKER.update(scenario=scenario, configs=configurations(dof, model, scenario), partial=partial, layout=layout, counter=counter)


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
        results = simulate_chunk(
            w["configs"],
            tasks,
            w["scenario"],
            write=lambda pos, channels: writer.episode(tasks[pos].index, channels),
            progress=_progress(w["counter"]),
        )
    finally:
        writer.close()
    return number, [_jsonable(r) for r in results]


def _jsonable(result: dict) -> dict:
    out = {"status": result["status"], "reason": result["reason"]}
    if "stats" in result:
        out["stats"] = {name: {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in s.items()} for name, s in result["stats"].items()}
    return out


# ---------------------------------------------------------------------------------------------
# backends: each yields (chunk number, results, sim steps done so far or None) as chunks finish


def _run_local(pending, init, *, workers, address):
    if address:
        raise UserError("--address needs --backend ray")
    if workers == 1:
        counter = multiprocessing.Value("q", 0)
        _worker_init(*init, counter)
        for k, chunk in pending:
            yield (*_run_chunk(k, chunk), counter.value)
        return
    # forkserver: workers fork from a clean server that has imported the simulator once, so they
    # start fast (spawn re-imports everything) without inheriting this process's threads
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["hybridmech.simulate", "hybridmech.dataset", "hybridmech.mechanism"])
    counter = context.Value("q", 0)
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init, initargs=(*init, counter)) as pool:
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


def _run_ray(pending, init, *, workers, address):
    try:
        import ray
    except ImportError:
        raise UserError("--backend ray needs Ray: pip install 'hybridmech[cluster]'") from None
    if address:
        _probe(address)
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
    if _WORKER.get("init") != init:
        _worker_init(*init, None)
        _WORKER["init"] = init
    return _run_chunk(number, tasks)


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


def _read_journal(path: Path, fingerprint: str) -> dict[int, list[dict]] | None:
    """Finished chunks of the run with ``fingerprint``; None if the journal is another run's."""
    lines = path.read_text().splitlines()
    if not lines:
        return None
    try:
        header = json.loads(lines[0])
    except json.JSONDecodeError:
        return None
    if header.get("fingerprint") != fingerprint:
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
    started = time.perf_counter()
    out = Path(out)
    if not out.parent.exists():
        raise UserError(f"{out}: folder {out.parent} does not exist; create it or choose another --out")
    configs = configurations(dof, model, scenario)
    fingerprint = _fingerprint(scenario, configs)
    tasks = tasks_for(scenario)
    chunks = [tasks[i : i + scenario.chunk_episodes] for i in range(0, len(tasks), scenario.chunk_episodes)]
    partial = out.with_name(out.name + ".partial")
    journal = out.with_name(out.name + ".partial.journal")
    command = command or " ".join(shlex.quote(a) for a in ["hybridmech", *sys.argv[1:]])

    if out.exists():
        try:
            with dataset.open_dataset(out) as existing:
                same = existing.attrs.get("fingerprint") == fingerprint
                valid = int(existing.episodes.valid.sum())
        except UserError:
            same = False
        if not same:
            raise UserError(f"{out} already exists and holds another dataset; choose another --out or delete it")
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

    done = _read_journal(journal, fingerprint) if journal.exists() and partial.exists() else None
    if done is None:
        if journal.exists() and partial.exists():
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
        with open(journal, "w") as f:
            f.write(json.dumps({"fingerprint": fingerprint, "layout": dataclasses.asdict(layout)}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        done = {}
    else:
        layout = dataset.Layout(**json.loads(journal.read_text().splitlines()[0])["layout"])
    resumed = len(done)
    pending = [(k, c) for k, c in enumerate(chunks) if k not in done]
    workers = max(1, min(workers or os.cpu_count() or 1, len(pending) or 1))

    episodes_done = sum(len(chunks[k]) for k in done)
    steps_done = 0
    init = (dof, str(model) if model else None, scenario.to_json(), partial, layout)
    runner = {"local": _run_local, "ray": _run_ray}.get(backend)
    if runner is None:
        raise UserError(f"unknown --backend {backend!r}; choose local or ray")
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
    """Write the episode table, statistics, splits and the complete flag; returns the finished
    file (``partial`` itself, or a compacted copy when episodes diverged)."""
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
            for name in STATS_CHANNELS:
                total = merge_stats([{k: np.asarray(v) if k != "count" else v for k, v in r["stats"][name].items()} for r in results])
                for what, value in (
                    ("mean", total["mean"]),
                    ("std", np.sqrt(total["m2"] / total["count"])),
                    ("min", total["min"]),
                    ("max", total["max"]),
                ):
                    writer.array(f"stats/{name}/{what}", np.asarray(value, dtype=float))
        for name, mask in split_masks(rows, scenario.seed).items():
            writer.array(f"splits/{name}", mask.astype(np.uint8))
        writer.array("complete", np.ones((), np.uint8))  # last: pwrites reach the file in order
    finally:
        writer.close()
    return target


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
