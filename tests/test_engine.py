"""The batch engine (``quadjax.engine``): chunks, padding, compilation, resume, interruption, kills.

One small sweep (10 rollouts of 0.3 s: 2 gain points x 5 seeds of hover_d6) is split into chunks
of 4 by a 0.25 MB memory budget (64 KiB per rollout), so the last chunk holds 2 rollouts and 2
of padding. Every check compares exactly: a chunk's rollouts are independent, so neither the
chunk size nor a resume may change a single bit. The kill test runs the CLI in a subprocess,
``kill -9``s it once the first chunk file exists and resumes it; the subprocesses share a
persistent compilation cache so that only the first one compiles.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import quadjax.config
import quadjax.engine as engine
import quadjax.simulate
from quadjax import cli
from quadjax.config import ConfigError
from quadjax.engine import Interrupted, chunk_size_for, run_job, size_line
from quadjax.sweep import build_job, load_sweep, run_sweep
from conftest import CompileCounter

REPO = Path(__file__).resolve().parent.parent

CONFIG = """\
scenario = ["hover_d6"]
seeds = 5
keep = ["mse_x", "max_error_x", "peak_tilt"]
[controller]
preset = ["IAIBSMC"]
[integration]
horizon = 0.3
[metrics]
mse_window = [0.1, 0.3]
step_window = [0.0, 0.3]
[[vary]]
gain = "epsilon"
axes = ["x", "y"]
values = [1.0, 4.0]
[memory]
budget_mb = {budget}
"""
N = 10  # 1 controller x 1 scenario x 2 points x 5 seeds
CHUNK = 4  # 0.25 MB / 64 KiB


def write_config(folder: Path, budget: float = 0.25, name: str = "engine.toml", text: str = CONFIG) -> Path:
    path = folder / name
    path.write_text(text.replace("{budget}", repr(budget)))
    return path


class Spy:
    """Wraps ``simulate_rollouts``: records each chunk call's seeds and epsilon_x, then runs it."""

    def __init__(self, real):
        self.real, self.seeds, self.epsilon, self.compiles_at_call = real, [], [], []
        self.counter = None

    def __call__(self, gains, scenarios, seeds, *rest):
        self.seeds.append(np.asarray(seeds))
        assert isinstance(gains.epsilon, quadjax.simulate.Columns)  # the engine hands each component over as its own array
        self.epsilon.append(np.asarray(gains.epsilon[0]))
        if self.counter is not None:
            self.compiles_at_call.append(len(self.counter.names))
        return self.real(gains, scenarios, seeds, *rest)



@pytest.fixture
def spy(monkeypatch):
    s = Spy(quadjax.simulate.simulate_rollouts)
    monkeypatch.setattr(engine, "simulate_rollouts", s)
    return s


