"""The four controllers tuned by the same job (issue 10, item 5): docs/tuning.md's comparison table.

Every controller gets the default tuning job (configs/tuning/iaibsmc_hover_d6.toml: the same
limits, loss and seeds, and the bounds it had when the table was made: ``BOUNDS``, where
lambda_{i+1} stops at 100; the default job's bound is 300 since session 13) with CMA-ES at the same budget (``--generations`` x 64
candidates), from its own Table II column, tuning the gains its law uses (a gain that is zero in
Table II stays zero: the controller keeps its structure):

    AIBC, IAIBC   c_i (x y, phi theta), c_{i+1} (x y, z, phi theta), lambda_i (x y), gamma (x y, z, phi theta)
    IAIIBC        the same and lambda_{i+1} (x y)
    IAIBSMC       the default job's 13: c_i, lambda_i, lambda_{i+1}, gamma, epsilon, k

(IAIBC differs from AIBC by its beta K term, beta kept at Table II's 0.004 like every job here.)
For each scenario (hover_d6 with the hover column, ellipse_d6 with the tracking column) it writes
the configs into OUT, runs ``quadjax tune`` on each and then ``benchmarks/tuning_heldout.py`` (the
tuned gains and Table II on the 256 held-out seeds, at the scenario's own horizon).

    .venv/bin/python benchmarks/compare_controllers.py OUT [--scenarios hover_d6,ellipse_d6] [--generations 50]
    .venv/bin/python benchmarks/compare_controllers.py OUT --dry-run     # write and check the configs only

About 3 minutes per job on 2 quiet cores at 50 generations, plus about a minute per held-out run.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_JOB = ROOT / "configs" / "tuning" / "iaibsmc_hover_d6.toml"
BOUNDS = {"c_i": [0.1, 20.0], "c_next": [0.1, 100.0], "lambda_i": [0.01, 20.0], "lambda_next": [0.05, 100.0],
          "gamma": [0.5, 500.0], "epsilon": [0.0, 10.0], "k": [0.1, 100.0]}
AXES = {"c_i": ["x y", "phi theta"], "c_next": ["x y", "z", "phi theta"], "lambda_i": ["x y"], "lambda_next": ["x y"],
        "gamma": ["x y", "z", "phi theta"], "epsilon": ["x y", "z", "phi theta"], "k": ["x y", "z", "phi theta"]}
TUNED = {"AIBC": ("c_i", "c_next", "lambda_i", "gamma"), "IAIBC": ("c_i", "c_next", "lambda_i", "gamma"),
         "IAIIBC": ("c_i", "c_next", "lambda_i", "lambda_next", "gamma"),
         "IAIBSMC": ("c_i", "lambda_i", "lambda_next", "gamma", "epsilon", "k")}
COLUMN = {"hover_d6": "hover", "ellipse_d6": "tracking"}


def job_table(controller: str, scenario: str, generations: int, out: Path) -> dict:
    table = tomllib.loads(DEFAULT_JOB.read_text())
    table.update(
        description=f"{controller} on {scenario} within the limits: four-controller comparison, CMA-ES {generations} x 64",
        scenario=[scenario],
        controller={"preset": controller, "column": COLUMN[scenario]},
        parameters={name: {"axes": AXES[name], "bounds": BOUNDS[name]} for name in TUNED[controller]},
        optimizer={"method": "cmaes", "population": 64, "steps": generations, "survivors": 2, "sigma": 0.3},
        output={"dir": str(out)},
        report={"enabled": False},
    )
    table["loss"] = {**table["loss"], "scenario_weights": {scenario: 1.0}}
    return table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--scenarios", default="hover_d6,ellipse_d6")
    parser.add_argument("--generations", type=int, default=50)
    parser.add_argument("--dry-run", action="store_true", help="write the configs and check them, run nothing")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from quadjax.io import toml_text
    from tuning.config import load_tuning

    args.out.mkdir(parents=True, exist_ok=True)
    bin_dir = Path(sys.executable).parent
    for scenario in args.scenarios.split(","):
        for controller in TUNED:
            name = f"{controller.lower()}_{scenario}"
            config = args.out / f"{name}.toml"
            config.write_text(toml_text(job_table(controller, scenario, args.generations, args.out / name)))
            cfg = load_tuning(config)  # refused here, before anything runs, if the table is wrong
            print(f"{config}: {cfg.spec.size} gains ({', '.join(cfg.spec.labels)})", flush=True)
            if args.dry_run:
                continue
            subprocess.run([str(bin_dir / "quadjax"), "tune", str(config)], check=True)
            table = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tuning_heldout.py"), str(config),
                                    str(args.out / name), "--label", f"{controller} CMA-ES {args.generations} x 64"],
                                   check=True, capture_output=True, text=True).stdout
            (args.out / f"{name}_heldout.md").write_text(table)
            print(table, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
