"""Every notebook runs end to end at small sizes; the default run runs one and checks the others' code.

The code cells are executed in order in one namespace, in-process (no Jupyter kernel needed),
with ``QUADJAX_NOTEBOOK_SMALL=1`` so that each finishes in seconds. The four took 110-170 s of the
default run's 800-1,000 worker-s on 2026-12-25, most of it compiling and drawing what other
tests compile and draw too. So the default run executes 01 (the paper's reproduction: the one
test of ``quadjax.paper.reproduce``'s tables, CSV files and figure set) and, for all four, checks
without running anything what goes stale when the library changes under a notebook: every cell
parses, every import resolves, every ``module.name`` the cells use exists, every call of a library
function binds to its signature, and every repository file a cell names exists. ``-m slow``
(``make test-all``) executes 02-04 too; what they call is tested in test_sweep (the sweep, its
tables, heat maps and best-gains file), test_tuning_job and test_tuning_population (the tuning
job, CMA-ES and Sobol) and test_montecarlo (the studies).
"""

import ast
import inspect
import json
from pathlib import Path

import matplotlib
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))


def code_cells(path: Path) -> list[str]:
    """The source of each code cell of the notebook at ``path``, in order."""
    return ["".join(c["source"]) for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]


def run_notebook(path: Path) -> dict:
    namespace = {"__name__": "__notebook__"}
    for n, source in enumerate(code_cells(path)):
        exec(compile(source, f"{path.name}[cell {n}]", "exec"), namespace)
    return namespace


def check_reproduction(namespace: dict, out: Path) -> None:
    result = namespace["result"]
    assert (out / "table3.csv").read_text().startswith("controller,scenario,metric,ours,paper")
    assert (out / "table4.csv").is_file()
    assert len(result["table3"]) == 4 * 5  # four controllers x five disturbance groups
    assert len(result["figures"]) == 6 + 2 + 4 + 1  # Figs. 3-8, 9-10, 11-14 and the Table III chart
    assert all(p.stat().st_size > 5000 for p in result["figures"])


def check_gain_sweep(namespace: dict, out: Path) -> None:
    rows = (out / "sweep" / "rollouts.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 3 * 2  # header + 3 x 3 grid x 2 seeds
    summary = namespace["summary"]
    assert set(summary) == {"IAIBSMC (Table II)", "IAIBSMC (sweep best)"}
    # The best point of the sweep is at least as good as the paper's point, which is on the grid.
    assert summary["IAIBSMC (sweep best)"]["mse_x"] <= summary["IAIBSMC (Table II)"]["mse_x"] * (1 + 1e-5)


def check_robustness(namespace: dict, out: Path) -> None:
    trials = (out / "distribution" / "trials.csv").read_text().splitlines()
    assert len(trials) == 1 + 4 * 6  # header + 4 controllers x 6 trials
    assert (out / "distribution" / "failure.csv").read_text().startswith("controller,trials,diverged,failed,failure_rate,ci_low,ci_high")
    assert (out / "delay" / "failure_intensity.csv").read_text().startswith("controller,delay_50,ci_low,ci_high,grid_below,grid_above,note")
    assert (out / "distribution" / "envelope.png").stat().st_size > 5000 and (out / "delay" / "failure_rate.png").stat().st_size > 5000


CHECKS = {"01_reproduce_paper.ipynb": check_reproduction, "02_gain_sweep.ipynb": check_gain_sweep, "04_robustness.ipynb": check_robustness}


RUN_BY_DEFAULT = {"01_reproduce_paper.ipynb"}
"""Executed in the default run; the others under ``-m slow``."""


def _executed(path: Path):
    return pytest.param(path, id=path.name, marks=() if path.name in RUN_BY_DEFAULT else pytest.mark.slow)


@pytest.mark.parametrize("path", [_executed(p) for p in NOTEBOOKS])
def test_notebook_runs_small(path, tmp_path, monkeypatch):
    matplotlib.use("Agg")
    monkeypatch.setenv("QUADJAX_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("QUADJAX_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.chdir(path.parent)
    namespace = run_notebook(path)
    assert namespace["SMALL"] is True
    assert any(tmp_path.iterdir()), "the notebook wrote nothing"
    CHECKS.get(path.name, lambda ns, out: None)(namespace, tmp_path)


def _library_calls(trees, modules):
    """(call node, the library object it calls) for every call whose callee is an attribute chain
    rooted at an imported name (``q.simulate_batch``, ``mc.run``, ``reproduce``)."""
    for tree in trees:
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Call, ast.Attribute)) or not isinstance(getattr(node, "ctx", ast.Load()), ast.Load):
                continue
            chain, root = [], node.func if isinstance(node, ast.Call) else node
            while isinstance(root, ast.Attribute):
                chain.append(root.attr)
                root = root.value
            if not (isinstance(root, ast.Name) and root.id in modules):
                continue
            target = modules[root.id]
            for attribute in reversed(chain):
                assert hasattr(target, attribute), f"{root.id}.{'.'.join(reversed(chain))}: no attribute {attribute!r}"
                target = getattr(target, attribute)
            if isinstance(node, ast.Call):
                yield node, target


