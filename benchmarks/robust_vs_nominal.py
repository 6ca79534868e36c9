"""Robust-tuned against nominal-tuned gains on the default Monte Carlo study (issue 10, item 6).

Two tuning jobs that differ only in what they train on, both in the study's model (ideal rotors,
no tilt limit) with the same gains, bounds, loss and CMA-ES training budget (19,200 rollouts):

    robust    configs/tuning/iaibsmc_hover_d6_robust.toml: the study's uncertainty (its blocks,
              drawn with seed 1), CVaR of the worst 25 % of seeds, 75 generations x 32 x 8 seeds
    nominal   the same file without the random-input blocks (Table I vehicle, hover_d6's own noise),
              mean over seeds, the default job's 150 generations x 64 x 2 seeds

written into OUT and run with ``quadjax tune`` (skipped when their tuned_gains.toml exists; a
killed job resumes). Then the gains fly the default study (configs/studies/hover_d6_distribution.toml,
drawn with its own seed 0: vehicles, wind and noise the robust job never saw) at ``--trials``
trials each, as controllers of one study (common random numbers: trial t is the same vehicle,
wind and noise for every gain set). ``--also NAME=FILE`` adds another gains file (e.g. the
default job's, tuned within rotor and tilt limits). Writes OUT/study/ (the study's own results:
aggregate.csv, trials.csv, plots) and OUT/robust_vs_nominal.md: failure rate (the study's rule)
with its 95 % Wilson interval, divergences, x MSE (20-30 s) median, p95, p99 and worst over the
rollouts that did not diverge, peak tilt p95.

    .venv/bin/python benchmarks/robust_vs_nominal.py OUT [--trials 10000] [--also default_job=out/tune/iaibsmc_hover_d6/tuned_gains.toml]

On 2 quiet cores: about 7 minutes (nominal job), 21 (robust job) and 4.5 per 10,000 trials of a gain set.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
STUDY = ROOT / "configs" / "studies" / "hover_d6_distribution.toml"
ROBUST_JOB = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6_robust.toml"
DEFAULT_JOB = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6.toml"
RANDOM_BLOCKS = ("sampling", "uncertainty", "disturbance", "wind", "sensors")


def job_tables(out: Path) -> dict:
    """{"nominal": table, "robust": table}: the robust job, and the same without its random inputs
    with the default job's seeds and optimizer (CMA-ES 150 x 64 on 2 seeds)."""
    robust = tomllib.loads(ROBUST_JOB.read_text())
    default = tomllib.loads(DEFAULT_JOB.read_text())
    nominal = {k: v for k, v in robust.items() if k not in RANDOM_BLOCKS}
    nominal["loss"] = {k: v for k, v in robust["loss"].items() if k != "cvar"}
    nominal["seeds"], nominal["optimizer"] = default["seeds"], default["optimizer"]
    nominal["description"] = "IAIBSMC hover_d6 in the default study's model (ideal rotors), nominal vehicle: robust_vs_nominal's baseline"
    tables = {"nominal": nominal, "robust": robust}
    for name, table in tables.items():
        table["output"] = {"dir": str(out / f"tune_{name}")}
        table["report"] = {"enabled": False}
    return tables


def study_table(gains: list, trials: int) -> dict:
    table = tomllib.loads(STUDY.read_text())
    table["controller"] = {"gains_file": [str(g) for g in gains]}
    table["sampling"] = {**table.get("sampling", {}), "trials": trials}
    return table


def rows(analysis) -> list:
    out = []
    for c, name in enumerate(analysis.study.controllers):
        failure = next(r for r in analysis.failure if r[0] == name)
        ok = ~analysis.diverged[c, 0]
        mse = analysis.metrics["mse_x"][c, 0][ok]
        tilt = analysis.metrics["peak_tilt"][c, 0][ok]
        q = (lambda v, p: float(np.percentile(v, p)) if v.size else float("nan"))
        out.append({"gains": name, "trials": failure[2], "diverged": failure[3], "failed": failure[4], "rate": failure[5],
                    "low": failure[6], "high": failure[7], "median": q(mse, 50), "p95": q(mse, 95), "p99": q(mse, 99),
                    "worst": float(mse.max()) if mse.size else float("nan"), "tilt_p95": q(tilt, 95)})
    return out


def markdown(variant: str, rule: str, table: list, seconds: float) -> str:
    lines = [f"### {variant}", "", f"Failure: {rule}. {seconds:.0f} s wall.", "",
             "| gains | trials | diverged | failed | failure rate (95 % CI) | x MSE median | p95 | p99 | worst | peak tilt p95 (deg) |",
             "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
    for r in table:
        lines.append(f"| {r['gains']} | {r['trials']:,} | {r['diverged']} | {r['failed']} | {100 * r['rate']:.2f} % "
                     f"({100 * r['low']:.2f}-{100 * r['high']:.2f} %) | {r['median']:.3e} | {r['p95']:.3e} | {r['p99']:.3e} | "
                     f"{r['worst']:.3e} | {r['tilt_p95']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--trials", type=int, default=10_000)
    parser.add_argument("--also", action="append", default=[], metavar="NAME=FILE", help="another gains file to fly")
    args = parser.parse_args(argv)

    import quadjax

    quadjax.use_all_cores()  # as the CLI does: the study's rollouts over every core
    from quadjax.io import toml_text
    from quadjax.montecarlo import run_study

    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    report = ["# Robust-tuned against nominal-tuned gains on the default study", ""]
    sources = {}
    for name, table in job_tables(out).items():
        config = out / f"{name}_job.toml"
        config.write_text(toml_text(table))
        folder = Path(table["output"]["dir"])
        if not (folder / "tuned_gains.toml").exists():
            started = time.perf_counter()
            command = [sys.executable, "-m", "quadjax", "tune", str(config), "--out", str(folder)]
            subprocess.run(command + (["--resume"] if (folder / "checkpoint.npz").exists() else []), check=True)
            report.append(f"- {name} job: {time.perf_counter() - started:.0f} s wall ({config.name})")
        sources[f"{name}_tuned"] = folder / "tuned_gains.toml"
    for item in args.also:
        name, _, path = item.partition("=")
        sources[name] = Path(path)
    gains = []
    for label, path in sources.items():
        if not path.exists():
            sys.exit(f"robust_vs_nominal: {path} does not exist")
        target = out / f"{label}.toml"  # a gains file's name labels its rows
        if path.resolve() != target:
            shutil.copyfile(path, target)
        gains.append(target)
    folder = out / "study"
    config = out / "study.toml"
    config.write_text(toml_text(study_table(gains, args.trials)))
    started = time.perf_counter()
    _, analysis = run_study(config, folder, resume=(folder / "chunks").exists())
    seconds = time.perf_counter() - started
    report += ["", markdown(f"default study, {args.trials:,} trials per gain set", analysis.study.failure.describe(),
                            rows(analysis), seconds)]
    (out / "robust_vs_nominal.md").write_text("\n".join(report))
    print(report[-1])
    print(f"wrote {out / 'robust_vs_nominal.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
