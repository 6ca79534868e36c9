"""Filesystem faults are errors, not tracebacks (issue 12, item 5), and rankings skip diverged points (item 6).

- ``--out`` under a file: exit status 2 and one line, before anything compiles, for every job;
- a disk that fills up (``quadjax.io``'s writer made to fail with ENOSPC for chosen files, after
  writing half of them as a real full disk does): exit status 74 and one line naming the path
  and the errno, no temporary file left, what was finished kept, and the job completes on
  ``--resume`` (or, for simulate, on a rerun) once space is free;
- ``best.csv`` and ``best_gains_*.toml`` never rank a diverged point where a healthy one exists,
  and say so where none does.
"""

from __future__ import annotations

import errno
import fnmatch
import math
import os
from pathlib import Path

import numpy as np
import pytest

from quadjax import cli, engine
from quadjax import io as qio
from quadjax.sweep import parse_sweep, write_results
from test_engine import CONFIG as ENGINE_TEMPLATE
from test_montecarlo import study_table, write_toml as write_study_toml
from test_sweep import edit, read_csv, vary, write_toml
from tuning_helpers import write_tiny_toml

ENGINE_CONFIG = ENGINE_TEMPLATE.format(budget=0.25)  # test_engine's sweep: 10 rollouts in chunks of 4
SIMULATE_CONFIG = """\
scenario = "hover_d6"
[controller]
preset = "IAIBSMC"
[integration]
horizon = 0.2
save_every = 10
[metrics]
mse_window = [0.1, 0.2]
step_window = [0.0, 0.2]
steady_state_window = [0.1, 0.2]
"""


