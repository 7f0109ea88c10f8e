"""--address auto and RAY_ADDRESS reach Ray (the cluster extra)."""

import os
import sys
import types

import pytest

from hybridmech.core.errors import UserError
from hybridmech.gen import runners
from tests.helpers.cli import assert_one_line_error, run_cli

pytest.importorskip("ray", reason="the cluster extra is not installed: pip install -e '.[cluster]'")


def test_ray_address_from_the_environment(tmp_path):
    env = {**os.environ, "RAY_ADDRESS": "127.0.0.1:1"}
    proc = run_cli("gen", "--backend", "ray", "--episodes", 1, "--out", tmp_path / "x.h5", env=env)
    assert_one_line_error(proc, "cannot reach a Ray cluster", "127.0.0.1:1")


def test_auto_finds_the_cluster_of_this_machine(monkeypatch):
    import ray._private.services as services

    def none_running(address):
        raise ConnectionError("Could not find any running Ray instance.")

    monkeypatch.setattr(services, "canonicalize_bootstrap_address_or_die", none_running)
    with pytest.raises(UserError, match="`address` auto: no Ray cluster runs on this machine; start one with 'ray start --head'"):
        runners.check_backend("ray", "auto")
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    with pytest.raises(UserError, match="no Ray cluster runs on this machine"):
        runners.check_backend("ray", None)
    monkeypatch.setattr(services, "canonicalize_bootstrap_address_or_die", lambda address: "127.0.0.1:1")
    with pytest.raises(UserError, match="cannot reach a Ray cluster"):  # found, then probed
        runners.check_backend("ray", "auto")


@pytest.mark.parametrize(
    "address,env,expected",
    [("auto", None, {"address": "auto"}), (None, "10.0.0.5:6379", {"address": "10.0.0.5:6379"}), (None, None, {"num_cpus": 3})],
)
def test_run_ray_connects_to_the_given_cluster(monkeypatch, address, env, expected):
    """A given cluster (flag or RAY_ADDRESS) is joined, not started: Ray refuses num_cpus then."""
    seen = {}
    fake = types.SimpleNamespace(
        is_initialized=lambda: False,
        init=lambda **options: seen.update(options),
        remote=lambda **_: lambda f: f,
        shutdown=lambda: None,
    )
    monkeypatch.setitem(sys.modules, "ray", fake)
    if env is None:
        monkeypatch.delenv("RAY_ADDRESS", raising=False)
    else:
        monkeypatch.setenv("RAY_ADDRESS", env)
    assert list(runners.run_ray([], None, workers=3, address=address)) == []
    assert {k: seen[k] for k in ("address", "num_cpus") if k in seen} == expected
