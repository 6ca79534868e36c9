"""The batching layer and the public entry points: N rollouts of ``quadjax.rollout`` side by side.

    rollout            one vehicle, one gain set, one scenario, one seed (a batch of one, padded to two)
    simulate_batch     all combinations of G gain sets, C scenarios, S seeds     -> (G, C, S)
    simulate_flat      N rollouts given gains, scenarios, seeds                  -> (N,)
    simulate_rollouts  N rollouts with everything per rollout (the engine's unit) -> (N,)
    run                N rollouts given as ``rollout.Params``, unjitted (for code that jits
                       around it, such as the tuning loss and its gradients)

Every one of them runs ``run``: the rollouts are split into chunks of at most ``CHUNK`` (a
``lax.map``), and each chunk is one ``rollout.scan`` over time whose step applies the per-rollout
pieces of ``quadjax.rollout`` under ``vmap`` (scan of vmap: the step counter is shared) while the
integrator runs on the whole batch. Everything a step reads or carries is split into scalar
components (``_split``), so each is one contiguous array over the batch and every fused loop XLA
emits is elementwise with unit stride (benchmarks/README.md: 3x over vmap of scan). The jitted
entry points receive the per-rollout vectors already split (``Columns``), so the program does
not copy them into place before its time loop (benchmarks/bench_compile.py). A program compiled
ahead of time, ``simulate_flat.lower(*args, options=options).compile()``, is called with the
arguments ``simulate_flat.arguments(*args, options=options)`` gives (any options of the same
structure). A part of the parameters common to every rollout can be held once, ``Shared``: the
step then computes what depends on it alone once for the batch (``share_common``).

Horizon (``n_steps``), ``save_every`` and the options' structure are static; gains, scenarios,
seeds, vehicles, dt, metric windows and the options' numbers (``controller.tilt_limit``,
``divergence_position_error``: the entry points take the options as a traced pytree,
``tree.register_options``) are traced, so changing them does not recompile.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from quadjax import effects as fx
from quadjax import rollout as ro
from quadjax.closed_loop import Scenario
from quadjax.control import Gains
from quadjax.disturbances import has_noise, noise_period
from quadjax.integrate import INTEGRATORS, packing
from quadjax.params import Vehicle
from quadjax.rollout import SimulationOptions, Timing, TrajectorySample, make_timing  # noqa: F401  (public names)
from quadjax.tree import broadcast, components, tied_to

# Rollouts simulated together in one time loop. Each step runs a few hundred fused loops over
# the batch, each reading a few of the ~300 per-rollout arrays of the step; batches of ~1000
# keep them in the L2 cache (at 10,000 a step is ~1.7x slower per rollout), while much smaller
# batches pay the fixed cost of each loop launch (see benchmarks/README.md). Larger batches run
# as a sequence of such chunks.
CHUNK = 1024
# An accelerator runs one step of the whole batch as a few hundred kernels and needs large
# batches to fill itself: there a chunk is this many rollouts per device (about 1.5 kB each).
ACCELERATOR_CHUNK = 1 << 20


# Rollouts per device at the least: a batch of one compiles to a differently simplified program
# (XLA drops the unit batch dimension) that rounds differently in the last digit (measured: a peak
# tilt of 24.25501 deg alone, 24.25503 in any batch of two or more), so a smaller batch is padded.
# With it a rollout's numbers are the same whatever the batch, chunk or device count around it.
MIN_PER_DEVICE = 2


def _chunk_limit() -> int:
    """Rollouts per device in one time loop: ``CHUNK`` on CPU, ``ACCELERATOR_CHUNK`` elsewhere."""
    return CHUNK if jax.default_backend() == "cpu" else ACCELERATOR_CHUNK


class Columns(tuple):
    """A batched array of shape (N, k, ...) given as its k columns x[:, i], each (N, ...): a leaf
    already split into its components (``_split`` leaves it as it is). The compiled entry points
    receive the per-rollout vectors so (``jit_by_columns``)."""


jax.tree_util.register_pytree_node(Columns, lambda c: (tuple(c), None), lambda _, columns: Columns(columns))


def _is_split(x) -> bool:
    return isinstance(x, (list, Columns))


@jax.tree_util.register_pytree_node_class
class Shared:
    """A part of ``rollout.Params`` that every rollout of the batch has in common, held once, without
    the batch axis (``tree``: that part's pytree as one rollout has it).

    The step does not batch it (``vmap`` with ``in_axes=None``), so whatever the step computes
    from shared parts alone is computed once for the whole batch: with the reference shared
    (``share_common``), the reference sample of each RK4 stage (four sin/cos pairs and
    their derivatives) is a handful of scalar operations per step instead of a fused loop per value
    over the batch, a sixth of the nominal step (benchmarks/README.md, session 17). The numbers
    are those of the batched reference, bit for bit (``tests/test_simulate.py``).
    """

    def __init__(self, tree):
        self.tree = tree

    def tree_flatten(self):
        return (self.tree,), None

    @classmethod
    def tree_unflatten(cls, _, children):
        return cls(children[0])

    def __repr__(self) -> str:
        return f"Shared({self.tree!r})"


def _is_shared(x) -> bool:
    return isinstance(x, Shared)


def map_batched(f, tree):
    """``f`` applied to every batched leaf of ``tree`` (leading axis N); ``Shared`` parts as they are."""
    return jax.tree_util.tree_map(lambda x: x if _is_shared(x) else f(x), tree, is_leaf=_is_shared)


def _batched_leaves(tree) -> list:
    return [x for x in jax.tree_util.tree_leaves(tree, is_leaf=_is_shared) if not _is_shared(x)]


def _in_axes(tree):
    """``vmap``'s in_axes for ``tree``: 0 for its batched leaves, None for its ``Shared`` parts."""
    return jax.tree_util.tree_map(lambda x: None if _is_shared(x) else 0, tree, is_leaf=_is_shared)


def _unshared(tree):
    """``tree`` with every ``Shared`` part replaced by what it holds (inside the vmapped step)."""
    return jax.tree_util.tree_map(lambda x: x.tree if _is_shared(x) else x, tree, is_leaf=_is_shared)


def _over_batch(f, *trees):
    """``vmap`` of ``f`` over the batch axis of the batched leaves of ``trees`` (``Shared`` parts
    unbatched); ``f`` itself, once, where every part is shared."""
    if not any(_batched_leaves(t) for t in trees):
        return f(*trees)
    return jax.vmap(f, in_axes=tuple(_in_axes(t) for t in trees))(*trees)


def share_common(tree):
    """``tree`` with the parts every rollout has in common ``Shared``: the reference and the
    disturbance of every batch of scenarios in it, and every batch of gains, where it is known
    before tracing (concrete arrays) and the same for every rollout (or scenario). (A shared
    disturbance's noise is still each rollout's own: it is drawn from the rollout's key.)

    The public entry points ``simulate_flat`` and ``simulate_batch`` do this to their arguments
    (a sweep and a study hold their one reference so themselves, per job). Parts that differ
    between rollouts, or are traced, stay batched, and give the same numbers.
    """

    def common(tree):
        leaves = jax.tree_util.tree_leaves(tree)
        if not leaves or not all(_concrete(x) and np.ndim(x) >= 1 for x in leaves):
            return None
        if not all(np.all(np.asarray(x) == np.asarray(x)[:1]) for x in leaves):
            return None
        return Shared(jax.tree_util.tree_map(lambda x: x[0], tree))

    def share(part):
        if isinstance(part, Scenario):
            for name in ("reference", "disturbance"):  # the initial state is read once: per rollout
                value = getattr(part, name)
                if not _is_shared(value) and np.ndim(jax.tree_util.tree_leaves(value)[0]) >= 2:
                    shared = common(value)
                    part = part if shared is None else part._replace(**{name: shared})
            return part
        if isinstance(part, Gains) and np.ndim(part.delta) >= 1:
            shared = common(part)
            return part if shared is None else shared
        return part

    return jax.tree_util.tree_map(share, tree, is_leaf=lambda x: isinstance(x, (Scenario, Gains)))


def _split(tree):
    """Every vector leaf as a list of its scalar components (0-d leaves, and ``Columns``, as they are).

    Under ``vmap`` each component is one contiguous array over the batch, so every operation of
    the step is elementwise over the batch: no leaf is a (batch, 6) block that XLA would have to
    transpose or slice across.
    """
    split = lambda x: x if isinstance(x, Columns) or not jnp.ndim(x) else components(x)
    return jax.tree_util.tree_map(split, tree, is_leaf=lambda x: isinstance(x, Columns))


def _join(tree):
    """Inverse of ``_split``: stack the components back into the documented (k,) leaves."""
    return jax.tree_util.tree_map(lambda x: jnp.stack(x) if _is_split(x) else x, tree, is_leaf=_is_split)


def _columnwise(f, shared: int = 0, result=_split):
    """``f`` over the batch: its arguments held split (``_split``), its result passed through
    ``result`` (split too, by default), ``f`` itself written for one rollout on the documented
    shapes. The last ``shared`` arguments (the step counter, a stage's time) are the same for
    the whole batch and stay unbatched."""

    def over_batch(*args):
        batched, common = args[: len(args) - shared], args[len(args) - shared :]
        one = lambda *b: result(f(*(_unshared(_join(x)) for x in b), *common))
        return _over_batch(one, *batched)

    return over_batch


def _batch_devices():
    """The local devices a batch is split over: all of them in a single-process run, else none
    (under JAX's multi-process runtime ``engine`` places each process's chunk itself)."""
    devices = jax.local_devices()
    return devices if len(devices) > 1 and jax.process_count() == 1 else None


def batch_device_count() -> int:
    """The devices ``run`` splits a batch over (1 when it runs on one)."""
    return len(_batch_devices() or [None])


def _along(devices, axis: int):
    """Constrain every leaf of a tree to be split over ``devices`` along ``axis``."""
    mesh = Mesh(np.array(devices), ("batch",))

    def constrain(x):
        spec = PartitionSpec(*([None] * axis), "batch")
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))

    return lambda tree: map_batched(constrain, tree)