def _keyword_sets(call, assigned):
    """The keyword arguments of ``call``, one dict per way they can come out: ``**name`` is read
    where the cells assign ``name = dict(...)`` (or ``dict(...) if ... else dict(...)``); None for a
    ``**`` the check cannot read."""
    sets = [{}]
    for keyword in call.keywords:
        if keyword.arg is not None:
            sets = [{**s, keyword.arg: keyword.value} for s in sets]
            continue
        value = assigned.get(keyword.value.id) if isinstance(keyword.value, ast.Name) else None
        branches = [value.body, value.orelse] if isinstance(value, ast.IfExp) else [value]
        if not all(isinstance(b, ast.Call) and isinstance(b.func, ast.Name) and b.func.id == "dict" and not b.args
                   and all(k.arg for k in b.keywords) for b in branches):
            return [None]
        sets = [{**s, **{k.arg: k.value for k in b.keywords}} for s in sets for b in branches]
    return sets


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_code_matches_the_library(path):
    """Without running the notebook: its cells parse, its imports resolve, the library names it uses
    exist, its calls of library functions bind to their signatures, and the files it names exist."""
    sources = code_cells(path)
    assert sources, "a notebook without code"
    trees = [ast.parse(source, f"{path.name}[cell {n}]") for n, source in enumerate(sources)]
    modules: dict = {}
    for tree in trees:
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                exec(compile(ast.Module([node], []), path.name, "exec"), modules)
    modules.pop("__builtins__", None)
    assigned = {t.id: node.value for tree in trees for node in ast.walk(tree) if isinstance(node, ast.Assign) for t in node.targets if isinstance(t, ast.Name)}
    checked = 0
    for call, target in _library_calls(trees, modules):
        if not callable(target) or any(isinstance(a, ast.Starred) for a in call.args):
            continue
        try:
            signature = inspect.signature(target)
        except (TypeError, ValueError):  # a builtin without one
            continue
        for keywords in _keyword_sets(call, assigned):
            if keywords is None:  # ** of something the check cannot read
                break
            try:
                signature.bind(*call.args, **keywords)
            except TypeError as error:
                raise AssertionError(f"{path.name}, line {call.lineno}: {ast.unparse(call)[:120]}: {error}") from None
        else:
            checked += 1
    assert checked >= 5, "the check found almost no library calls: is it looking at the right names?"
    # Repository files named by a relative path from notebooks/ ("../configs/..."; ../out/ is where they write).
    for tree in trees:
        for node in ast.walk(tree):
            named = _repository_path(node, assigned)
            if named is not None and not named.startswith("../out/"):
                assert (path.parent / named).exists(), f"{path.name} names {named}, which does not exist"


def _repository_path(node, assigned):
    """The relative path a node names: a "../..." string, or ``FOLDER / "name"`` where the cells
    assign ``FOLDER = Path("../...")``; None otherwise."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.startswith("../"):
        return node.value
    if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div) and isinstance(node.right, ast.Constant) and isinstance(node.left, ast.Name):
        folder = assigned.get(node.left.id)
        if isinstance(folder, ast.Call) and folder.args and isinstance(folder.args[0], ast.Constant):
            base = _repository_path(folder.args[0], assigned)
            return None if base is None else f"{base}/{node.right.value}"
    return None
