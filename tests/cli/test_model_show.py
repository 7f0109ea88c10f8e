import pytest

from tests.helpers.cli import assert_one_line_error, run_cli


def test_help_everywhere_and_version():
    assert run_cli("--help").returncode == 0
    assert run_cli("model", "show", "--help").returncode == 0
    out = run_cli("--version")
    assert out.returncode == 0 and "hybridmech" in out.stdout


def test_model_show_prints_tables_and_writes_outputs(tmp_path):
    xml, png = tmp_path / "m.xml", tmp_path / "m.png"
    proc = run_cli("model", "show", "--dof", "8", "--perturb", "link:coupler=1.05", "--perturb", "range:elbow_p=0.5", "--xml", xml, "--png", png)
    assert proc.returncode == 0, proc.stderr
    for word in ["elbow_p", "passive", "four_bar", "mobility: 4", "loop gap", "coupler", "0.5250"]:
        assert word in proc.stdout
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(xml))  # the written MJCF stands alone
    assert model.jnt_range[model.joint("elbow_p").id][1] == pytest.approx(0.7)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    "args,words",
    [
        (["--dof", "5"], ["--dof 5", "6, 7, 8, 9, 10"]),
        (["--dof", "11"], ["--dof 11"]),
        (["--perturb", "link:nope=1.1"], ["unknown link"]),
        (["--perturb", "range:nope=0.5"], ["unknown joint"]),
        (["--perturb", "range:elbow_p=0.4:-0.2"], ["low", "high"]),
        (["--perturb", "link:coupler=3"], ["coupler", "cannot close"]),
        (["--mjcf", "does/not/exist.xml"], ["no such"]),
        (["--png", "/nonexistent/x.png"], ["--png", "does not exist"]),
        (["--xml", "/"], ["--xml", "is a folder"]),
        (["--png", "x.jpg"], ["*.png"]),
        (["--perturb", "payload=1e12"], ["cannot hold", "over 100×"]),
    ],
)
def test_bad_input_is_one_line(args, words):
    assert_one_line_error(run_cli("model", "show", *args), *words)


def test_malformed_mjcf(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><joint type='hinge'/>")
    assert_one_line_error(run_cli("model", "show", "--mjcf", bad), "bad.xml", "not a valid MJCF")


def test_debug_shows_the_traceback():
    proc = run_cli("--debug", "model", "show", "--dof", "11")
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_jaco_from_dm_control(jaco_xml):
    proc = run_cli("model", "show", "--mjcf", jaco_xml)
    assert proc.returncode == 0, proc.stderr
    assert "joint_6" in proc.stdout and "mobility: 6" in proc.stdout


def test_model_is_the_former_name_of_mjcf(jaco_xml):
    """``--model PATH`` still works, with a one-line notice once the command has succeeded; a
    failing command keeps its one-line error, and the MJCF given twice is refused."""
    proc = run_cli("model", "show", "--model", jaco_xml)
    assert proc.returncode == 0 and "mobility: 6" in proc.stdout, proc.stderr
    assert proc.stderr.strip() == "hybridmech: note: --model PATH.xml is now --mjcf PATH.xml (--model names a predictor)"
    assert_one_line_error(run_cli("model", "show", "--model", "does/not/exist.xml"), "no such")
    assert_one_line_error(run_cli("model", "show", "--model", jaco_xml, "--mjcf", jaco_xml), "--mjcf PATH.xml", "former name")
    assert "--mjcf" in run_cli("gen", "--help").stdout and "--model" not in run_cli("gen", "--help").stdout


def test_model_show_keeps_the_units_in_its_headers(tmp_path):
    proc = run_cli("model", "show", "--dof", "6")
    assert proc.returncode == 0, proc.stderr
    assert "length [m]" in proc.stdout
    assert "[m]" in proc.stdout and "[bold]" not in proc.stdout