def run(p: ro.Params, dt, options: SimulationOptions):
    """N rollouts, every leaf of ``p`` with leading axis N: (metrics dict of (N,) arrays,
    trajectory with leading axes (N, n_steps // save_every) or None).

    With D > 1 local devices (``quadjax.use_all_cores``) the batch is split over them, each
    device running its share of every step; nothing crosses devices inside the time loop. N
    above ``CHUNK`` rollouts per device (on CPU; ``ACCELERATOR_CHUNK`` on a GPU) runs as C equal chunks (``lax.map``) of a multiple of
    8 D rollouts, padded with copies of the last rollout (dropped from the results). Chunk c
    holds rollouts c, c + C, c + 2 C, ..., so a batch sharded over devices along N stays
    sharded along every chunk. A device gets at least ``MIN_PER_DEVICE`` rollouts (a batch of one
    is padded to two).
    """
    n = _batched_leaves(p)[0].shape[0]
    devices = _batch_devices()
    d = len(devices) if devices else 1
    limit = _chunk_limit()
    if d == 1 and MIN_PER_DEVICE <= n <= limit:
        return _chunk(p, dt, options)
    count = -(-n // (limit * d))
    size = -(-n // (8 * d * count)) * 8 * d if count > 1 else max(-(-n // d), MIN_PER_DEVICE) * d
    padded = count * size

    pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], padded - n, axis=0)]) if padded > n else x
    to_chunks = lambda x: jnp.swapaxes(jnp.reshape(x, (size, count) + x.shape[1:]), 0, 1)

    def from_chunks(x):
        return jnp.reshape(jnp.swapaxes(x, 0, 1), (padded,) + x.shape[2:])[:n]

    p = map_batched(pad, p)
    if devices:  # split in contiguous blocks: each device's rollouts stay on it through the reshape
        p = _along(devices, 0)(p)
    chunks = map_batched(to_chunks, p)
    if devices:
        chunks = _along(devices, 1)(chunks)
    if count == 1:
        metrics, saved = _chunk(map_batched(lambda x: x[0], chunks), dt, options)
        unchunk = lambda x: x[:n]
    else:
        # lax.map maps every leaf it is given: the shared parts reach each chunk as constants.
        holes = jax.tree_util.tree_map(lambda x: Shared(None) if _is_shared(x) else x, chunks, is_leaf=_is_shared)
        fill = lambda q: jax.tree_util.tree_map(lambda h, x: x if _is_shared(x) else h, q, chunks, is_leaf=_is_shared)
        metrics, saved = jax.lax.map(lambda q: _chunk(fill(q), dt, options), holes)
        unchunk = from_chunks
    return jax.tree_util.tree_map(unchunk, metrics), (None if saved is None else jax.tree_util.tree_map(unchunk, saved))


