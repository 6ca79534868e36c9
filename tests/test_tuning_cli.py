"""`quadjax tune` and `python -m tuning` end to end: the tuned gains file is accepted by `quadjax simulate`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tuning_helpers import write_tiny_toml

ROOT = Path(__file__).resolve().parent.parent


def test_cli_tune_then_simulate_the_tuned_gains(tmp_path, capsys):
    """`quadjax tune` writes a gains file that `quadjax simulate` accepts."""
    import tomllib

    from quadjax.cli import main

    config = write_tiny_toml(tmp_path / "tiny.toml", optimizer={"steps": 2})
    assert tomllib.loads(config.read_text())["parameters"]["gamma"]["bounds"] == [1.0, 500.0]
    assert main(["tune", str(config), "--out", str(tmp_path / "tuned"), "--no-report"]) == 0
    out = capsys.readouterr().out
    assert "step    2/2" in out and "tuned gains in" in out
    simulate = tmp_path / "sim.toml"
    simulate.write_text(
        f'scenario = "hover_d1"\n[controller]\ngains_file = "{tmp_path / "tuned" / "tuned_gains.toml"}"\n'
        '[integration]\nhorizon = 0.2\nsave_every = 10\n'  # test_fs_faults' simulate config: one compiled program
        '[metrics]\nmse_window = [0.1, 0.2]\nstep_window = [0.0, 0.2]\nsteady_state_window = [0.1, 0.2]\n')
    assert main(["simulate", str(simulate), "--out", str(tmp_path / "sim")]) == 0
    assert (tmp_path / "sim" / "metrics.csv").is_file()


def test_python_m_tuning_reports_bad_input(tmp_path):
    """`python -m tuning` validates first: an unknown gain is reported by name, exit status 2, nothing written."""
    config = tmp_path / "bad.toml"
    config.write_text('[controller]\npreset = "IAIBSMC"\n[parameters.kappa]\nbounds = [0.1, 1.0]\n'
                      '[seeds]\ntrain = [0, 1]\nvalidation = [2]\n')
    done = subprocess.run([sys.executable, "-m", "tuning", str(config), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2
    assert "parameters.kappa" in done.stderr and "unknown parameter" in done.stderr
    assert not (tmp_path / "out").exists()
