"""Compile-time benchmark: tracing, lowering and XLA compilation of the programs every job compiles.

    .venv/bin/python benchmarks/bench_compile.py [--programs simulate,study,tune_eval,tune_forward,tune_reverse]
                                                 [--baseline DIR] [--repeats 2] [--out FILE]

Each program is compiled in a fresh child process (no compilation cache, one device, so that the
program is the one a single-core run compiles), and the child reports the CPU seconds of
``jit(...).trace`` (Python tracing), of ``lower`` (to StableHLO) and of ``compile`` (XLA, all its
threads), the wall seconds of the compile, and the fused loops of the compiled module (all, and
in its entry computation, outside the time loop). With ``--baseline DIR`` (another checkout of
quadjax, e.g. ``git worktree add /tmp/base <commit>``), every program is compiled by both trees,
alternating, ``--repeats`` times each, so that the ratios are measured side by side.

Programs:
    simulate      quadjax.simulate_flat: IAIBSMC hover gains, hover_d6, N = 1,024, 300 steps
    study         the default Monte Carlo study's chunk (configs/studies/hover_d6_distribution.toml:
                  effects, vehicle spread), 1,024 rollouts of 400 steps, through simulate_rollouts
    tune_eval     the default tuning job's evaluation (Problem.evaluate), 2 seeds
    tune_forward  its forward-mode value and gradient (13 gains), 2 seeds
    tune_reverse  reverse mode through checkpointed segments of 100 steps, 2 seeds
The horizon of the tuning programs is cut to 0.3 s: it is a static loop count, not the program's size.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROGRAMS = ("simulate", "study", "tune_eval", "tune_forward", "tune_reverse")


def _fusions(compiled) -> tuple[int, int]:
    text = compiled.as_text()
    entry = text[text.index("ENTRY"):]
    entry = entry[: entry.index("\n}\n")]
    return text.count(" fusion("), entry.count(" fusion(")


def _program(name: str):
    """(a function that traces and lowers the program, its arguments) of one program."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    import quadjax as q
    from quadjax import simulate

    if name == "simulate":
        from quadjax.config import load_preset, load_scenario

        n = 1024
        batch = lambda t: jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (n,) + jnp.shape(x)), t)
        args = (batch(load_preset("IAIBSMC", "hover")), batch(load_scenario("hover_d6").scenario), jnp.arange(n),
                q.PAPER_VEHICLE, q.PAPER_VEHICLE, q.make_timing(dt=1e-3, mse=(1e-3, 0.3), horizon=0.3))
        options = q.SimulationOptions(n_steps=300)
        return lambda *a: simulate.simulate_flat.lower(*a, options=options), args
    if name == "study":
        from quadjax.montecarlo.run import build_job
        from quadjax.montecarlo.spec import load_study

        study = load_study(ROOT / "configs" / "studies" / "hover_d6_distribution.toml")
        job = build_job(study)
        inputs = job.make_inputs(np.arange(1024))
        options = dataclasses.replace(job.options, n_steps=400)  # a multiple of its save_every (200)
        return lambda *a: simulate.simulate_rollouts.lower(*a[:5], job.timing, options, *a[5:]), inputs
    from tuning.config import load_tuning
    from tuning.job import Problem

    cfg = load_tuning(ROOT / "configs" / "tuning" / "iaibsmc_hover_d6.toml")
    windows = tuple((0.15, 0.3) for _ in cfg.mse_windows)
    gradient = "reverse" if name == "tune_reverse" else "forward"
    cfg = dataclasses.replace(cfg, n_steps=300, horizon=0.3, mse_windows=windows, max_error_windows=windows, gradient=gradient,
                              segment=100 if gradient == "reverse" else 0)
    problem = Problem(cfg)
    fn = problem._evaluate if name == "tune_eval" else problem._value_and_grad
    args = (cfg.spec.initial(), jnp.arange(2, dtype=jnp.uint32), None)
    return lambda *a: jax.jit(fn).lower(*a), args


def _child(name: str) -> dict:
    import jax

    import quadjax

    lower, args = _program(name)
    cpu = time.process_time()
    lowered = lower(*args)  # trace + lower
    traced_cpu = time.process_time() - cpu
    cpu, wall = time.process_time(), time.perf_counter()
    compiled = lowered.compile()
    compile_cpu, compile_wall = time.process_time() - cpu, time.perf_counter() - wall
    fusions, entry = _fusions(compiled)
    return {"program": name, "trace_lower_cpu_s": traced_cpu, "compile_cpu_s": compile_cpu, "compile_wall_s": compile_wall,
            "fusions": fusions, "entry_fusions": entry, "jax": jax.__version__, "quadjax": str(Path(quadjax.__file__).parent)}


def _run_child(name: str, tree: Path | None) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    root = tree or ROOT
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, __file__, "_child", name], capture_output=True, text=True, cwd=root, env=env)
    if done.returncode:
        return {"program": name, "error": (done.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", default=",".join(PROGRAMS))
    parser.add_argument("--baseline", type=Path, default=None, help="another quadjax checkout, compiled alternately")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="markdown file for the table")
    args = parser.parse_args(argv)
    trees = [("this tree", None)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    rows = []
    for name in args.programs.split(","):
        for _ in range(args.repeats):
            for label, tree in (trees if len(rows) % 2 == 0 else trees[::-1]):
                row = {"tree": label, **_run_child(name, tree)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    lines = [f"Machine: {platform.platform()}, {os.cpu_count()} CPUs; {time.strftime('%Y-%m-%d %H:%M')}; load average at the end "
             f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}.", "",
             "| program | tree | trace + lower CPU s | XLA compile CPU s | compile wall s | fused loops | of them outside the loop |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['program']} | {r['tree']} | {r['error']} |||||")
            continue
        lines.append(f"| {r['program']} | {r['tree']} | {r['trace_lower_cpu_s']:.2f} | {r['compile_cpu_s']:.2f} | "
                     f"{r['compile_wall_s']:.2f} | {r['fusions']} | {r['entry_fusions']} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "_child":
        print(json.dumps(_child(sys.argv[2])))
    else:
        main()
