"""What a run consists of: its structural configurations, its fingerprint and its chunks.

Every one of these depends on the scenario, the seed and the mechanism only, never on the
workers or the backend, so the arrays stay the same whatever runs them.
"""

from __future__ import annotations

import hashlib
import json

from hybridmech import __version__
from hybridmech.core.errors import UserError
from hybridmech.data.schema import FORMAT_MINOR, FORMAT_VERSION
from hybridmech.sim.chunk import chunk_memory
from hybridmech.sim.mechanism import Mechanism, build
from hybridmech.sim.scenario import Scenario


def variants(base: Mechanism, scenario: Scenario):
    """The perturbation lists of configurations 1…n−1 (configuration 0 is nominal): the scenario's
    own, or the automatic candidates in order of growing severity (``configurations`` takes them
    until it has enough that compile to models of their own)."""
    wanted = scenario.structure.configurations - 1
    if scenario.structure.variants != "auto":
        yield from (tuple(v) for v in scenario.structure.variants[:wanted])
        return
    m = base.model
    in_loop = {m.body(m.jnt_bodyid[m.joint(j.name).id]).name for j in base.joints if j.loop}
    loop_links = [link.name for link in base.info.links if link.body in in_loop] or [link.name for link in base.info.links]
    passive = [j.name for j in base.joints if not j.actuated and j.range is not None]
    for severity in range(1, 100):
        step = 0.02 * severity
        if loop_links:
            yield (f"link:{loop_links[0]}={1 + step:g}",)
            yield (f"link:{loop_links[-1]}={1 - step:g}",)
        yield (f"payload={0.25 * severity:g}",)
        yield (f"range:{passive[0]}={max(0.5, 1 - 0.2 * severity):g}",) if passive else (f"damping:*={0.1 * severity:g}",)


CHUNK_MEMORY = 2 << 30  # bytes one worker holds for a chunk (sim.chunk.chunk_memory)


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


def configurations(dof, model, scenario: Scenario, *, check_repeats: bool = True) -> list[Mechanism]:
    """The run's configurations: nominal, then one per variant. With ``check_repeats`` a listed
    variant that compiles to an earlier configuration's model is refused (``_refuse_repeats``);
    without it (``generate(repeated_configurations=True)``, the disturbance bench's nominal twin,
    whose every variant is the no-op ``payload=0``; the workers rebuilding what was checked) it is
    kept."""
    base = build(dof=dof, path=model)
    wanted, auto = scenario.structure.configurations, scenario.structure.variants == "auto"
    out = [base]
    seen = {_compiled_digest(base.model)} if auto else set()
    for v in variants(base, scenario):
        if len(out) == wanted:
            break
        try:
            mech = build(dof=dof, path=model, perturbations=v)
        except UserError as exc:
            if not auto:
                raise
            # the edits grow with the number of configurations asked for: say where this one came from
            raise UserError(
                f"structure.configurations = {wanted}: automatic variant {len(out)} ({', '.join(v)}) cannot be built ({exc}); ask for fewer configurations or list structure.variants"
            ) from None
        if auto:  # an automatic edit that changes nothing here (the model's own damping, a range at its floor) is passed over
            digest = _compiled_digest(mech.model)
            if digest in seen:
                continue
            seen.add(digest)
        out.append(mech)
    if len(out) < wanted:
        raise UserError(f"structure.configurations = {wanted}: only {len(out)} automatic variants exist; ask for fewer or list structure.variants")
    if check_repeats:
        _refuse_repeats(out, wanted, auto)
    for mech in out:  # the stored models say which physics step ran, not the file's own timestep
        mech.set_timestep(scenario.fieldbus.cycle_s / scenario.fieldbus.substeps)
    return out


def _refuse_repeats(configs: list[Mechanism], wanted: int, auto: bool) -> None:
    """A variant that compiles to the model of an earlier configuration (a no-op edit such as
    ``link:coupler=1.0`` or ``payload=0``, or two variants that agree) would repeat it under
    another index, as the empty variant would: refused in one line. Models are compared compiled,
    by their MJCF (``config_id``) and by every numeric field of the MjModel, not by the text of
    the edits."""
    seen: dict = {}
    for k, mech in enumerate(configs):
        keys = (("mjcf", mech.config_id), ("model", _compiled_digest(mech.model)))
        j = next((seen[key] for key in keys if key in seen), None)
        if j is not None:
            edits = ", ".join(map(str, mech.perturbations)) or "none"
            other = "the nominal configuration 0" if j == 0 else f"configuration {j} ({', '.join(map(str, configs[j].perturbations))})"
            if auto:
                raise UserError(
                    f"structure.configurations = {wanted}: automatic variant {k} ({edits}) compiles to the same model as {other}; ask for fewer configurations or list structure.variants"
                )
            raise UserError(
                f"structure.variants: variant {k} ({edits}) compiles to the same model as {other}: it would repeat that configuration under another index; "
                "give it a perturbation that changes the model"
            )
        for key in keys:
            seen[key] = k


def _compiled_digest(model) -> bytes:
    """SHA-256 of every numeric field of a compiled MjModel (and its options), names included."""
    import numpy as np

    digest = hashlib.sha256()
    for owner, prefix in ((model, ""), (model.opt, "opt.")):
        for name in sorted(dir(owner)):
            if name.startswith("_"):
                continue
            try:
                value = getattr(owner, name)
            except Exception:  # noqa: BLE001  (a property MuJoCo does not implement for this model)
                continue
            if isinstance(value, np.ndarray | int | float | bytes) and not isinstance(value, bool):
                array = np.asarray(value)
                if array.dtype.kind in "biufcSV":
                    digest.update((prefix + name).encode())
                    digest.update(str(array.shape).encode() + array.dtype.str.encode())
                    digest.update(np.ascontiguousarray(array).tobytes())
    return digest.digest()


def fingerprint(scenario: Scenario, configs: list[Mechanism]) -> str:
    # the format's minor too: a partial file of an earlier minor has another layout (fewer channels)
    fmt = {"format": FORMAT_VERSION, "format_minor": FORMAT_MINOR}
    text = json.dumps({"scenario": scenario.to_json(), "configs": [c.config_id for c in configs], **fmt, "version": __version__})
    return hashlib.sha256(text.encode()).hexdigest()[:20]