_PACKED = ("state", "measurements")
"""The parts of the carry that cross steps packed (``integrate.packing``): the state and the
sensors' delay line. Left split, the line's shift by one sample was 72 copies and small fused
loops a step, about 0.1 x the nominal step (benchmarks/README.md, session 19)."""


def _chunk(p: ro.Params, dt, options: SimulationOptions):
    """N rollouts in one scan over time (see the module docstring)."""
    columns = jax.vmap(_split, in_axes=(_in_axes(p),), out_axes=_in_axes(p))(p)  # computed once, before the loop
    # A fresh noise sample is due at the multiples of the common hold period when there is one,
    # else at every step (drawing at a step inside an interval gives back the held sample). Both
    # reductions over the batch happen once, before the loop: a sharded batch then runs its
    # time loop without any communication between devices. ``lax.cond`` on a flag shared by the
    # batch really skips the draw (threefry and an inverse erf), which costs more than the rest
    # of the disturbance.
    disturbances = p.scenario.disturbance
    periods = _over_batch(lambda d: noise_period(_unshared(_join(d)), dt), disturbances)
    period = jnp.where(jnp.min(periods) == jnp.max(periods), jnp.min(periods), 1)
    noisy = jnp.any(_over_batch(lambda d: has_noise(_unshared(_join(d))), disturbances))
    draw = _columnwise(lambda q, k: ro.draw_noise(q, k, dt), shared=1)
    draw_wind = _columnwise(lambda q, k: ro.draw_wind_noise(q, k, dt, options), shared=1)
    draw_sensors = _columnwise(lambda stream: fx.sensor_noise(stream, jnp.result_type(dt)))
    when_due = lambda k, hold, fresh, held: fresh() if hold == 1 else jax.lax.cond(k % hold == 0, fresh, lambda: held)

    def refresh(carry, k):
        carry = carry._replace(noise=jax.lax.cond(noisy & (k % period == 0), lambda: draw(columns, k), lambda: carry.noise))
        e = options.effects
        if e.wind:
            wind = when_due(k, e.wind_hold, lambda: draw_wind(columns, k), carry.effects_noise[0])
            carry = carry._replace(effects_noise=(wind, carry.effects_noise[1]))
        if e.sensors:
            stream, sample = when_due(k, e.sensor_hold, lambda: draw_sensors(carry.sensor_stream),
                                      (carry.sensor_stream, carry.effects_noise[1]))
            carry = carry._replace(effects_noise=(carry.effects_noise[0], sample), sensor_stream=stream)
        return carry

    # The state and the delay line cross steps packed as the integrator packs the state (a few
    # (8, N) arrays, ``_PACKED``): the update that keeps or replaces them then runs as a few fused
    # loops, in place, instead of one per component plus a copy. (Packing the metrics as well
    # measured slightly slower, and the sensors' stream and held noise 7 x slower.)
    carry0 = _columnwise(lambda q: ro.init(q, dt, options))(columns)
    packings = {name: packing(getattr(carry0, name)) for name in _PACKED}
    pack = lambda c: c._replace(**{name: packings[name][0](getattr(c, name)) for name in _PACKED})
    unpack = lambda c: c._replace(**{name: packings[name][1](getattr(c, name)) for name in _PACKED})
    # The step's inputs and vector field are each called twice, for the workspace's shapes below
    # and in the step, on arguments of the same shapes: jitted, they are traced once (the second
    # call reuses the first's jaxpr; XLA inlines them, so the program is the same). That is a
    # fifth of the rollout's tracing and lowering (benchmarks/README.md, session 23).
    step_inputs = jax.jit(_columnwise(lambda c, q, k: ro.step_inputs(c, k, q, dt, options), shared=1))
    # The carry stays split; the trajectory sample is stored as documented, (N, ...) per leaf.
    finish = _columnwise(lambda c, q, y, out, d, k: ro.finish_step(c, k, q, dt, options, y, out, d), shared=1,
                         result=lambda r: (_split(r[0]), r[1]))
    one_field = jax.jit(_columnwise(lambda q, d, h, y, tau: ro.vector_field(q, options, d, h)(tau, y), shared=1))
    integrator = INTEGRATORS[options.integrator]

    def inputs_and_field(carry, cols, k):
        """(D of step k, the closed loop's vector field over it, the carry with the step's effects inputs)."""
        disturbance, held, carry = step_inputs(carry, cols, k)
        return disturbance, lambda tau, y: one_field(cols, disturbance, held, y, tau), carry

    def step(carry_and_workspace, k):
        carry, workspace = carry_and_workspace
        carry = unpack(carry)
        cols = columns
        if options.reverse_mode:
            carry = carry._replace(state=ro.finite_cotangent(carry.state))
            cols = ro.finite_cotangent(columns)
        carry = refresh(carry, k)
        disturbance, field, carry = inputs_and_field(carry, cols, k)
        proposed, out, workspace = integrator.step(field, k * dt, carry.state, dt, workspace)
        new, saved = finish(carry, cols, proposed, out, disturbance, k)
        return (pack(new), workspace), saved

    # The integrator's scratch buffers cross steps with the carry (``integrate.Integrator``);
    # their shapes come from the vector field of step 0 (jitted above: the step reuses its trace).
    def workspace_of(carry):
        _, field, carry = inputs_and_field(carry, columns, jnp.zeros((), jnp.int32))
        return integrator.workspace(field, jnp.zeros((), jnp.result_type(dt)), carry.state)

    workspace0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(workspace_of, carry0))

    # The first carry is tied to the gains (``tree.tied_to``): under jvp or vmap of the whole
    # rollout (forward-mode gradients, the tuner's candidates) scan's fixed point over the carry
    # then holds after one pass over the step (a forward-mode gradient traces in half the time).
    (final, _), saved = ro.scan(step, tied_to((pack(carry0), workspace0), columns.gains), options)
    metrics = _columnwise(lambda c, q: ro.finalize(c, q, dt, options), result=lambda r: r)(unpack(final), columns)
    if saved is not None:
        saved = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 1, 0), saved)  # (T, N, ...) -> (N, T, ...)
    return metrics, saved


