"""The command line: help, data info, strict flag parsing, one-line errors with status 2."""

import json
import subprocess
import sys

import pytest

from znsac.cli import main, parse_field_value
from znsac.errors import ConfigError


def test_help_as_console_command():
    out = subprocess.run([sys.executable, "-m", "znsac.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "train" in out.stdout and "data" in out.stdout


def test_data_info_json(hopper_random, capsys):
    assert main(["data", "info", str(hopper_random), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["obs_dim"] == 11 and d["act_dim"] == 3 and d["mode"] == "qlearning"
    assert d["transitions"] <= 3000 and d["episodes"] >= 1
    assert d["terminals"] + d["timeouts"] >= d["episodes"]
    for key in ("transitions", "episodes", "obs_dim", "act_dim", "terminals", "timeouts", "mode"):
        assert key in d


def test_data_info_text_and_modes(hopper_random, capsys):
    assert main(["data", "info", str(hopper_random), "--mode", "stored"]) == 0
    assert "stored" in capsys.readouterr().out


@pytest.mark.parametrize("make_bad, message", [
    (lambda p: p.write_text("not hdf5"), "not an hdf5 file"),
    (lambda p: None, "no such file"),
])
def test_data_info_bad_file_exits_2_with_one_line(tmp_path, capsys, make_bad, message):
    path = tmp_path / "bad.hdf5"
    make_bad(path)
    assert main(["data", "info", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("znsac: error: ") and message in err[0].lower()


@pytest.mark.parametrize("name, text, value", [
    ("normalize_states", "false", False), ("normalize_states", "True", True), ("rho", "2.5", 2.5),
    ("rho", "auto", "auto"), ("steps", "1000", 1000), ("target_entropy", "none", None),
    ("target_entropy", "-3", -3.0), ("algo", "td3_bc", "td3_bc"), ("policy_freq", "2", 2),
])
def test_parse_field_value(name, text, value):
    assert parse_field_value(name, text) == value


def test_parse_field_value_errors():
    with pytest.raises(ConfigError, match="normalize_states"):
        parse_field_value("normalize_states", "False-ish")
    with pytest.raises(ConfigError, match="steps"):
        parse_field_value("steps", "1e3.5")


@pytest.mark.parametrize("argv, message", [
    (["--algo", "foo"], "algo: unknown algorithm"),
    (["--rho", "-1"], "rho: must be a finite number >= 0"),
    (["--rho", "nan"], "rho: must be a finite number >= 0"),
    (["--tau", "1.5"], "tau: must be in [0, 1]"),
    (["--gamma", "1.0"], "gamma: must be in [0, 1)"),
    (["--steps", "0"], "steps: must be an integer >= 1"),
    (["--eval-every", "-5"], "eval_every: must be an integer >= 0"),
])
def test_bad_parameters_exit_2(argv, message, capsys):
    assert main(["train", *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_notebook_parameters_checked_against_the_notebook():
    from znsac.cli import check_notebook_parameters, notebook_path

    declared = check_notebook_parameters(notebook_path("ablation"), ["rho", "steps", "seeds"])
    assert {"rho", "dataset", "algos", "steps", "seeds", "eval_every", "results_dir"} <= set(declared)
    with pytest.raises(ConfigError, match="rhoo: not a parameter of ablation.ipynb"):
        check_notebook_parameters(notebook_path("ablation"), ["rho", "rhoo"])
    with pytest.raises(ConfigError, match="notebook: 'ablaton' not found"):
        notebook_path("ablaton")


def test_data_make_with_an_unknown_arithmetic_exits_2_with_one_line(capsys):
    # refused before anything is made (tests/test_generate.py: the manifest entry is kept)
    assert main(["data", "make", "hopper-medium", "--arithmetic", "exact"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "arithmetic: must be one of native, portable, got 'exact'" in err
