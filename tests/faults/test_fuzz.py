"""Issue 7.5: property-based fuzzing of perturbations, scenario files and command lines.

Every input either works or is refused with one line (a ``UserError`` whose message is a single
non-empty line; on the CLI: exit ≠ 0, one stderr line, no traceback). Nothing hangs: every
example runs under an alarm. Inputs are drawn from the real vocabulary (kinds, link, joint and
body names, scenario keys, options) mixed with wrong types, extremes and junk, so that most
examples get past the first check.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import signal
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from hybridmech.core.errors import UserError
from hybridmech.gen import generate
from hybridmech.sim import perturb, scenario
from hybridmech.sim.mechanism import build
from tests.helpers.faults import SCENARIOS, cli, toml_text

# CI: a fixed, modest set of examples. A longer campaign: HYBRIDMECH_FUZZ=500 (random, examples per test).
CAMPAIGN = int(os.environ.get("HYBRIDMECH_FUZZ", "0"))
SETTINGS = settings(
    max_examples=CAMPAIGN or 40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    derandomize=not CAMPAIGN,
    database=None,
)


class Hang(Exception):
    pass


@contextlib.contextmanager
def within(seconds: int):
    """Fail the example (instead of waiting forever) if it takes longer than ``seconds``."""

    def alarm(*_):
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def one_line(exc: UserError) -> None:
    """A message to show. (A name the user typed may hold a newline; the CLI prints every
    message on one line whatever it holds, which test_command_lines checks.)"""
    text = str(exc)
    assert text.strip() and "Traceback" not in text, repr(text)


# --- vocabulary ------------------------------------------------------------------------------

_BASE = build(dof=6)
LINKS = [link.name for link in _BASE.info.links]
JOINTS = [j.name for j in _BASE.joints]
BODIES = [_BASE.model.body(b).name for b in range(1, _BASE.model.nbody)]

junk = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12)
number = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-3, max_value=3),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 0.5, 1.02, 0.98, 2.5, 10.0, -1.0]),
    st.integers(-(10**20), 10**20),
)
number_text = st.one_of(
    number.map(lambda x: f"{x:g}" if isinstance(x, float) else str(x)),
    st.sampled_from(["nan", "inf", "-inf", "1e309", "0x10", "1_000", " 1.0 ", "", "--1", "1e", "١"]),
    junk,
)
value_text = st.one_of(
    number_text,
    number_text.map(lambda v: v + "m"),
    number_text.map(lambda v: v + "kg"),
    number_text.map(lambda v: "shift:" + v),
    st.tuples(number_text, number_text).map(lambda t: f"{t[0]}:{t[1]}"),
)
target = st.one_of(st.sampled_from(LINKS + JOINTS + BODIES + ["*", ""]), junk)
kind = st.one_of(st.sampled_from(perturb.KINDS), junk)
plausible = st.one_of(st.floats(0.3, 2.0), st.sampled_from([0.0, 1.0, 1e-6, 50.0, 1e6])).map(lambda x: f"{x:g}")
# a real kind on a name of the right sort with a plausible value …
sensible_perturbation = st.one_of(
    st.tuples(st.sampled_from(LINKS), plausible, st.sampled_from(["", "m"])).map(lambda t: f"link:{t[0]}={t[1]}{t[2]}"),
    st.tuples(st.sampled_from(JOINTS), plausible).map(lambda t: f"range:{t[0]}={t[1]}"),
    st.tuples(st.sampled_from(JOINTS), st.floats(-0.5, 0.5)).map(lambda t: f"range:{t[0]}=shift:{t[1]:g}"),
    st.tuples(st.sampled_from(JOINTS), st.floats(-3, 3), st.floats(-3, 3)).map(lambda t: f"range:{t[0]}={t[1]:g}:{t[2]:g}"),
    st.tuples(st.sampled_from(BODIES), plausible).map(lambda t: f"mass:{t[0]}={t[1]}"),
    plausible.map(lambda v: f"payload={v}"),
    st.tuples(st.sampled_from(["damping", "friction"]), st.sampled_from(JOINTS + ["*"]), plausible).map(lambda t: f"{t[0]}:{t[1]}={t[2]}"),
)
# … or anything at all
perturbation_text = st.one_of(
    sensible_perturbation,
    sensible_perturbation,
    st.tuples(kind, target, value_text).map(lambda t: f"{t[0]}:{t[1]}={t[2]}"),
    st.tuples(kind, value_text).map(lambda t: f"{t[0]}={t[1]}"),
    junk,
)


@SETTINGS
@given(st.lists(perturbation_text, min_size=1, max_size=3))
def test_perturbation_text(items):
    with within(30):
        try:
            mech = build(dof=6, perturbations=items)
        except UserError as exc:
            one_line(exc)
            event("refused")
            return
    event("built")
    assert math.isfinite(mech.model.body_mass.sum()) and all(math.isfinite(x) for x in mech.home)


toml_scalar = st.one_of(number.filter(lambda x: not isinstance(x, int) or abs(x) < 2**63), st.booleans(), junk, value_text)
toml_value = st.one_of(toml_scalar, st.lists(toml_scalar, max_size=3))


@SETTINGS
@given(
    st.dictionaries(
        st.one_of(st.sampled_from(perturb.KINDS), junk),
        st.one_of(toml_value, st.dictionaries(st.one_of(target, junk), toml_value, max_size=3)),
        max_size=4,
    )
)
def test_perturbation_files(table):
    with tempfile.TemporaryDirectory() as folder, within(30):
        path = Path(folder) / "p.toml"
        path.write_text(toml_text(table))
        try:
            build(dof=6, perturbations=[str(path)])
        except UserError as exc:
            one_line(exc)


# --- scenario files: right keys with good, extreme and wrong values, plus unknown keys -------

SECTIONS = {
    f.name: list(type(getattr(scenario.Scenario(), f.name)).__dataclass_fields__)
    for f in dataclasses.fields(scenario.Scenario)
    if dataclasses.is_dataclass(getattr(scenario.Scenario(), f.name))
}
TOP = [f for f in scenario.Scenario.__dataclass_fields__ if f not in SECTIONS]
GOOD = {
    "episodes": st.integers(1, 3),
    "duration_s": st.sampled_from([0.2, 0.5, 1.0]),
    "chunk_episodes": st.integers(1, 2),
    "seed": st.integers(0, 2**70),
    "configurations": st.integers(1, 3),
    "variants": st.just("auto") | st.lists(st.lists(perturbation_text, min_size=1, max_size=2), min_size=2, max_size=3),
    "name": junk,
    "description": junk,
    "families": st.lists(st.sampled_from(scenario.MOTION_FAMILIES + ("spiral",)), min_size=1, max_size=3),
    "range_fraction": st.floats(0.05, 1.0),
    "max_velocity": st.floats(0.01, 5),
    "max_acceleration": st.floats(0.01, 20),
    "ramp_s": st.sampled_from([0.0, 0.05, 0.1]),
    "bandwidth_hz": st.floats(0.1, 40),
    "damping_ratio": st.floats(0, 3),
    "feedforward": st.sampled_from(scenario.FEEDFORWARD + ("pid",)),
    "feedforward_period_cycles": st.integers(1, 50),
    "cycle_s": st.sampled_from([0.0005, 0.001, 0.002, 0.005]),
    "substeps": st.integers(1, 4),
    "latency_cycles": st.integers(0, 4),
    "jitter_std_s": st.sampled_from([0.0, 1e-5, 2e-5, 1e-4]),
    "drop_probability": st.floats(0, 0.99),
    "encoder_resolution_deg": st.sampled_from([0.0, 0.01, 1.0]),
    "velocity_window_cycles": st.integers(1, 20),
    "torque_noise_std": st.floats(0, 1),
    "torque_resolution": st.sampled_from([0.0, 0.05, 1.0]),
    "max_loop_gap": st.sampled_from([1e-6, 1e-4, 1.0]),
    "max_speed": st.sampled_from([1.0, 50.0, 1e6]),
}


@st.composite
def scenario_table(draw):
    """Good values for a random subset of the keys; then, half the time, one key given a
    wrong-typed, extreme or junk value; now and then an unknown key or a section that is not
    a table."""
    table = {}
    for key in draw(st.lists(st.sampled_from(TOP), unique=True, max_size=len(TOP))):
        table[key] = draw(GOOD.get(key, toml_scalar))
    for section in draw(st.lists(st.sampled_from(list(SECTIONS)), unique=True, max_size=len(SECTIONS))):
        keys = draw(st.lists(st.sampled_from(SECTIONS[section]), unique=True, max_size=len(SECTIONS[section])))
        table[section] = {key: draw(GOOD.get(key, toml_scalar)) for key in keys}
    table.setdefault("duration_s", draw(GOOD["duration_s"]))
    table.setdefault("episodes", draw(GOOD["episodes"]))
    for section, key in (("motion", "ramp_s"), ("structure", "configurations")):  # the defaults (1 s, 5) are too big here
        table.setdefault(section, {}).setdefault(key, draw(GOOD[key]))
    if draw(st.booleans()):
        section = draw(st.sampled_from(["", *SECTIONS]))
        key = draw(st.sampled_from(TOP if not section else SECTIONS[section]))
        (table.setdefault(section, {}) if section else table)[key] = draw(toml_value)
    if draw(st.integers(0, 9)) == 0:
        section = draw(st.sampled_from(["", *SECTIONS]))
        (table.setdefault(section, {}) if section else table)[draw(st.sampled_from(["episode", "latency_cycle", "bandwith_hz", "x"]))] = 1
    if draw(st.integers(0, 14)) == 0:
        table[draw(st.sampled_from(list(SECTIONS)))] = draw(toml_scalar)
    return table


def small_enough(s: scenario.Scenario) -> bool:
    return s.episodes * s.cycles * s.fieldbus.substeps <= 6000 and s.structure.configurations <= 3


@settings(SETTINGS, max_examples=CAMPAIGN or 50)
@given(scenario_table(), st.sampled_from([6, 8]))
def test_scenario_files(table, dof):
    """Load every drawn file; run the ones small enough (a few thousand steps) to the end."""
    with tempfile.TemporaryDirectory() as folder, within(60):
        path = Path(folder) / "s.toml"
        path.write_text(toml_text(table))
        try:
            loaded = scenario.load(path)
            event("loaded")
            if small_enough(loaded):
                summary = generate(dof=dof, model=None, scenario=loaded, out=Path(folder) / "d.h5", workers=1)
                assert summary.episodes + summary.diverged == loaded.episodes
                event("generated")
        except UserError as exc:
            one_line(exc)
            event(f"refused: {str(exc).partition(': ')[2][:40]}")


@SETTINGS
@given(st.binary(max_size=200) | junk.map(str.encode))
def test_scenario_files_that_are_not_toml(blob):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "s.toml"
        path.write_bytes(blob)
        try:
            scenario.load(path)  # b"" or a comment is the default scenario
        except UserError as exc:
            one_line(exc)


# --- command lines ---------------------------------------------------------------------------

SMALL = toml_text({**SCENARIOS["small"], "episodes": 2})


def option(name, values):
    return st.tuples(st.just(name), st.one_of(st.sampled_from(values), st.sampled_from(values), st.sampled_from(values), junk))


GEN_OPTIONS = st.lists(
    st.one_of(
        option("--dof", ["5", "6", "7", "10", "11", "-1", "6.0", ""]),
        option("--episodes", ["-1", "0", "1", "2", "1e3", "x"]),
        option("--duration", ["0", "-1", "0.5", "1", "nan", "inf", "1e-9", "abc"]),
        option("--seed", ["-1", "0", "3", str(2**70), "x"]),
        option("--workers", ["0", "-3", "1", "2", "999", "x"]),
        option("--scenario", ["S", "nope", "missing.toml", "OUT", "."]),  # not "default": 64 episodes of 8 s
        option("--backend", ["local", "foo", ""]),
        option("--address", ["", "localhost:1", "nohost", "a:b"]),
        option("--mjcf", ["missing.xml", "BAD_XML", "."]),
        option("--out", ["OUT", "sub/x.h5", "missing/x.h5", ".", "x.txt"]),
        st.tuples(st.sampled_from(["--bogus", "-x", "--", "--debug"]), st.just("")),
    ),
    max_size=6,
)


def _fill(args, folder: Path):
    table = {"S": str(folder / "s.toml"), "OUT": str(folder / "out.h5"), "BAD_XML": str(folder / "bad.xml")}
    return [table.get(a, a) for a in args if a != ""]


@settings(SETTINGS, max_examples=CAMPAIGN or 60)
@given(
    st.one_of(
        st.tuples(st.just(["gen", "--scenario", "S", "--out", "OUT"]), GEN_OPTIONS),
        st.tuples(st.sampled_from([["info"], ["verify"], ["render"], ["model", "show"], ["nope"], []]), GEN_OPTIONS),
        st.tuples(
            st.just(["model", "show"]), st.lists(option("--perturb", ["link:coupler=1.05", "payload=-1", "range:elbow_p=0.4:-0.2"]), max_size=2)
        ),
        st.tuples(
            st.sampled_from([["info"], ["verify"]]), st.lists(st.tuples(st.sampled_from(["OUT", "S", ".", "missing.h5"]), st.just("")), max_size=2)
        ),
    )
)
def test_command_lines(head_and_options):
    head, options = head_and_options
    args = head + [x for pair in options for x in pair]
    with tempfile.TemporaryDirectory() as name, within(120):
        folder = Path(name)
        (folder / "s.toml").write_text(SMALL)
        (folder / "bad.xml").write_text("<mujoco><worldbody><body><joint type='hinge'/>")
        (folder / "sub").mkdir()
        argv = _fill(args, folder)
        with contextlib.chdir(folder):
            proc = cli(*argv)
    assert "Traceback" not in proc.stderr + proc.stdout, (argv, proc.stderr)
    event(f"exit {proc.returncode}")
    if proc.returncode != 0:
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        if not argv:
            assert proc.returncode == 2 and not lines  # no command: the help, on stdout
            return
        assert len(lines) == 1 and lines[0].startswith("hybridmech: error: "), (argv, proc.stderr)