# --- building the per-rollout parameters --------------------------------------------------------


def params(gains: Gains, scenarios: Scenario, seeds, vehicles: Vehicle, models: Vehicle, windows, options: SimulationOptions,
           effects: fx.Effects | None = None) -> ro.Params:
    """``rollout.Params`` of N rollouts, every argument with leading axis N (``windows``: a
    ``MetricWindows`` of (N, 2) leaves) except parts given ``Shared``; neutral effects where
    ``options`` compiles effects in but none are given; effects given while none is compiled in
    are refused."""
    n = jnp.shape(seeds)[0]
    if not options.effects.active:
        if effects is not None:
            raise ValueError("effects were given, but options.effects compiles none in (see quadjax.effects.EffectOptions)")
    elif effects is None:
        effects = broadcast(fx.no_effects(), n)
    return ro.Params(gains, scenarios, keys(seeds), vehicles, models, windows, effects)


def keys(seeds) -> jax.Array:
    """One ``jax.random`` key per integer seed (uint32)."""
    return jax.vmap(jax.random.key)(jnp.asarray(seeds, dtype=jnp.uint32))


# --- public entry points ------------------------------------------------------------------------


def _concrete(x) -> bool:
    return isinstance(x, np.ndarray) or (isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer))


def as_columns(tree, batched: bool = True):
    """Every concrete array leaf of two or more axes as ``Columns`` (host NumPy slices; with
    ``batched=False`` not these), and every concrete vector in a ``Shared`` part as ``Columns`` of
    its scalars; the rest as it is. The compiled program then receives each per-rollout component
    (each shared scalar) as its own argument instead of copying it out of a block in a loop of its
    own: a quarter fewer fused loops in the default program, a sixth less XLA compilation
    (benchmarks/bench_compile.py)."""

    key = lambda x: jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)

    def split(x, axes: int):  # (N, k, ...) -> k arrays (N, ...); a shared (k,) -> k scalars
        if _concrete(x) and (np.ndim(x) >= 2 if axes == 2 else np.ndim(x) == 1) and not key(x):
            host = np.asarray(x)
            return Columns(host[:, i] if axes == 2 else host[i] for i in range(host.shape[axes - 1]))
        return x

    def columns(x):
        if _is_shared(x):
            return Shared(jax.tree_util.tree_map(lambda v: split(v, 1), x.tree, is_leaf=lambda v: isinstance(v, Columns)))
        return split(x, 2) if batched else x

    return jax.tree_util.tree_map(columns, tree, is_leaf=lambda x: isinstance(x, (Columns, Shared)))


