"""The batch engine of sweeps and Monte Carlo studies: N rollouts in chunks, sharded, resumable, with progress.

A job is N independent rollouts, described lazily by ``make_inputs(indices)``. The engine

- splits them into chunks of one fixed size chosen from a memory budget; every chunk is one call of
  the same compiled function (the last one is padded by repeating its final rollout), so nothing
  recompiles across chunks;
- shards each chunk's batch axis over all local devices (``jax.sharding.Mesh`` + ``NamedSharding``);
  under JAX's multi-process runtime the processes take the chunks round-robin and share the folder;
- checks the output folder before anything compiles and writes each finished chunk atomically
  (``quadjax.io``) into ``DIR/chunks/``, with a manifest that stores the job's hash, so that
  ``resume`` skips finished chunks and a folder made by another job is refused;
- prints progress (tqdm: rollouts done, rollout-steps per second, ETA) and, on Ctrl-C or a failed
  write (``FilesystemError``, e.g. a full disk), stops after saying how to resume.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import io
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from quadjax.errors import ConfigError, FilesystemError
from quadjax.io import atomic_write_bytes, atomic_write_text, check_output_folder
from quadjax.simulate import MIN_PER_DEVICE, Shared, SimulationOptions, Timing, as_columns, simulate_rollouts

MANIFEST = "manifest.json"
# Bytes a rollout needs while its chunk runs, per float of carried state: the carry itself, the four
# RK4 stages and the fused temporaries XLA keeps alive between them. Measured with
# benchmarks/bench_rollout.py (peak RSS growth per rollout) and rounded up.
BYTES_PER_ROLLOUT = 64 * 1024
DEFAULT_MEMORY_BUDGET_MB = 2048


class Interrupted(Exception):
    """Raised after Ctrl-C once the finished chunks are safe on disk."""


@dataclasses.dataclass(frozen=True)
class Job:
    """N rollouts to run.

    make_inputs(indices) returns (gains, scenarios, seeds, vehicles, models), each a pytree whose
    leaves have leading axis len(indices), for the rollouts with those global indices; a sixth
    element, when present, is the per-rollout ``effects.Effects`` passed on to ``simulate_rollouts``.
    A part common to the whole job (its reference) is given once, as ``simulate.Shared``, in every
    chunk, so that every chunk runs the same program (see ``group`` for a part common to a chunk).
    keep: metric names to store (``diverged`` and ``divergence_time`` are always kept).
    identity: a JSON-able description of everything that determines the results (hashed).
    trajectory: optional; maps the chunk's stored trajectory (``TrajectorySample`` with leading
        axes (N, T); needs options.save_every > 0) to {name: (N, ...) array} kept per rollout. It
        runs inside the chunk's compiled function, so only what it returns is ever materialised
        (a Monte Carlo study keeps a decimated error signal, not 10,000 whole trajectories).
    group: 0, or the number of consecutive rollouts that have a part in common (a study's trials
        of one controller share its gains): the chunks are then sized so that none straddles two
        groups, where such a size fits (``chunk_size_for``), and ``make_inputs`` can hold the part
        once per chunk (``simulate.Shared``).
    """

    n_rollouts: int
    make_inputs: Callable
    timing: Timing
    options: SimulationOptions
    keep: tuple
    identity: dict
    trajectory: Callable | None = None
    group: int = 0

    @property
    def digest(self) -> str:
        text = json.dumps(self.identity, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def size_line(n_rollouts: int, values_per_rollout: int, table_cells_per_rollout: int, out) -> str:
    """What a job will need, said before anything is built: host memory for its results, and disk.

    values_per_rollout: numbers kept per rollout (metrics, flags, saved signals), 8 bytes each on the
    host and at most that in the chunks; table_cells_per_rollout: cells of the CSV tables per
    rollout, about 12 bytes each. When the estimate exceeds the free space where ``out`` would be
    written, the line says so (the job still starts: finished chunks survive a full disk).
    """
    host = n_rollouts * values_per_rollout * 8
    disk = host + n_rollouts * table_cells_per_rollout * 12
    line = f"about {host / 1e6:.3g} MB of results on the host and {disk / 1e6:.3g} MB on disk"
    existing = Path(out).absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        free = shutil.disk_usage(existing).free
    except OSError:
        return line
    if disk > free:
        line += f" (warning: only {free / 1e6:.3g} MB free at {existing})"
    return line


def chunk_size_for(n_rollouts: int, memory_budget_mb: float, n_devices: int, save_every: int = 0, n_steps: int = 0,
                   group: int = 0) -> int:
    """Rollouts per chunk: the fewest chunks whose estimated memory fits the budget, as equal as
    one compiled shape allows (a multiple of the device count), so that the padded last chunk
    computes as few extra rollouts as possible (30,000 rollouts within room for 22,017 run as
    2 chunks of 15,000, not 22,017 and a second 22,017 of which 14,034 are padding). A device
    gets at least ``simulate.MIN_PER_DEVICE`` rollouts of a chunk, what ``simulate.run`` would pad
    a smaller share to anyway (so a budget with room for one rollout per device holds two).

    With ``group`` (``Job.group``), the largest divisor of the group that fits, is a multiple of the
    device count and gives at most twice the chunks of the rule above, so that no chunk straddles
    two groups; the rule above where there is none."""
    per_rollout = BYTES_PER_ROLLOUT + (4 * 40 * (n_steps // save_every) if save_every else 0)
    fit = int(memory_budget_mb * 2**20 // per_rollout)
    if fit < 1:
        raise ConfigError(
            f"memory.budget_mb ({memory_budget_mb}) is too small for one rollout "
            f"(about {per_rollout / 2**20:.2f} MB each); allowed: >= {math.ceil(per_rollout / 2**20 * 100) / 100}"
        )
    fit = max(fit // n_devices, MIN_PER_DEVICE) * n_devices
    chunks = math.ceil(max(n_rollouts, 1) / fit)
    size = max(math.ceil(math.ceil(max(n_rollouts, 1) / chunks) / n_devices), MIN_PER_DEVICE) * n_devices
    if group and n_rollouts % group == 0:
        for k in range(math.ceil(group / fit), 2 * math.ceil(group / size) + 1):
            aligned = group // k
            if group % k == 0 and aligned % n_devices == 0 and aligned >= MIN_PER_DEVICE * n_devices:
                return aligned
    return size


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None) -> None:
    """Start JAX's multi-process runtime when asked by flags or the standard environment variables
    (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID). Without either, nothing starts:
    cluster auto-detection is not attempted, so a plain run never waits for a coordinator."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if coordinator is None and num_processes is None:
        return
    if num_processes is None and "JAX_NUM_PROCESSES" in os.environ:
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and "JAX_PROCESS_ID" in os.environ:
        process_id = int(os.environ["JAX_PROCESS_ID"])
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    except (ValueError, TypeError) as exc:  # a missing or out-of-range setting: a clean CLI error, not a traceback
        raise ConfigError(
            f"cannot start the multi-process runtime: {exc}; allowed: --coordinator HOST:PORT, --num-processes N >= 1 and "
            "--process-id in [0, N) (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)"
        ) from None


