"""Where the test suite's time goes: a pytest plugin, and the report of what it recorded.

Run the suite with the plugin (``benchmarks`` on the path), then the report:

    PYTHONPATH=benchmarks .venv/bin/pytest -n 2 --dist loadgroup -p no:cacheprovider -p suite_profile
    .venv/bin/python benchmarks/suite_profile.py [DIR]

Each pytest process (the xdist workers, or the one process without ``-n``) writes
``DIR/events_<worker>.tsv`` (default DIR: ``out/suite_profile``, or ``QUADJAX_SUITE_PROFILE``):

- per test, the seconds of JAX's own duration events (``jax.monitoring``): tracing to a jaxpr,
  lowering to MLIR, XLA's backend compilation, loads from the persistent compilation cache;
- every trace of a rollout's time loop (``quadjax.rollout.scan``): its static options without the
  horizon, its ``n_steps`` and ``save_every``, and the shapes of its first carry, i.e. which
  distinct rollout programs the suite builds and which of them differ only in the horizon.

The CLI subprocesses that some tests start are not recorded (their own compilations included).
The report prints the totals, the modules and tests that compile most, and the program census.
Session 11 (benchmarks/README.md) used it; it is not part of the test suite.
"""

from __future__ import annotations

import collections
import importlib
import os
import re
import sys
from pathlib import Path

_DIR = Path(os.environ.get("QUADJAX_SUITE_PROFILE", "out/suite_profile"))
_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load",
}
_current = {"test": "<collection>"}
_rows: list[tuple[str, ...]] = []


def pytest_configure(config):
    import jax.monitoring

    def on_duration(event, duration, **_):
        if event in _EVENTS:
            _rows.append(("event", _current["test"], _EVENTS[event], f"{duration:.4f}"))

    jax.monitoring.register_event_duration_secs_listener(on_duration)

    rollout = importlib.import_module("quadjax.rollout")  # the module (``quadjax.rollout`` the attribute is the function)
    original = rollout.scan

    def scan(step_fn, carry0, options):
        static = re.sub(r"n_steps=\d+, save_every=\d+, ", "", repr(options))
        shapes = sorted({f"{x.dtype}{tuple(x.shape)}" for x in jax.tree_util.tree_leaves(carry0)})
        _rows.append(("program", _current["test"], static, str(options.n_steps), str(options.save_every), " ".join(shapes)))
        return original(step_fn, carry0, options)

    rollout.scan = scan


def pytest_runtest_setup(item):
    _current["test"] = item.nodeid


def pytest_unconfigure(config):
    _DIR.mkdir(parents=True, exist_ok=True)
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    text = "".join("\t".join(row) + "\n" for row in _rows)
    (_DIR / f"events_{worker}.tsv").write_text(text)


def report(folder: Path) -> None:
    per_test = collections.defaultdict(collections.Counter)
    programs = []
    for path in sorted(folder.glob("events_*.tsv")):
        for line in path.read_text().splitlines():
            kind, test, *rest = line.split("\t")
            if kind == "event":
                per_test[test][rest[0]] += float(rest[1])
            else:
                programs.append(tuple(rest))
    total = collections.Counter()
    per_module = collections.defaultdict(collections.Counter)
    for test, seconds in per_test.items():
        total.update(seconds)
        per_module[test.split("::")[0]].update(seconds)
    kinds = ("compile", "trace", "lower", "cache_load")
    print("seconds in the pytest processes: " + ", ".join(f"{k} {total[k]:.1f}" for k in kinds))
    print("\nmodules by XLA compilation (compile, trace, lower s):")
    for module, s in sorted(per_module.items(), key=lambda kv: -kv[1]["compile"])[:15]:
        print(f"  {s['compile']:7.1f} {s['trace']:6.1f} {s['lower']:6.1f}  {module}")
    print("\ntests by XLA compilation:")
    for test, s in sorted(per_test.items(), key=lambda kv: -kv[1]["compile"])[:15]:
        print(f"  {s['compile']:7.1f} {s['trace']:6.1f} {s['lower']:6.1f}  {test}")
    distinct = set(programs)
    without_horizon = {(static, every != "0", shapes) for static, n, every, shapes in distinct}
    print(f"\nrollout time loops traced: {len(programs)}; distinct programs {len(distinct)}, "
          f"{len(without_horizon)} if the horizon were traced; {len({p[0] for p in distinct})} distinct option sets")


if __name__ == "__main__":
    report(Path(sys.argv[1]) if len(sys.argv) > 1 else _DIR)
