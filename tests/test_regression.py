"""Regression: the Table III values quadjax computes are pinned, so a change that moves them fails loudly.

The fixture holds numbers that quadjax itself produced (seed 0, float32, dt = 1e-3 s, 40 s),
not the paper's. Regenerate it deliberately, after checking why the numbers moved, with

    QUADJAX_REGENERATE=1 .venv/bin/pytest tests/test_regression.py
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from quadjax.paper import HOVER_GROUPS, run_scenarios, controller_gains

FIXTURE = Path(__file__).parent / "fixtures" / "table3.json"
PINNED = ("mse_x", "max_error_x", "overshoot", "rise_time", "settling_time", "peak_U1", "peak_tilt")
# float32 results differ across CPUs / XLA versions by rounding only: a few 1e-5 relative.
# Anything beyond 2e-3 relative is a change in behaviour.
RTOL = 2e-3
# MSE values near zero (d1: ~1e-11 m^2) are rounding noise in float32; compare those absolutely.
ATOL = {"mse_x": 1e-9}


def compute() -> dict:
    # save_every = 10 as notebook 01 at its small size: one program for both in the test run.
    run = run_scenarios(controller_gains("hover"), HOVER_GROUPS, horizon=40.0, seeds=1, save_every=10)
    out = {}
    for i, c in enumerate(run.controllers):
        for j, s in enumerate(run.scenarios):
            out[f"{c}/{s}"] = {m: float(run.metrics[m][i, j, 0]) for m in PINNED}
            out[f"{c}/{s}"]["diverged"] = bool(run.metrics["diverged"][i, j, 0])
    return out


@pytest.fixture(scope="module")
def computed():
    return compute()


def test_table3_regression(computed):
    if os.environ.get("QUADJAX_REGENERATE") == "1":
        FIXTURE.write_text(json.dumps(computed, indent=1, sort_keys=True) + "\n")
        pytest.skip("fixture regenerated")
    stored = json.loads(FIXTURE.read_text())
    assert sorted(stored) == sorted(computed)
    for cell, values in stored.items():
        assert computed[cell]["diverged"] is values["diverged"] is False, cell
        for metric in PINNED:
            np.testing.assert_allclose(computed[cell][metric], values[metric], rtol=RTOL, atol=ATOL.get(metric, 0.0), err_msg=f"{cell} {metric}")


def test_controllers_rank_as_in_the_paper_where_we_agree(computed):
    """Sec. IV-A: under the sine disturbance d4, IAIBSMC < IAIIBC < IAIBC < AIBC in x MSE.

    This ordering is a property of the closed loop that the paper reports and we reproduce;
    under d2 our IAIIBC is slightly worse than IAIBC (see docs/reproduction.md).
    """
    mse = [computed[f"{c}/hover_d4"]["mse_x"] for c in ("IAIBSMC", "IAIIBC", "IAIBC", "AIBC")]
    assert mse == sorted(mse)
