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
    for mech in out:  # the stored models say which physics step ran, not the file's own timestep
        mech.set_timestep(scenario.fieldbus.cycle_s / scenario.fieldbus.substeps)
    return out


def fingerprint(scenario: Scenario, configs: list[Mechanism]) -> str:
    # the format's minor too: a partial file of an earlier minor has another layout (fewer channels)
    fmt = {"format": FORMAT_VERSION, "format_minor": FORMAT_MINOR}
    text = json.dumps({"scenario": scenario.to_json(), "configs": [c.config_id for c in configs], **fmt, "version": __version__})
    return hashlib.sha256(text.encode()).hexdigest()[:20]