class FullDisk:
    """Makes ``quadjax.io``'s writes fail with ENOSPC for file names matching ``names`` (glob patterns)."""

    def __init__(self, monkeypatch):
        self.names, self.failed = (), []
        real = qio._write_file

        def write(path, data):
            name = Path(path).name[1:].rsplit(".", 2)[0]  # ".NAME.PID.tmp" -> NAME
            if any(fnmatch.fnmatch(name, pattern) for pattern in self.names):
                with open(path, "wb") as f:
                    f.write(data[: len(data) // 2])
                self.failed.append(name)
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            real(path, data)

        monkeypatch.setattr(qio, "_write_file", write)

    def fill(self, *names):
        self.names = names
        return self

    def free(self):
        self.names = ()


@pytest.fixture
def disk(monkeypatch):
    return FullDisk(monkeypatch)


def leftovers(out: Path) -> list:
    return [p for p in out.rglob("*") if p.name.endswith(".tmp")]


def one_line(err: str, prefix: str, *fragments) -> str:
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(prefix), err
    assert all(f in lines[0] for f in fragments), (fragments, lines[0])
    return lines[0]


def forbid(monkeypatch, module, name):
    def forbidden(*args, **kwargs):
        raise AssertionError(f"{name} ran: the output folder must be checked before anything compiles")

    monkeypatch.setattr(module, name, forbidden)


# --- --out under a file: a config error, before anything compiles -------------------------------------


@pytest.fixture
def blocker(tmp_path) -> Path:
    path = tmp_path / "passwd"
    path.write_text("root:x:0:0\n")
    return path


def test_simulate_out_under_a_file(tmp_path, blocker, capsys, monkeypatch):
    import quadjax.simulate

    forbid(monkeypatch, quadjax.simulate, "simulate_batch")
    (tmp_path / "sim.toml").write_text(SIMULATE_CONFIG)
    assert cli.main(["simulate", str(tmp_path / "sim.toml"), "--out", str(blocker / "x")]) == 2
    captured = capsys.readouterr()
    one_line(captured.err, "quadjax: error: output folder", str(blocker / "x"), "cannot be created", "ENOTDIR")
    assert captured.out == ""


def test_tune_out_under_a_file(tmp_path, blocker, capsys, monkeypatch):
    import tuning.job

    forbid(monkeypatch, tuning.job, "Problem")
    config = write_tiny_toml(tmp_path / "tiny.toml")
    assert cli.main(["tune", str(config), "--out", str(blocker / "x")]) == 2
    one_line(capsys.readouterr().err, "quadjax: error: output folder", str(blocker / "x"), "cannot be created")


def test_reproduce_out_under_a_file(blocker, capsys, monkeypatch):
    import quadjax.paper

    forbid(monkeypatch, quadjax.paper, "run_scenarios")
    assert cli.main(["reproduce", "--out", str(blocker / "x"), "--seeds", "1"]) == 2
    one_line(capsys.readouterr().err, "quadjax: error: output folder", "cannot be created")


@pytest.mark.parametrize("command", ["sweep", "montecarlo"])
def test_engine_jobs_out_under_a_file(command, tmp_path, blocker, capsys, monkeypatch):
    forbid(monkeypatch, engine, "simulate_rollouts")
    config = tmp_path / "job.toml"
    if command == "sweep":
        config.write_text(ENGINE_CONFIG)
    else:
        write_study_toml(config, study_table())
    assert cli.main([command, str(config), "--out", str(blocker / "x"), "--quiet"]) == 2
    one_line(capsys.readouterr().err, "quadjax: error: output folder", "cannot be created")


# --- a full disk: exit 74, one line, nothing half-written, and the job completes afterwards ---------------


def test_simulate_on_a_full_disk_then_rerun(tmp_path, disk, capsys):
    config = tmp_path / "sim.toml"
    config.write_text(SIMULATE_CONFIG)
    out = tmp_path / "out"
    disk.fill("trajectory.csv")
    assert cli.main(["simulate", str(config), "--out", str(out)]) == 74
    captured = capsys.readouterr()
    one_line(captured.err, "quadjax: filesystem error: cannot write", str(out / "trajectory.csv"), "ENOSPC", "run the same command again")
    assert disk.failed == ["trajectory.csv"] and leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv"]  # what was finished is kept
    disk.free()
    assert cli.main(["simulate", str(config), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv", "trajectory.csv", "trajectory.png"]
    assert leftovers(out) == []


@pytest.fixture(scope="module")
def sweep_reference(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep_reference")
    config = folder / "engine.toml"
    config.write_text(ENGINE_CONFIG)
    assert cli.main(["sweep", str(config), "--out", str(folder / "out"), "--quiet"]) == 0
    return config, folder / "out"


@pytest.mark.parametrize("full", ["chunk_000001.npz", "manifest.json", "aggregate.csv", "best.csv", "best_gains_*.toml", "slice_*.png"])
def test_sweep_on_a_full_disk_then_resume(full, sweep_reference, tmp_path, disk, capsys):
    config, ref_out = sweep_reference
    out = tmp_path / "out"
    disk.fill(full)
    code = cli.main(["sweep", str(config), "--out", str(out), "--quiet"])
    captured = capsys.readouterr()
    assert code == 74, captured.err
    line = one_line(captured.err, "quadjax: filesystem error: cannot write", str(out), "ENOSPC")
    assert disk.failed and leftovers(out) == []
    disk.free()
    if full == "manifest.json":  # nothing ran: the folder holds no job yet, so a plain rerun starts it
        assert list(out.iterdir()) == []
        args = []
    else:
        assert f"quadjax sweep {config} --out {out} --resume" in line
        assert (out / "chunks" / "chunk_000000.npz").is_file()  # finished chunks are kept
        args = ["--resume"]
    assert cli.main(["sweep", str(config), "--out", str(out), "--quiet", *args]) == 0
    capsys.readouterr()
    for name in sorted(p.name for p in ref_out.iterdir() if p.is_file()):
        assert (out / name).read_bytes() == (ref_out / name).read_bytes(), name
    assert leftovers(out) == []


def test_montecarlo_on_a_full_disk_then_resume(tmp_path, disk, capsys):
    config = write_study_toml(tmp_path / "study.toml", study_table())
    out = tmp_path / "out"
    disk.fill("summary.md")
    assert cli.main(["montecarlo", str(config), "--out", str(out), "--quiet"]) == 74
    line = one_line(capsys.readouterr().err, "quadjax: filesystem error: cannot write", str(out / "summary.md"), "ENOSPC")
    assert f"--out {out} --resume" in line and leftovers(out) == [] and not (out / "summary.md").exists()
    first = (out / "trials.csv").read_bytes()
    disk.free()
    assert cli.main(["montecarlo", str(config), "--out", str(out), "--quiet", "--resume"]) == 0
    assert "| IAIBSMC |" in capsys.readouterr().out
    assert (out / "summary.md").is_file() and (out / "trials.csv").read_bytes() == first and leftovers(out) == []


@pytest.fixture
def cheap_problem(monkeypatch):
    """``tuning.job.Problem`` with a quadratic loss instead of rollouts: the tune test is about files, not physics."""
    import jax.numpy as jnp

    import tuning.job

    class Cheap(tuning.job.Problem):
        def __init__(self, cfg, *args, **kwargs):
            super().__init__(cfg, *args, **kwargs)
            self.value_and_grad = lambda u, seeds: ((jnp.sum(u**2), {"diverged": jnp.zeros(len(seeds), bool)}), 2 * u)
            self.evaluate = lambda u, seeds: (jnp.sum(u**2), {})

    monkeypatch.setattr(tuning.job, "Problem", Cheap)


def test_tune_on_a_full_disk_then_resume(tmp_path, disk, capsys, cheap_problem):
    config = write_tiny_toml(tmp_path / "tiny.toml", optimizer={"steps": 2}, checkpoint={"every": 1})
    out = tmp_path / "out"
    disk.fill("history.csv")
    assert cli.main(["tune", str(config), "--out", str(out), "--no-report"]) == 74
    line = one_line(capsys.readouterr().err, "quadjax: filesystem error: cannot write", str(out / "history.csv"), "ENOSPC")
    assert "--resume" in line and leftovers(out) == [] and (out / "checkpoint.npz").is_file()
    disk.free()
    assert cli.main(["tune", str(config), "--out", str(out), "--no-report", "--resume"]) == 0
    assert "resuming" in capsys.readouterr().out
    history = (out / "history.csv").read_text().splitlines()
    assert len(history) == 1 + 3 and (out / "tuned_gains.toml").is_file() and leftovers(out) == []


# --- rankings: diverged points are never the best where a healthy one exists --------------------------


def synthetic(sweep, diverged: np.ndarray, rng) -> dict:
    n = sweep.n_rollouts
    results = {"index": np.arange(n), "diverged": diverged, "divergence_time": np.where(diverged, 0.1, 0.0)}
    for m in sweep.keep:
        results[m] = rng.lognormal(size=n).astype(np.float32)
    return results


def grid_sweep(controllers=("IAIBSMC",)):
    # 12 points (more than best.csv's 10 rows), 2 seeds, one scenario.
    return parse_sweep(edit(controller={"preset": list(controllers)}, keep=["mse_x"],
                            vary=vary({"gain": "k", "values": [0.5, 1.0, 2.0, 4.0]}, {"gain": "delta", "values": [0.02, 0.05, 0.1]})))


def test_best_csv_ranks_only_points_that_never_diverged(tmp_path, rng):
    sweep = grid_sweep()
    diverged = np.zeros(sweep.n_rollouts, bool)
    diverged[2:18:2] = True  # points 1-8 lose one seed of two: 4 healthy points remain
    notes = []
    write_results(sweep, synthetic(sweep, diverged, rng), tmp_path, notes)
    best = read_csv(tmp_path / "best.csv")
    assert [r["point"] for r in best] and {int(r["point"]) for r in best} <= {0, 9, 10, 11}
    assert all(float(r["divergence_rate"]) == 0.0 and math.isfinite(float(r["mse_x_mean"])) for r in best)
    assert [int(r["rank"]) for r in best] == list(range(1, len(best) + 1)) and len(best) == 4
    assert notes == []


def test_every_point_diverged_for_some_seed_is_said(tmp_path, rng):
    sweep = grid_sweep()
    diverged = np.zeros(sweep.n_rollouts, bool)
    diverged[::2] = True  # every point loses its first seed
    diverged[4:6] = True  # point 2 loses both: no score, never ranked
    notes = []
    write_results(sweep, synthetic(sweep, diverged, rng), tmp_path, notes)
    best = read_csv(tmp_path / "best.csv")
    assert len(best) == 10 and "2" not in {r["point"] for r in best}
    assert all(math.isfinite(float(r["mse_x_mean"])) for r in best)
    assert len(notes) == 1 and "IAIBSMC: every gain point diverged for some seed" in notes[0]
    assert (tmp_path / "best_gains_IAIBSMC.toml").is_file()


def test_a_controller_whose_every_point_diverged_has_no_best(tmp_path, rng):
    sweep = grid_sweep(controllers=("IAIBSMC", "AIBC"))
    diverged = np.zeros(sweep.n_rollouts, bool)
    diverged[sweep.n_rollouts // 2:] = True  # AIBC (the second controller): every rollout diverged
    notes = []
    write_results(sweep, synthetic(sweep, diverged, rng), tmp_path, notes)
    best = read_csv(tmp_path / "best.csv")
    assert {r["controller"] for r in best} == {"IAIBSMC"} and len(best) == 10
    assert not (tmp_path / "best_gains_AIBC.toml").exists() and (tmp_path / "best_gains_IAIBSMC.toml").is_file()
    assert notes == ["AIBC: every gain point diverged for every seed; no best point (no rows in best.csv, no best_gains_AIBC.toml)"]


def test_cli_prints_the_note(tmp_path, capsys, monkeypatch, rng):
    import quadjax.sweep.run as sweep_module

    sweep = grid_sweep()
    results = synthetic(sweep, np.ones(sweep.n_rollouts, bool), rng)
    monkeypatch.setattr(sweep_module, "load_sweep", lambda path, max_rollouts=None: sweep)
    monkeypatch.setattr(sweep_module, "run_job", lambda *args, **kwargs: results)
    (tmp_path / "out").mkdir()
    assert cli.main(["sweep", "any.toml", "--out", str(tmp_path / "out"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "warning: IAIBSMC: every gain point diverged for every seed; no best point" in out
