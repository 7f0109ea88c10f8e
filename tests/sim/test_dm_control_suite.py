"""Every model of dm_control's suite through ``hybridmech gen --mjcf``: the hinge/slide ones
give a dataset that ``verify`` passes (labels at the sample, one mj_step cycle from each sampled
frame lands on the next), the others are refused in one line naming what is unsupported. The
list is dm_control's suite folder itself, as dm_control's own tests build theirs."""

from importlib import resources
from pathlib import Path

import pytest

from tests.helpers.cli import assert_one_line_error, run_cli

SUITE = Path(str(resources.files("dm_control") / "suite"))
MODELS = sorted(p.stem for p in SUITE.glob("*.xml"))
# the hinge/slide models of the suite: these must generate, not be refused (manipulator's fingers
# are tied by a tendon equality the controller cannot drive: refused, naming it)
HINGE_SLIDE = {"acrobot", "cartpole", "cheetah", "finger", "hopper", "pendulum", "point_mass", "reacher", "swimmer", "walker"}


def test_the_suite_list_is_read_from_dm_control():
    assert set(MODELS) >= HINGE_SLIDE


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_suite_model_generates_and_verifies_or_is_refused(tmp_path, name):
    out = tmp_path / f"{name}.h5"
    proc = run_cli("gen", "--mjcf", SUITE / f"{name}.xml", "--episodes", 2, "--duration", 1.2, "--workers", 1, "--out", out, cwd=tmp_path)
    assert "Traceback" not in proc.stderr, proc.stderr
    if proc.returncode:
        assert name not in HINGE_SLIDE, proc.stderr
        assert_one_line_error(proc)
        assert any(word in proc.stderr for word in ("free joint", "ball joint", "no joints", "equality")), proc.stderr
        assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing left behind
        return
    checked = run_cli("verify", out, "--episodes", 2, "--frames", 20, cwd=tmp_path)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "all checks passed" in checked.stdout
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