class Progress:
    """One status line, drawn by tqdm: rollouts done of total, rollout-steps per second, ETA.

    The rate and the ETA count from ``restart`` (after the first chunk), so the compilation is
    left out of both; ``every`` is the least time between redraws, in s.
    """

    def __init__(self, total: int, steps_per_rollout: int, done: int = 0, stream=sys.stderr, every: float = 0.5):
        self.total, self.steps, self.stream, self.every = total, steps_per_rollout, stream, every
        self.done = done
        self.bar = self._open(done)

    def _open(self, done: int):
        return _Bar(total=self.total, initial=done, file=self.stream, mininterval=self.every, smoothing=0, ascii=".#",
                    bar_format="[{bar:30}] {n}/{total} rollouts{speed}", steps=self.steps, leave=True)

    def restart(self, done: int) -> None:
        """Measure the rate from here (call after the first chunk, so compile time is left out)."""
        self.bar.leave = False  # the new bar takes this line
        self.bar.close()
        self.bar = self._open(done)

    def update(self, done: int, final: bool = False) -> None:
        self.bar.update(done - self.done)
        self.done = done
        if final:
            self.close()

    def close(self) -> None:
        """Draw the last state and end the line."""
        self.bar.close()


class _Bar(tqdm):
    """tqdm with a ``{speed}`` field, `` | R M rollout-steps/s | ETA E s`` once a rate is measured (the
    tqdm README's way to add a field: extend ``format_dict``)."""

    monitor_interval = 0  # no monitor thread: the line is redrawn on updates only

    def __init__(self, *args, steps: int = 1, **kwargs):
        self.steps = steps
        super().__init__(*args, **kwargs)

    @property
    def format_dict(self):
        d = super().format_dict
        rate = (d["n"] - d["initial"]) / d["elapsed"] if d["elapsed"] > 0 else 0.0
        d["speed"] = f" | {rate * self.steps / 1e6:.2f} M rollout-steps/s | ETA {(d['total'] - d['n']) / rate:.0f} s" if rate > 0 else ""
        return d