class jit_by_columns:
    """``jax.jit(fun, static_argnames=...)`` whose array arguments travel as ``as_columns``
    (``lower`` and ``_cache_size`` as jit's; ``fun`` must take ``Columns`` leaves, as
    ``run`` does). Traced arguments (a call under an outer jit or a transformation) pass
    unchanged, and the program splits them itself. With ``share``, the parts the arguments'
    rollouts have in common are ``Shared`` first (``share_common``); with ``columns=False`` only
    the shared parts travel as columns."""

    def __init__(self, fun, static_argnames=(), share: bool = False, columns: bool = True):
        self._jitted = jax.jit(fun, static_argnames=static_argnames)
        self._share, self._columns = share, columns
        functools.update_wrapper(self, fun)

    def arguments(self, *args, **kwargs) -> tuple:
        """(args, kwargs) as the compiled program takes them: ``self.lower(*args, **kwargs).compile()``
        is called with ``*a, **k`` where ``a, k = self.arguments(*args, **kwargs)``."""
        if self._share:
            args, kwargs = share_common((args, kwargs))
        return as_columns(args, self._columns), as_columns(kwargs, self._columns)

    def __call__(self, *args, **kwargs):
        args, kwargs = self.arguments(*args, **kwargs)
        return self._jitted(*args, **kwargs)

    def lower(self, *args, **kwargs):
        args, kwargs = self.arguments(*args, **kwargs)
        return self._jitted.lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return self._jitted._cache_size()


