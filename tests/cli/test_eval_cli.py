"""eval as a user meets it: its tables keep their units, its device default is train's."""

from tests.helpers.cli import run_cli


def test_eval_tables_keep_their_units(dof6, tmp_path):
    run = tmp_path / "run"
    trained = run_cli("train", dof6, "--model", "constant-velocity", "--logger", "none", "--out", run)
    assert trained.returncode == 0, trained.stderr
    proc = run_cli("eval", run)  # no --device: auto, as train
    assert proc.returncode == 0, proc.stderr
    for header in ("position RMSE [mm]", "angle RMSE [deg]"):
        assert header in proc.stdout
    assert proc.stderr == ""  # under a pipe: no progress, no blank line
