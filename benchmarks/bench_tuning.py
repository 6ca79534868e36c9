"""Tuning benchmarks: the cost of one gradient against one forward batch, and the default job end to end.

    .venv/bin/python benchmarks/bench_tuning.py gradient [--steps 30000] [--seeds 4]
        time and peak memory of one forward batch and of one gradient, in forward mode (jvp per
        parameter, its tangents laid out as rollouts by tuning.gradient; forward_plain: the plain
        vmapped jvp, for comparison) and reverse mode (plain scan, and jax.checkpoint-ed
        segments); each mode runs in its own process so that its peak RSS is its own, on every
        core as the tune command.
    .venv/bin/python benchmarks/bench_tuning.py job [--config configs/tuning/iaibsmc_hover_d6.toml]
        the tuning job (timed), random search with the same number of rollouts, and the held-out
        comparison against the paper's gains; writes benchmarks/tuning_results.md and .json.

Peak memory is reported two ways: XLA's ``memory_analysis`` of the compiled function (temporary
buffers: what the scan needs to keep for the backward pass) and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _one_mode(args) -> dict:
    """Runs in a child process: compile and time one function of the default problem."""
    import dataclasses

    import quadjax

    quadjax.use_all_cores()  # as `quadjax tune` / `python -m tuning` do: the batch split over every core
    import jax
    import jax.numpy as jnp

    from tuning.config import load_tuning
    from tuning.job import Problem, batch_seeds

    cfg = load_tuning(args.config)
    horizon = args.steps * cfg.dt
    windows = tuple((min(w[0], horizon / 2), horizon) for w in cfg.mse_windows) if horizon < cfg.mse_windows[0][1] else cfg.mse_windows
    gradient = "forward" if args.mode in ("forward_batch", "forward_mode", "forward_plain") else "reverse"
    if args.mode == "forward_plain":  # one copy of the batch, every tangent vmapped over it
        import tuning.gradient

        tuning.gradient.LANES = 1
    segment = args.segment if args.mode == "reverse_checkpointed" else 0
    cfg = dataclasses.replace(cfg, n_steps=args.steps, horizon=horizon, mse_windows=windows, max_error_windows=windows,
                              gradient=gradient, segment=segment, batch=args.seeds)
    problem = Problem(cfg)
    u = cfg.spec.initial()
    seeds = jnp.asarray(batch_seeds(cfg, 0))
    # The jitted programs behind Problem.evaluate and Problem.value_and_grad (draws: the robust job's, None here).
    fn = jax.jit(problem._evaluate if args.mode == "forward_batch" else problem._value_and_grad)
    rss0 = peak_rss_mib()
    started = time.perf_counter()
    compiled = fn.lower(u, seeds, problem.draws).compile()
    compile_s = time.perf_counter() - started
    memory = compiled.memory_analysis()
    times = []
    for _ in range(args.repeats):
        started = time.perf_counter()
        out = compiled(u, seeds, problem.draws)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - started)
    if args.mode == "forward_batch":
        value, grad = out[0], None
    else:
        (value, _), grad = out
    return {
        "mode": args.mode, "steps": args.steps, "seeds": args.seeds, "parameters": cfg.spec.size, "segment": segment,
        "compile_s": compile_s, "run_s": min(times), "temp_mib": memory.temp_size_in_bytes / 2**20 if memory else None,
        "peak_rss_mib": peak_rss_mib(), "rss_before_mib": rss0, "loss": float(value),
        "grad": None if grad is None else [float(g) for g in grad],
    }


def gradient_cost(args) -> list:
    rows = []
    for mode in ("forward_batch", "forward_mode", "forward_plain", "reverse_checkpointed", "reverse_plain"):
        if mode == "reverse_plain" and args.steps > args.plain_limit:
            rows.append({"mode": mode, "skipped": f"stores every step; run only up to --plain-limit {args.plain_limit} steps"})
            continue
        cmd = [sys.executable, __file__, "_one", "--mode", mode, "--steps", str(args.steps), "--seeds", str(args.seeds),
               "--segment", str(args.segment), "--repeats", str(args.repeats), "--config", args.config]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if done.returncode:
            rows.append({"mode": mode, "error": done.stderr.strip().splitlines()[-1] if done.stderr else "failed"})
        else:
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    base = next((r for r in rows if r.get("mode") == "forward_batch" and "run_s" in r), None)
    lines = [f"| mode | steps | seeds | P | run s | x forward | compile s | XLA temp MiB | peak RSS MiB |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "run_s" not in r:
            lines.append(f"| {r['mode']} | {r.get('skipped') or r.get('error')} ||||||||")
            continue
        ratio = r["run_s"] / base["run_s"] if base else float("nan")
        name = r["mode"] + (f" (segment {r['segment']})" if r.get("segment") else "")
        lines.append(f"| {name} | {r['steps']} | {r['seeds']} | {r['parameters']} | {r['run_s']:.2f} | {ratio:.1f} | "
                     f"{r['compile_s']:.1f} | {r['temp_mib']:.1f} | {r['peak_rss_mib']:.0f} |")
    grads = [r for r in rows if r.get("grad")]
    if len(grads) > 1:
        import numpy as np

        ref = np.asarray(grads[0]["grad"])
        for r in grads[1:]:
            diff = np.max(np.abs(np.asarray(r["grad"]) - ref)) / max(np.max(np.abs(ref)), 1e-30)
            lines.append(f"\nmax |grad({r['mode']}) - grad({grads[0]['mode']})| / max |grad| = {diff:.2e}")
    text = "\n".join(lines)
    print(text)
    return rows, text


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=("gradient", "job", "_one"))
    parser.add_argument("--config", default=str(ROOT / "configs/tuning/iaibsmc_hover_d6.toml"))
    parser.add_argument("--steps", type=int, default=30000)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--segment", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--plain-limit", type=int, default=30000)
    parser.add_argument("--mode", default="forward_batch")
    parser.add_argument("--out", default=str(ROOT / "benchmarks"), help="folder of the benchmark's own results")
    parser.add_argument("--job-out", default=str(ROOT / "out" / "tune" / "benchmark"), help="output folder of the job")
    parser.add_argument("--resume", action="store_true", help="resume the job in --job-out")
    parser.add_argument("--rs-seed", type=int, default=1, help="seed of the random search")
    args = parser.parse_args(argv)
    if args.what == "_one":
        print(json.dumps(_one_mode(args)))
        return
    if args.what == "gradient":
        rows, text = gradient_cost(args)
        Path(args.out, "tuning_gradient.md").write_text(text + "\n")
        Path(args.out, "tuning_gradient.json").write_text(json.dumps(rows, indent=1))
        return
    benchmark_job(args)


def benchmark_job(args) -> dict:
    """The default job (timed without its report), random search with the same rollouts, then the report."""
    import datetime
    import math
    import platform

    import numpy as np

    from tuning.config import load_tuning
    from tuning.job import Problem, run
    from tuning.search import random_search
    from tuning.report import write_report

    cfg = load_tuning(args.config)
    out = Path(args.job_out)
    if out.exists() and not args.resume:
        raise SystemExit(f"{out} exists; remove it or pass --resume")
    info = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "cpu count": os.cpu_count(),
            "load average at start": " ".join(f"{x:.2f}" for x in os.getloadavg()), "platform": platform.platform()}
    problem = Problem(cfg)
    started = time.perf_counter()
    result = run(cfg, out, resume=args.resume, report=False, problem=problem)
    tuning_wall = time.perf_counter() - started
    rss_after_tuning = peak_rss_mib()
    validations = sum(1 for r in result.history if r.get("val_loss") is not None)
    started = time.perf_counter()
    found = random_search(cfg, n_candidates=result.steps, n_validate=validations, problem=problem, seed=args.rs_seed)
    rs_wall = time.perf_counter() - started
    gradient_rollouts = result.steps * cfg.batch * len(cfg.scenario_names) + validations * len(cfg.validation_seeds) * len(cfg.scenario_names)
    started = time.perf_counter()
    paths = write_report(cfg, out, result, random_search=found)
    report_wall = time.perf_counter() - started
    summary = json.loads(Path(paths["summary"]).read_text())
    bench = {
        "machine": info, "tuning_wall_s": tuning_wall, "tuning_loop_s": result.elapsed, "steps": result.steps,
        "best_step": result.best_step, "skipped": result.skipped, "stopped_early": result.stopped_early,
        "gradient_rollouts": gradient_rollouts, "random_search_rollouts": found["rollouts"], "random_search_wall_s": rs_wall,
        "random_search_val_loss": found["val_loss"], "gradient_val_loss": result.best_val, "report_wall_s": report_wall,
        "peak_rss_mib": peak_rss_mib(), "peak_rss_after_tuning_mib": rss_after_tuning, "headline": summary["headline"],
        "tuned": summary["tuned"],
        "mean_step_s": float(np.mean([r["seconds"] for r in result.history[2:]])) if len(result.history) > 2 else math.nan,
    }
    Path(args.out, "tuning_job.json").write_text(json.dumps(bench, indent=1, default=float))
    print(json.dumps(bench, indent=1, default=float))
    return bench


if __name__ == "__main__":
    main()