# Not by columns: its grid broadcasts each component to the N rollouts in a loop of its own either way.
@functools.partial(jit_by_columns, share=True, columns=False)
def simulate_batch(gains: Gains, scenarios: Scenario, seeds, vehicle: Vehicle, model: Vehicle, timing: Timing, options: SimulationOptions):
    """All combinations: gains with leading axis G, scenarios with leading axis C, S integer seeds.

    Returns (metrics, trajectory): every metric has shape (G, C, S); the trajectory (or None)
    has leading axes (G, C, S, n_steps // save_every). A reference or disturbance common to the C
    scenarios, and a single gain set (G = 1), are held once (``share_common``).
    """
    seeds = jnp.asarray(seeds)
    G = 1 if _is_shared(gains) else jax.tree_util.tree_leaves(gains)[0].shape[0]  # one gain set is held once
    C = _batched_leaves(scenarios)[0].shape[0]
    S = seeds.shape[0]
    n = G * C * S
    grid = lambda tree, axis: map_batched(
        lambda x: jnp.reshape(jnp.broadcast_to(jnp.expand_dims(x, [a for a in range(3) if a != axis]), (G, C, S) + x.shape[1:]), (n,) + x.shape[1:]),
        tree,
    )
    p = params(grid(gains, 0), grid(scenarios, 1), grid(seeds, 2), broadcast(vehicle, n), broadcast(model, n),
               broadcast(timing.windows, n), options)
    metrics, saved = run(p, timing.dt, options)
    unflat = lambda x: jnp.reshape(x, (G, C, S) + x.shape[1:])
    return jax.tree_util.tree_map(unflat, metrics), (None if saved is None else jax.tree_util.tree_map(unflat, saved))