@pytest.fixture
def no_rollouts(monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("simulate_rollouts was called")

    monkeypatch.setattr(engine, "simulate_rollouts", forbidden)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the config: (config path, output folder, results by column)."""
    folder = tmp_path_factory.mktemp("reference")
    path = write_config(folder)
    out = folder / "out"
    run_sweep(path, out, progress=False)
    results = run_job(build_job(load_sweep(path)), out, memory_budget_mb=0.25, resume=True, progress=False)
    return path, out, results


def chunk_files(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "chunks").iterdir())


def leftovers(out: Path) -> list[Path]:
    """Temporary or partial files anywhere in the output folder."""
    return [p for p in out.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".")]


# --- chunk sizes -----------------------------------------------------------------------------


def test_chunk_size_from_memory_budget():
    per_mb = 2**20 // engine.BYTES_PER_ROLLOUT
    assert chunk_size_for(10_000, 1.0, 1) == per_mb
    assert chunk_size_for(10_000, 1.0, 3) == per_mb // 3 * 3  # a multiple of the device count
    assert chunk_size_for(10, 100.0, 1) == 10  # never more than the job
    assert chunk_size_for(10, 100.0, 4) == 12  # one chunk for 4 devices (2 padded), not 8 and a padded 8
    assert chunk_size_for(20, 1.0, 1) == 10  # room for 16: two equal chunks, not 16 and a padded 16
    assert chunk_size_for(30_000, 22_017.5 * engine.BYTES_PER_ROLLOUT / 2**20, 2) == 15_000  # room for 22,017
    assert chunk_size_for(3, 100.0, 4) == 8  # one padded chunk, two rollouts per device (simulate.MIN_PER_DEVICE)
    assert chunk_size_for(1, 100.0, 1) == 2  # what simulate.run pads a lone rollout to
    # Room for one rollout per device holds two (run would pad each share to two anyway): 6 rollouts
    # on 4 devices are one chunk of 8, not two chunks of 4 that run pads to 8 each.
    assert chunk_size_for(6, 1.5 * engine.BYTES_PER_ROLLOUT * 4 / 2**20, 4) == 8
    with_trajectory = chunk_size_for(10_000, 1.0, 1, save_every=10, n_steps=10_000)
    assert 1 <= with_trajectory < per_mb  # a stored trajectory costs memory too
    with pytest.raises(ConfigError, match=r"memory\.budget_mb \(0\.01\) is too small for one rollout"):
        chunk_size_for(10, 0.01, 1)
    assert engine.DEFAULT_MEMORY_BUDGET_MB * 2**20 // engine.BYTES_PER_ROLLOUT >= 10_000  # the default fits N = 10,000


def test_chunks_never_straddle_two_groups_where_a_size_fits():
    """``Job.group``: a study's four controllers of 10,000 trials each run as chunks of one
    controller (its gains held once), not two chunks of 20,000 that each hold two."""
    room = 32_000 * engine.BYTES_PER_ROLLOUT / 2**20
    assert chunk_size_for(40_000, room, 2) == 20_000
    assert chunk_size_for(40_000, room, 2, group=10_000) == 10_000
    assert chunk_size_for(40_000, room / 10, 2, group=10_000) == 2_500  # the largest divisor that fits
    assert chunk_size_for(40_000, room / 10, 3, group=10_000) == chunk_size_for(40_000, room / 10, 3)  # none splits over 3 devices
    assert chunk_size_for(30, 100.0, 2, group=15) == 30  # 15 rollouts do not split over 2 devices
    assert chunk_size_for(64, 100.0, 2, group=16) == 16


def test_last_chunk_is_padded_and_nothing_recompiles(tmp_path, spy, reference):
    _, _, expected = reference
    path = write_config(tmp_path)
    job = build_job(load_sweep(path))
    before = quadjax.simulate.simulate_rollouts._cache_size()
    with CompileCounter() as counter:
        spy.counter = counter
        results = run_job(job, tmp_path / "out", memory_budget_mb=0.25, progress=False)
    assert [len(s) for s in spy.seeds] == [CHUNK, CHUNK, CHUNK]  # one shape for every chunk
    assert counter.names[spy.compiles_at_call[1]:] == [], f"recompiled after the first chunk: {counter.names}"
    assert quadjax.simulate.simulate_rollouts._cache_size() - before <= 1
    # The last chunk holds rollouts 8, 9 (point 1, seeds 3, 4), padded by repeating rollout 9.
    np.testing.assert_array_equal(spy.seeds[-1], [3, 4, 4, 4])
    np.testing.assert_array_equal(spy.epsilon[-1], [4.0, 4.0, 4.0, 4.0])
    assert chunk_files(tmp_path / "out") == ["chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz"]
    with np.load(tmp_path / "out" / "chunks" / "chunk_000002.npz") as last:
        np.testing.assert_array_equal(last["index"], [8, 9])  # the padding is not stored
        assert set(last.files) == {"index", "mse_x", "max_error_x", "peak_tilt", "diverged", "divergence_time"}
    np.testing.assert_array_equal(results["index"], np.arange(N))
    for name in expected:
        np.testing.assert_array_equal(results[name], expected[name], err_msg=name)


def test_results_do_not_depend_on_chunk_size(tmp_path, reference, spy):
    # Chunks of 4 (the reference: three calls, the last one padded) against one call of all 10.
    _, _, expected = reference
    job = build_job(load_sweep(write_config(tmp_path)))
    results = run_job(job, tmp_path / "out", memory_budget_mb=2.0, progress=False)
    assert [len(s) for s in spy.seeds] == [N]
    assert set(results) == set(expected)
    for name in expected:  # exactly, bit for bit
        np.testing.assert_array_equal(results[name], expected[name], err_msg=name)
    assert not np.all(expected["mse_x"] == expected["mse_x"][0])  # the rollouts really differ


def test_progress_reports_rollouts_rate_and_eta(tmp_path, reference):
    stream = io.StringIO()
    job = build_job(load_sweep(write_config(tmp_path)))
    run_job(job, tmp_path / "out", memory_budget_mb=0.25, stream=stream)
    text = stream.getvalue()
    assert text.startswith("10 rollouts in 3 chunks of 4 over 1 device(s); 0 chunk(s) already done\n")
    assert "10/10 rollouts" in text and "M rollout-steps/s" in text and "ETA" in text and text.endswith("\n")


# --- resume ------------------------------------------------------------------------------------


def test_resume_runs_only_the_missing_chunks(tmp_path, reference, spy):
    path, ref_out, _ = reference
    out = tmp_path / "out"
    shutil.copytree(ref_out, out)
    for name in ("rollouts.csv", "aggregate.csv", "best.csv"):
        (out / name).unlink()
    (out / "chunks" / "chunk_000000.npz").unlink()  # as if killed before these two were written
    (out / "chunks" / "chunk_000002.npz").unlink()
    stream = io.StringIO()
    results = run_job(build_job(load_sweep(path)), out, memory_budget_mb=0.25, resume=True, stream=stream)
    assert "1 chunk(s) already done" in stream.getvalue()
    assert [list(s) for s in spy.seeds] == [[0, 1, 2, 3], [3, 4, 4, 4]]  # chunks 0 and 2 only
    np.testing.assert_array_equal(results["index"], np.arange(N))
    run_sweep(path, out, resume=True, progress=False)  # every chunk is there now: nothing runs
    assert len(spy.seeds) == 2
    for name in ("rollouts.csv", "aggregate.csv", "best.csv", "best_gains_IAIBSMC.toml"):
        assert (out / name).read_bytes() == (ref_out / name).read_bytes(), name


def test_resume_keeps_the_stored_chunk_size(tmp_path, reference, spy):
    # The memory budget is not part of the config's identity: resuming with another budget
    # keeps the chunks already on disk valid by reusing their size.
    path, ref_out, _ = reference
    out = tmp_path / "out"
    shutil.copytree(ref_out / "chunks", out / "chunks")
    shutil.copy(ref_out / "manifest.json", out / "manifest.json")
    (out / "chunks" / "chunk_000001.npz").unlink()
    bigger = write_config(tmp_path, budget=64.0, name="bigger.toml")
    run_sweep(bigger, out, resume=True, progress=False)
    assert [len(s) for s in spy.seeds] == [CHUNK]
    assert (out / "rollouts.csv").read_bytes() == (ref_out / "rollouts.csv").read_bytes()


def test_resume_of_a_complete_folder_runs_nothing(tmp_path, reference, no_rollouts):
    path, ref_out, _ = reference
    out = tmp_path / "out"
    shutil.copytree(ref_out, out)
    (out / "rollouts.csv").unlink()
    run_sweep(path, out, resume=True, progress=False)
    assert (out / "rollouts.csv").read_bytes() == (ref_out / "rollouts.csv").read_bytes()


# --- interruption ------------------------------------------------------------------------------


def interrupt_after(monkeypatch, chunks: int) -> list:
    """Make the chunk runner raise KeyboardInterrupt (as Ctrl-C would) after ``chunks`` chunks."""
    real = engine.make_runner
    calls = []

    def make_runner(job, chunk_size):
        run = real(job, chunk_size)

        def interrupted(indices):
            if len(calls) == chunks:
                raise KeyboardInterrupt
            calls.append(indices)
            return run(indices)

        return interrupted

    monkeypatch.setattr(engine, "make_runner", make_runner)
    return calls


def test_ctrl_c_stops_cleanly_and_resume_completes(tmp_path, reference, monkeypatch, capsys):
    path, ref_out, _ = reference
    out = tmp_path / "out"
    interrupt_after(monkeypatch, 1)
    with pytest.raises(Interrupted):
        run_sweep(path, out)
    err = capsys.readouterr().err
    assert f"interrupted: 4 of 10 rollouts are saved in {out}/chunks; resume with quadjax sweep {path} --out {out} --resume" in err
    assert chunk_files(out) == ["chunk_000000.npz"]
    assert leftovers(out) == [] and not (out / "rollouts.csv").exists()
    monkeypatch.undo()
    run_sweep(path, out, resume=True, progress=False)
    assert chunk_files(out) == ["chunk_000000.npz", "chunk_000001.npz", "chunk_000002.npz"]
    for name in ("rollouts.csv", "aggregate.csv", "best.csv"):
        assert (out / name).read_bytes() == (ref_out / name).read_bytes(), name


def test_ctrl_c_through_the_cli(tmp_path, reference, monkeypatch, capsys):
    path, ref_out, _ = reference
    out = tmp_path / "out"
    interrupt_after(monkeypatch, 2)
    assert cli.main(["sweep", str(path), "--out", str(out)]) == 130
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.err.rstrip().endswith(f"--out {out} --resume")
    assert chunk_files(out) == ["chunk_000000.npz", "chunk_000001.npz"]
    monkeypatch.undo()
    assert cli.main(["sweep", str(path), "--out", str(out), "--resume", "--quiet"]) == 0
    assert (out / "rollouts.csv").read_bytes() == (ref_out / "rollouts.csv").read_bytes()


def test_ctrl_c_while_a_chunk_is_written_leaves_no_temporary_file(tmp_path, reference, monkeypatch):
    path, ref_out, _ = reference
    out = tmp_path / "out"
    real_replace = os.replace

    def replace(src, dst):
        if Path(dst).name == "chunk_000001.npz":
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(engine.os, "replace", replace)
    with pytest.raises(Interrupted):
        run_sweep(path, out, progress=False)
    assert chunk_files(out) == ["chunk_000000.npz"] and leftovers(out) == []
    monkeypatch.undo()
    (out / "chunks" / ".chunk_000001.npz.12345.tmp").write_bytes(b"half a chunk")  # as left by kill -9
    run_sweep(path, out, resume=True, progress=False)
    assert leftovers(out) == []  # a resume clears stale temporary files
    assert (out / "rollouts.csv").read_bytes() == (ref_out / "rollouts.csv").read_bytes()


# --- refusing folders --------------------------------------------------------------------------


def test_folder_of_another_config_is_refused(tmp_path, reference, no_rollouts, capsys):
    _, ref_out, _ = reference
    other = write_config(tmp_path, text=CONFIG.replace("seeds = 5", "seeds = 6"), name="other.toml")
    before = sorted(p.name for p in ref_out.rglob("*"))
    for resume in (False, True):
        with pytest.raises(ConfigError, match="holds results of a different config"):
            run_sweep(other, ref_out, resume=resume, progress=False)
    assert cli.main(["sweep", str(other), "--out", str(ref_out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("quadjax: error: output folder") and "different config" in err and err.count("\n") == 1
    assert sorted(p.name for p in ref_out.rglob("*")) == before  # nothing touched


def test_folder_made_before_a_preset_was_edited_is_refused(tmp_path, reference, no_rollouts, monkeypatch):
    # The hash covers what the names stand for: the preset's gains and the scenario's content.
    path, ref_out, _ = reference
    configs = tmp_path / "configs"
    shutil.copytree(REPO / "configs", configs)
    preset = configs / "presets" / "iaibsmc.toml"
    preset.write_text(preset.read_text().replace("lambda_next = 5.0", "lambda_next = 4.0", 1))
    monkeypatch.setattr(quadjax.config.library, "CONFIG_DIR", configs)  # where the presets and scenarios are read
    with pytest.raises(ConfigError, match="holds results of a different config"):
        run_sweep(path, ref_out, resume=True, progress=False)


def test_same_config_without_resume_is_refused(tmp_path, reference, no_rollouts, capsys):
    path, ref_out, _ = reference
    with pytest.raises(ConfigError, match="--resume"):
        run_sweep(path, ref_out, progress=False)
    assert cli.main(["sweep", str(path), "--out", str(ref_out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("quadjax: error:") and "--resume" in err and err.count("\n") == 1 and "Traceback" not in err


def test_foreign_non_empty_folder_is_refused(tmp_path, reference, no_rollouts):
    path, _, _ = reference
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine\n")
    with pytest.raises(ConfigError, match="not empty and was not made by quadjax"):
        run_sweep(path, tmp_path / "out", progress=False)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["notes.txt"]


# --- a real kill -9 ------------------------------------------------------------------------------

KILL_CONFIG = CONFIG.replace("seeds = 5", "seeds = 8").replace("horizon = 0.3", "horizon = 2.0").replace(
    "mse_window = [0.1, 0.3]", "mse_window = [1.0, 2.0]").replace("step_window = [0.0, 0.3]", "step_window = [0.0, 2.0]").replace(
    "values = [1.0, 4.0]", "values = [1.0, 2.0, 3.0, 4.0, 5.0]")
KILL_CHUNKS = 10  # 40 rollouts of 2 s in chunks of 4


def run_cli(args, env, timeout=240):
    proc = subprocess.run([sys.executable, "-m", "quadjax", "sweep", *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_kill_9_then_resume_gives_identical_table(tmp_path):
    path = write_config(tmp_path, text=KILL_CONFIG, name="kill.toml")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "quadjax", "sweep", str(path), "--out", str(out)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 180
        while not (out / "chunks" / "chunk_000000.npz").exists():
            assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
            assert time.monotonic() < deadline, "no chunk appeared within 180 s"
            time.sleep(0.01)
        proc.kill()  # SIGKILL: no handler runs
    finally:
        proc.kill()
        proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == -9
    survived = len(chunk_files(out))
    print(f"{survived} of {KILL_CHUNKS} chunks survived the kill")
    assert 1 <= survived < KILL_CHUNKS, f"{survived} chunk files after the kill"
    assert not (out / "rollouts.csv").exists()

    resumed = run_cli([str(path), "--out", str(out), "--resume"], env)
    assert f"{survived} chunk(s) already done" in resumed.stderr
    run_cli([str(path), "--out", str(tmp_path / "whole"), "--quiet"], env)
    assert len(chunk_files(out)) == KILL_CHUNKS and leftovers(out) == []
    for name in ("rollouts.csv", "aggregate.csv", "best.csv"):
        assert (out / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name
    assert (out / "rollouts.csv").read_text().count("\n") == 1 + 40


def test_size_line_states_host_memory_and_disk_and_warns_beyond_free_space(tmp_path):
    line = size_line(1000, 10, 20, tmp_path / "not" / "yet")
    assert line == "about 0.08 MB of results on the host and 0.32 MB on disk"  # 1000 x 10 x 8 B; + 1000 x 20 x 12 B
    huge = size_line(10**12, 10, 20, tmp_path / "not" / "yet")  # 320 TB: more than any disk here
    assert huge.startswith("about 8e+07 MB of results on the host and 3.2e+08 MB on disk (warning: only ")
    assert huge.endswith(f"MB free at {tmp_path})")