def _save_chunk(path: Path, arrays: dict) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def prepare_folder(out: Path, job: Job, chunk_size: int, resume: bool) -> int:
    """Create or check the output folder; returns the chunk size to use (the stored one on resume)."""
    if out.exists() and not out.is_dir():
        check_output_folder(out)  # raises: the path is a file
    manifest_path = out / MANIFEST
    if manifest_path.exists():
        manifest = json.loads(manifest_path.read_text())
        if manifest["digest"] != job.digest:
            raise ConfigError(
                f"output folder {str(out)!r} holds results of a different config (hash {manifest['digest']}, "
                f"this config {job.digest}); allowed: a new folder, or the same config with --resume"
            )
        if not resume:
            raise ConfigError(f"output folder {str(out)!r} already holds results of this config; pass --resume to continue it, or choose a new --out")
        for stale in (out / "chunks").glob(".chunk_*.tmp"):  # left by kill -9 mid-write; nobody else runs yet
            stale.unlink(missing_ok=True)
        return int(manifest["chunk_size"])
    if out.exists() and any(out.iterdir()) and not resume:
        raise ConfigError(f"output folder {str(out)!r} is not empty and was not made by quadjax; choose a new --out")
    check_output_folder(out)  # creatable and writable, before anything compiles
    if jax.process_index() == 0:  # the manifest first: if it cannot be written, the folder stays empty for a rerun
        manifest = {"digest": job.digest, "chunk_size": chunk_size, "n_rollouts": job.n_rollouts, "identity": job.identity}
        atomic_write_text(manifest_path, json.dumps(manifest, indent=1, sort_keys=True, default=str))
    (out / "chunks").mkdir(exist_ok=True)
    return chunk_size


_BARRIER_TIMEOUT_MS = 7 * 24 * 3600 * 1000


def _client():
    """The distributed runtime's key-value store and barriers (JAX has no public API for them; orbax uses this one)."""
    from jax._src.distributed import global_state

    return global_state.client


def _prepare_shared(out: Path, job: Job, chunk_size: int, resume: bool) -> int:
    """``prepare_folder`` under several processes: process 0 alone checks and writes the folder, then
    hands the chunk size (or its refusal) to the others, who would otherwise race with its manifest."""
    key = f"quadjax/{job.digest}/prepared"
    if jax.process_index() == 0:
        try:
            size = prepare_folder(out, job, chunk_size, resume)
        except ConfigError as exc:
            _client().key_value_set(key, f"error: {exc}")
            raise
        _client().key_value_set(key, str(size))
        return size
    answer = _client().blocking_key_value_get(key, _BARRIER_TIMEOUT_MS)
    if answer.startswith("error: "):
        raise ConfigError(f"process 0 refused the output folder: {answer[len('error: '):]}")
    if not (out / MANIFEST).is_file():
        raise ConfigError(f"output folder {str(out)!r}: process 0's manifest is not visible here; --out must be a folder shared by all processes")
    return int(answer)


def chunk_path(out: Path, index: int) -> Path:
    return out / "chunks" / f"chunk_{index:06d}.npz"


@functools.lru_cache(maxsize=8)
def _with_trajectory(trajectory: Callable):
    """``simulate_rollouts`` and ``trajectory`` of its stored trajectory in one compiled function
    (cached, so that every run of the same job shape reuses the compilation; the options are a
    traced argument, as in ``simulate_rollouts``)."""

    def run(inputs, timing, options):
        metrics, saved = simulate_rollouts(*inputs[:5], timing, options, *inputs[5:])
        return metrics, trajectory(saved)

    return jax.jit(run)


