"""``core.config``: TOML and JSON tables become dataclasses strictly, and ``core.errors``: every
refusal is one line that names the setting as the CLI spells it."""

from dataclasses import dataclass, field

import pytest

from hybridmech.core.config import from_table, load_toml
from hybridmech.core.errors import UserError


@dataclass
class Inner:
    rate_hz: float = 100.0
    names: tuple[str, ...] = ()


@dataclass
class Outer:
    episodes: int
    duration_s: float = 8.0
    pack: bool = False
    seed: int | None = None
    inner: Inner = field(default_factory=Inner)


def test_a_table_becomes_the_dataclass_with_its_types():
    got = from_table(Outer, {"episodes": 3, "duration_s": 2, "inner": {"rate_hz": 50, "names": ["a", "b"]}}, "t.toml")
    assert got == Outer(episodes=3, duration_s=2.0, inner=Inner(rate_hz=50.0, names=("a", "b")))
    assert isinstance(got.duration_s, float) and isinstance(got.inner.rate_hz, float)  # an integer where a float goes is the float


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"episodes": 1, "episodez": 2}, ["t.toml", "unknown key 'episodez'", "known keys are episodes, duration_s, pack, seed, inner"]),
        ({}, ["t.toml", "episodes is required"]),
        ({"episodes": "3"}, ["episodes must be a int, not '3'"]),
        ({"episodes": True}, ["episodes must be a int, not True"]),  # a bool is not a number here
        ({"episodes": 1, "pack": 1}, ["pack must be a bool, not 1"]),
        ({"episodes": 1, "seed": 1.5}, ["seed must be a int or none"]),
        ({"episodes": 1, "inner": 3}, ["[inner] must be a table"]),
        ({"episodes": 1, "inner": {"rate": 1}}, ["t.toml [inner]", "unknown key 'rate'"]),
        ([1, 2], ["t.toml: must be a table"]),
    ],
)
def test_every_mistake_is_one_line_that_names_it(table, words):
    with pytest.raises(UserError) as err:
        from_table(Outer, table, "t.toml")
    text = str(err.value)
    assert "\n" not in text and all(w in text for w in words), text


def test_a_file_that_is_not_toml_or_lacks_its_table(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("episodes = [\n")
    with pytest.raises(UserError, match=r"bad.toml: not valid TOML") as err:
        load_toml(bad, Outer)
    assert "\n" not in str(err.value)
    good = tmp_path / "good.toml"
    good.write_text("[run]\nepisodes = 2\n")
    assert load_toml(good, Outer, section="run").episodes == 2
    with pytest.raises(UserError, match=r"good.toml: no \[other\] table"):
        load_toml(good, Outer, section="other")


def test_a_message_names_settings_as_the_cli_spells_them():
    err = UserError("`duration_s` must be > 0, and `out` exists; `seed` is fine")
    assert err.for_cli({"duration_s": "--duration", "out": "--out"}) == "--duration must be > 0, and --out exists; seed is fine"
