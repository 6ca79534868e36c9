"""The command line on bad input: exit code 2, one line ``quadjax: error: ...`` naming the key, no traceback.

The cases call ``quadjax.cli.main`` in this process (what ``python -m quadjax`` runs after it
sets up the devices and the compilation cache), with the working directory and the streams of a
real invocation; ``test_the_program_itself_reports_one_line`` starts a real ``python -m quadjax``
(about 2-3 s: Python plus the jax import) on one of them, so that the program's own entry point
is checked too. The wider range of bad configs is covered by ``test_config.py``. No case here runs
a simulation: every one must fail during validation.
"""

from __future__ import annotations

import os
import subprocess
import sys
from types import SimpleNamespace

import pytest

from quadjax import cli
from quadjax.config import CONFIG_DIR, load_preset, write_gains_file

HOVER_TEXT = (CONFIG_DIR / "simulate" / "iaibsmc_hover_d6.toml").read_text()


def hover_with(old: str, new: str) -> str:
    """The shipped hover config with one line changed (the change must apply)."""
    assert HOVER_TEXT.count(old) == 1, old
    return HOVER_TEXT.replace(old, new)


def run_program(*args, cwd):
    """``python -m quadjax ARGS`` in a new process."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONWARNINGS="ignore")
    return subprocess.run(
        [sys.executable, "-m", "quadjax", *map(str, args)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=120,
    )


@pytest.fixture
def run_cli(monkeypatch, capsys):
    """``run_cli(*args, cwd=...)``: ``cli.main(args)`` run from ``cwd`` in this process, as
    (returncode, stdout, stderr) like ``subprocess.run`` gives them."""

    def run(*args, cwd):
        monkeypatch.chdir(cwd)
        capsys.readouterr()
        code = cli.main([str(a) for a in args])
        out, err = capsys.readouterr()
        return SimpleNamespace(returncode=code, stdout=out, stderr=err)

    return run


def assert_one_line_error(result, *fragments):
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("quadjax: error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    assert result.stdout == ""  # nothing ran, so nothing was reported


BAD_CONFIGS = {
    "unknown option choice": (
        hover_with('k_estimate = "measured"', 'k_estimate = "foo"'), "options.k_estimate", "measured, oracle",
    ),
    "dt zero": (hover_with("dt = 0.001", "dt = 0.0"), "integration.dt", "> 0"),
    "window outside the horizon": (
        hover_with("mse_window = [20.0, 30.0]", "mse_window = [20.0, 50.0]"), "metrics.mse_window", "horizon",
    ),
    "unknown key": (hover_with("filter_damping = 0.9", "filter_damping = 0.9\nrotor_limit = true"), "options.rotor_limit", "allowed keys"),
}


@pytest.mark.parametrize("case", list(BAD_CONFIGS))
def test_simulate_bad_config(case, tmp_path, run_cli):
    text, *fragments = BAD_CONFIGS[case]
    (tmp_path / "bad.toml").write_text(text)
    result = run_cli("simulate", "bad.toml", "--out", "out", cwd=tmp_path)
    assert_one_line_error(result, *fragments)
    assert not (tmp_path / "out").exists()


def test_the_program_itself_reports_one_line(tmp_path):
    """The same as ``test_simulate_bad_config[unknown key]`` through ``python -m quadjax``."""
    text, *fragments = BAD_CONFIGS["unknown key"]
    (tmp_path / "bad.toml").write_text(text)
    assert_one_line_error(run_program("simulate", "bad.toml", "--out", "out", cwd=tmp_path), *fragments)
    assert not (tmp_path / "out").exists()


def test_simulate_missing_file(tmp_path, run_cli):
    assert_one_line_error(run_cli("simulate", "missing.toml", cwd=tmp_path), "missing.toml", "does not exist")


def test_simulate_invalid_toml(tmp_path, run_cli):
    (tmp_path / "broken.toml").write_text(HOVER_TEXT.replace("[integration]", "[integration", 1))
    assert_one_line_error(run_cli("simulate", "broken.toml", cwd=tmp_path), "broken.toml", "not valid TOML")


def test_reproduce_zero_seeds(tmp_path, run_cli):
    assert_one_line_error(run_cli("reproduce", "--out", "out", "--seeds", "0", cwd=tmp_path), "--seeds", ">= 1")
    assert not (tmp_path / "out").exists()


def test_reproduce_missing_gains_file(tmp_path, run_cli):
    result = run_cli("reproduce", "--out", "out", "--gains", "missing.toml", cwd=tmp_path)
    assert_one_line_error(result, "--gains", "missing.toml", "does not exist")
    assert not (tmp_path / "out").exists()


# In-process (no new interpreter): a gains file that exists but is malformed must also be
# rejected before the first batch compiles, not after some experiments have run.
def test_reproduce_bad_gains_content_rejected_before_running(tmp_path, monkeypatch, capsys):
    import quadjax.paper

    def forbidden(*args, **kwargs):
        raise AssertionError("a simulation started before the --gains file was validated")

    monkeypatch.setattr(quadjax.paper, "simulate_batch", forbidden)
    bad = tmp_path / "tuned.toml"
    write_gains_file(bad, load_preset("IAIBSMC", "hover"))
    lines = ["c_i = -1.0" if line.startswith("c_i = ") else line for line in bad.read_text().splitlines()]
    assert "c_i = -1.0" in lines
    bad.write_text("\n".join(lines) + "\n")
    code = cli.main(["reproduce", "--out", str(tmp_path / "out"), "--seeds", "1", "--gains", str(bad)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("quadjax: error: ") and err.count("\n") == 1
    assert "tuned.toml" in err and "gains.c_i" in err and "> 0" in err
