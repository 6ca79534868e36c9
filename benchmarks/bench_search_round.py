"""One round of the default tuning job's search: ``Problem.search_many`` on K candidates x 2 seeds.

A CMA-ES or Sobol round of ``configs/tuning/iaibsmc_hover_d6.toml`` scores K candidates on the
round's 2 training seeds, 30 s at ``optimizer.search_dt`` (2 ms: 15,000 steps), within the limits.
Each measurement runs in a fresh process with every core as a device (``quadjax.use_all_cores``,
as the ``quadjax tune`` command runs), compiles, then reports the best of ``--repeats`` rounds as
wall and CPU time. The candidates are the initial gains with a small Gaussian step in the u box
(a fixed seed), so the rounds of every tree score the same points (most of them diverge within a
second, as Table II does within the limits; a diverged rollout is frozen, not cut short, so the
round costs the same whatever its gains).

    .venv/bin/python benchmarks/bench_search_round.py [--population 32] [--repeats 3]
    .venv/bin/python benchmarks/bench_search_round.py --baseline /tmp/base --rounds 2   # alternating with another tree

``--baseline DIR`` runs the same measurement with ``PYTHONPATH=DIR`` (e.g. a ``git worktree`` of an
older commit) in alternation with this tree, ``--rounds`` times each: the machine's speed drifts,
so only pairs measured side by side are compared.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6.toml"


def worker(population: int, repeats: int) -> dict:
    import quadjax

    quadjax.use_all_cores()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from tuning.config import load_tuning
    from tuning.job import Problem

    cfg = load_tuning(CONFIG)
    problem = Problem(cfg)
    lo, hi = np.asarray(cfg.spec.lower()), np.asarray(cfg.spec.upper())
    z = (np.asarray(cfg.spec.initial()) - lo) / (hi - lo) + 0.01 * np.random.default_rng(0).standard_normal((population, cfg.spec.size))
    u = jnp.asarray(lo + (hi - lo) * np.clip(z, 0.0, 1.0), jnp.float32)
    seeds = jnp.broadcast_to(jnp.asarray(cfg.train_seeds[:cfg.batch], jnp.uint32), (population, cfg.batch))
    start = time.perf_counter()
    jax.block_until_ready(problem.search_many(u, seeds))
    first = time.perf_counter() - start
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(problem.search_many(u, seeds))
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    steps = cfg.search_steps or cfg.n_steps
    return {"population": population, "rollouts": population * cfg.batch, "steps": steps, "devices": len(jax.devices()),
            "first_call_s": first, "round_wall_s": min(wall), "round_cpu_s": min(cpu),
            "us_per_step": 1e6 * min(wall) / steps}


def measure(tree: Path, population: int, repeats: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    code = f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r}); import bench_search_round as b; " \
           f"print(json.dumps(b.worker({population}, {repeats})))"
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--population", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--baseline", type=Path, default=None, help="another source tree, measured in alternation")
    parser.add_argument("--rounds", type=int, default=1, help="alternations with --baseline")
    args = parser.parse_args(argv)
    trees = [("this tree", ROOT)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    print("| tree | K x seeds | devices | first call s | round wall s | round CPU s | us per step |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for _ in range(args.rounds):
        for name, tree in trees:
            r = measure(tree, args.population, args.repeats)
            print(f"| {name} | {r['population']} x {r['rollouts'] // r['population']} | {r['devices']} | {r['first_call_s']:.1f} | "
                  f"{r['round_wall_s']:.2f} | {r['round_cpu_s']:.2f} | {r['us_per_step']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
