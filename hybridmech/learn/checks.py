"""What training and evaluation refuse in their data before any work starts: a damaged value
(checksums), a held-out configuration no file has, an episode that two files share.

``sources`` are ``windows.Source`` and ``spec`` a ``windows.WindowSpec`` (not imported:
``windows`` builds its files through these checks)."""

from __future__ import annotations

import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.data.reader import bulk_reader


def check_data(sources: list, spec) -> None:
    """Every episode of the channels a window is made of (``q, qd, tau, q_exact``; ``q_ref`` on
    the commanded track) against its CRC-32, before any work starts: a damaged value is refused
    in one line naming the file, the channel and the episode, in whichever split it lies. Each
    block is checked once per process (``reader.Bulk.check``): after the normalizer has read the
    training episodes this reads the others once, and the loaders read any block again
    unchecked."""
    names = ("q", "qd", "tau", "q_exact") + (("q_ref",) if spec.track == "commanded" else ())  # windows.COMMANDED_INPUT
    for src in sources:
        reader = bulk_reader(src.path, src.identity or None)
        for row in np.flatnonzero(src.episode_length > 0):
            for name in names:
                if name in reader:
                    reader.check(name, int(row))


def check_holdout(sources: list, spec) -> None:
    """A one-line UserError for a held-out configuration that no given file has (it would hold
    out nothing, without a word). With several files a configuration index is each file's own."""
    for k in spec.holdout_configs:
        if all(k >= len(src.config_mjcf) for src in sources):
            counts = ", ".join(f"{src.path} has {len(src.config_mjcf)} configurations (0…{len(src.config_mjcf) - 1})" for src in sources)
            raise UserError(
                f"`holdout_configs` {k} is out of range: it would hold out nothing; {counts}; hold out one of those (hybridmech info DATA lists them)"
            )


def episode_identities(src) -> list[tuple[int, str]]:
    """Per episode row, what makes the episode what it is: its seed stream (``/episodes/seed``)
    and the compiled model of its configuration (``/configs/<k>`` ``config_id``). Two rows with
    the same identity hold the same motion on the same structure."""
    if src.episode_seed is None:
        return []
    return [
        (int(seed), src.config_id[int(c)] if int(c) < len(src.config_id) else str(int(c)))
        for seed, c in zip(src.episode_seed, src.episode_config, strict=True)
    ]


def split_of(src, row: int, spec) -> str:
    if src.episode_length[row] == 0:
        return "none"
    if int(src.episode_config[row]) in spec.holdout_configs:
        return "ood"
    return next((name for name in ("train", "val", "test") if src.splits[name][row]), "none")


def check_distinct_episodes(sources: list, spec, use: str = "train") -> None:
    """Several files must not share an episode (files generated from the same seed do: episode i
    has the stream ``SeedSequence([seed, i])`` whatever the episode count, while the 8:1:1 split
    permutation depends on it, so one file's training episode is another's test episode). Any
    episode that occurs in two given files is refused in one line that says where it lands in
    each: in different splits a model would be validated or tested on what it trained on, in the
    same split it would count twice. The choice is to refuse, not to drop one copy: which copy is
    "right" is the user's decision, and a silent de-duplication would change the splits."""
    seen: dict[tuple[int, str], tuple[int, int]] = {}
    shared = []  # (file, row, earlier file, its row) of every episode given twice
    for k, src in enumerate(sources):
        for row, identity in enumerate(episode_identities(src)):
            if src.episode_length[row] == 0:
                continue
            if identity in seen and seen[identity][0] != k:
                shared.append((k, row, *seen[identity]))
            seen.setdefault(identity, (k, row))
    if not shared:
        return
    splits = [(split_of(sources[k], row, spec), split_of(sources[j], other, spec)) for k, row, j, other in shared]
    crossing = [i for i, (x, y) in enumerate(splits) if x != y]
    k, row, j, other = shared[(crossing or [0])[0]]
    here, there = splits[(crossing or [0])[0]]
    how = (
        f"in the {there} split there and the {here} split here: a model would be validated or tested on what it trained on"
        if here != there
        else f"in the {here} split of both: it would count twice"
    )
    raise UserError(
        f"{sources[k].path}: episode row {row} is episode row {other} of {sources[j].path} (the same seed stream and configuration: the files were generated "
        f"from the same seed; {len(shared)} episodes are shared, {len(crossing)} of them across splits), {how}; {use} on one of them, or generate the other with another `seed`"
    )