def make_runner(job: Job, chunk_size: int):
    """The compiled chunk function, with its inputs sharded over the local devices."""
    devices = jax.local_devices()
    mesh = Mesh(np.array(devices), ("batch",))
    sharded, replicated = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    placement = lambda tree: jax.tree_util.tree_map(lambda x: replicated if isinstance(x, Shared) else sharded, tree,
                                                    is_leaf=lambda x: isinstance(x, Shared))
    # A multiple of the device count, also when a job resumes on more devices than it started on
    # (the stored chunk size is kept, so that the chunk files stay the same).
    batch = -(-chunk_size // len(devices)) * len(devices)

    traced = _with_trajectory(job.trajectory) if job.trajectory is not None else None

    def run(indices: np.ndarray) -> dict:
        padded = np.concatenate([indices, np.full(batch - len(indices), indices[-1])])
        inputs = as_columns(job.make_inputs(padded))  # each component its own array
        inputs = jax.device_put(inputs, placement(inputs))
        if traced is None:
            metrics, _ = simulate_rollouts(*inputs[:5], job.timing, job.options, *inputs[5:])
            extra = {}
        else:
            metrics, extra = traced(inputs, job.timing, job.options)
        keep = (*job.keep, "diverged", "divergence_time")
        kept = {name: np.asarray(metrics[name])[: len(indices)] for name in keep}
        kept.update({name: np.asarray(value)[: len(indices)] for name, value in extra.items()})
        return kept

    return run


def run_job(job: Job, out_dir, *, memory_budget_mb: float = DEFAULT_MEMORY_BUDGET_MB, resume: bool = False,
            progress: bool = True, stream=None, resume_hint: str = "") -> dict:
    """Run every chunk not already on disk, then return all results as columns (rollout order).

    Under several processes each takes chunks ``i % process_count == process_index``; process 0
    alone prepares the folder (``_prepare_shared``), all meet at a barrier once every chunk is
    written, and process 0 assembles the result (others return None).
    """
    out = Path(out_dir)
    stream = stream or sys.stderr  # looked up per call: notebooks and test capture replace sys.stderr
    n_devices = len(jax.local_devices())
    chunk_size = chunk_size_for(job.n_rollouts, memory_budget_mb, n_devices, job.options.save_every, job.options.n_steps, job.group)
    chunk_size = prepare_folder(out, job, chunk_size, resume) if jax.process_count() == 1 else _prepare_shared(out, job, chunk_size, resume)
    n_chunks = math.ceil(job.n_rollouts / chunk_size)
    mine = [i for i in range(n_chunks) if i % jax.process_count() == jax.process_index()]
    todo = [i for i in mine if not chunk_path(out, i).exists()]
    bounds = lambda i: (i * chunk_size, min((i + 1) * chunk_size, job.n_rollouts))
    done = sum(bounds(i)[1] - bounds(i)[0] for i in mine if i not in todo)
    total = sum(bounds(i)[1] - bounds(i)[0] for i in mine)
    if progress:
        stream.write(
            f"{job.n_rollouts} rollouts in {n_chunks} chunks of {chunk_size} over {n_devices} device(s)"
            f"{f', process {jax.process_index()}/{jax.process_count()}' if jax.process_count() > 1 else ''}"
            f"; {len(mine) - len(todo)} chunk(s) already done\n"
        )
    bar = Progress(total, job.options.n_steps, done, stream) if progress else None
    runner = make_runner(job, chunk_size) if todo else None
    try:
        for i in todo:
            start, stop = bounds(i)
            arrays = runner(np.arange(start, stop))
            arrays["index"] = np.arange(start, stop)
            _save_chunk(chunk_path(out, i), arrays)
            done += stop - start
            if bar:
                bar.update(done)
                if i == todo[0] and len(todo) > 1:
                    bar.restart(done)
    except KeyboardInterrupt:
        if bar:
            bar.close()
        stream.write(f"interrupted: {done} of {total} rollouts are saved in {out}/chunks; resume with {resume_hint or '--resume'}\n")
        raise Interrupted() from None
    except FilesystemError as exc:  # disk full, say: the finished chunks stay, a resume completes the job
        if bar:
            bar.close()
        raise exc.with_hint(f"{done} of {total} rollouts are saved in {out}/chunks; free space, then resume with {resume_hint or '--resume'}")
    if bar:
        bar.update(done, final=True)
    if jax.process_count() > 1:  # nobody exits (JAX's shutdown barrier times out) until every chunk is written
        _client().wait_at_barrier(f"quadjax/{job.digest}/chunks_done", _BARRIER_TIMEOUT_MS)
    if jax.process_index() != 0:
        return None
    return collect(out, n_chunks)


def collect(out: Path, n_chunks: int, timeout: float = 3600.0) -> dict:
    """Concatenate the chunk files in order (waiting for other processes' chunks if needed)."""
    deadline = time.time() + timeout
    parts = []
    for i in range(n_chunks):
        path = chunk_path(out, i)
        while not path.exists():
            if time.time() > deadline:
                raise TimeoutError(f"chunk {path} did not appear within {timeout} s")
            time.sleep(0.2)
        with np.load(path) as data:
            parts.append({k: data[k] for k in data.files})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