@functools.partial(jit_by_columns, share=True)
def simulate_flat(gains: Gains, scenarios: Scenario, seeds, vehicle: Vehicle, model: Vehicle, timing: Timing, options: SimulationOptions):
    """N independent rollouts: gains, scenarios and seeds all with the same leading axis N (a
    reference, disturbance or gain set common to all of them is held once: ``share_common``)."""
    n = jnp.shape(seeds)[0]
    p = params(gains, scenarios, seeds, broadcast(vehicle, n), broadcast(model, n), broadcast(timing.windows, n), options)
    return run(p, timing.dt, options)


@jit_by_columns
def simulate_rollouts(gains: Gains, scenarios: Scenario, seeds, vehicles: Vehicle, models: Vehicle, timing: Timing, options: SimulationOptions,
                      effects: fx.Effects | None = None):
    """N independent rollouts with everything per rollout: gains, scenarios, seeds, simulated
    vehicles, the controllers' models and (optionally) the effects' parameters all have the same
    leading axis N (the engine's unit), except parts given as ``Shared`` (a job's reference, a
    chunk's one gain set), which are used as given: the engine's jobs decide what to share, so
    that every chunk runs the same program."""
    # One timing for the batch: its metric windows are held once (``Shared``), so that whether a
    # step lies in a window is one scalar test per step, not a compare per rollout.
    return run(params(gains, scenarios, seeds, vehicles, models, Shared(timing.windows), options, effects), timing.dt, options)


def rollout(gains: Gains, scenario: Scenario, key: jax.Array, vehicle: Vehicle, model: Vehicle, timing: Timing,
            options: SimulationOptions, effects: fx.Effects | None = None):
    """One closed-loop rollout: (metrics dict of scalars, trajectory or None), run as a batch of one
    (padded to two: ``MIN_PER_DEVICE``, so its numbers equal those of the same rollout in any batch).

    key: the rollout's ``jax.random.key``. A rollout whose state turns non-finite, whose
    commands do, or that tilts past 90 degrees is frozen at its last valid state and flagged
    ``diverged`` (with ``divergence_time``), so its metrics stay finite and never poison a batch;
    aggregates must leave flagged rollouts out. The trajectory, when ``save_every > 0``, holds
    the state at t = 0, save_every dt, 2 save_every dt, ...
    """
    one = lambda tree: None if tree is None else broadcast(tree, 1)
    # Its reference, disturbance and gains are shared, as a batch's common ones are (the same numbers).
    scenario = Scenario(Shared(scenario.reference), Shared(scenario.disturbance), one(scenario.initial_position),
                        one(scenario.initial_velocity))
    p = ro.Params(Shared(gains), scenario, jnp.asarray(key)[None], one(vehicle), one(model), one(timing.windows), one(effects))
    if not options.effects.active and effects is not None:
        raise ValueError("effects were given, but options.effects compiles none in (see quadjax.effects.EffectOptions)")
    if options.effects.active and effects is None:
        p = p._replace(effects=broadcast(fx.no_effects(), 1))
    metrics, saved = run(p, timing.dt, options)
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)
    return first(metrics), (None if saved is None else first(saved))
