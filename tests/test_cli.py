"""Command-line manners shared by ``python -m companion`` and ``python -m sim``."""

import subprocess
import sys

import pytest


def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def _assert_one_line_error(result, *fragments):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


@pytest.fixture
def bad_scenarios(tmp_path):
    bad_key = tmp_path / "bad_key.yaml"
    bad_key.write_text("schema: scenario\nversion: 1\nduration_s: 1.0\nduration: 2.0\n")
    bad_yaml = tmp_path / "bad_yaml.yaml"
    bad_yaml.write_text("schema: scenario\nversion: 1\nfaults: [\n")
    return {"key": bad_key, "yaml": bad_yaml, "missing": tmp_path / "missing.yaml"}


@pytest.mark.parametrize("command", [("scenario",), ("sitl",), ("run", "--scenario")])
def test_sim_reports_a_bad_scenario_in_one_line_with_status_2(bad_scenarios, command):
    _assert_one_line_error(_run("sim", *command, str(bad_scenarios["key"])), "bad_key.yaml", "key 'duration'")
    _assert_one_line_error(_run("sim", *command, str(bad_scenarios["yaml"])), "bad_yaml.yaml", "not valid YAML")
    _assert_one_line_error(_run("sim", *command, str(bad_scenarios["missing"])), "missing.yaml")


def test_companion_reports_a_bad_vehicle_file_in_one_line_with_status_2(tmp_path):
    vehicle = tmp_path / "my_quad.yaml"
    vehicle.write_text("schema: vehicle\nversion: 1\nmass_kg: 1.0\n")
    _assert_one_line_error(_run("companion", "equilibrium", "1", "1", "1", "1", "--vehicle", str(vehicle)), "my_quad.yaml")
    _assert_one_line_error(_run("companion", "equilibrium", "1", "1", "1", "1", "--vehicle", str(tmp_path / "none.yaml")), "none.yaml")


def test_both_commands_take_the_same_logging_option():
    for prog in ("companion", "sim"):
        result = _run(prog, "--help")
        assert result.returncode == 0 and "-v, --verbose" in result.stdout and "debug logging (default: info)" in result.stdout, result.stdout


def test_companion_run_reports_a_bad_controller_or_solver_file_in_one_line_with_status_2(tmp_path):
    controller = tmp_path / "my_controller.yaml"
    controller.write_text("schema: controller\nversion: 1\nsampling_period_s: 0.005\nweigths: {}\n")
    _assert_one_line_error(_run("companion", "run", "--controller-config", str(controller), "--duration", "0"), "my_controller.yaml")
    _assert_one_line_error(_run("companion", "run", "--solver-config", str(tmp_path / "none.yaml"), "--duration", "0"), "none.yaml")
    _assert_one_line_error(_run("companion", "run", "--controller", "companion.run_command:fault_tolerant_controller",
                                "--solver-config", str(tmp_path / "none.yaml"), "--duration", "0"), "--controller")


def test_companion_run_flies_the_controller_file_it_is_given(tmp_path, monkeypatch):
    from pathlib import Path

    import yaml

    import companion
    import companion.run_command
    from companion.__main__ import main
    from companion.config import load_controller, load_vehicle

    settings = yaml.safe_load((Path(companion.__file__).parent / "defaults" / "controller.yaml").read_text())
    settings["disturbance"]["enabled"] = False
    path = tmp_path / "no_observer.yaml"
    path.write_text(yaml.safe_dump(settings))
    built = []
    monkeypatch.setattr(companion.run_command, "run_from_args", lambda args, factory: built.append(factory(load_vehicle())) or 0)
    assert main(["run", "--controller-config", str(path)]) == 0
    assert built[0].nmpc.controller == load_controller(path) != load_controller()
