"""The one sampler contract of the zoo: a result type, a block runner, a numpyro-kernel driver, seeds.

Every sampler in ``spatialzoo.inference`` returns (or can be turned into) a :class:`Draws`; the zoo adapters
turn a ``Draws`` into arviz with :meth:`Draws.to_inference_data`.

API
---
``Draws(posterior, sample_stats, attrs, last_state=None, extra={})`` (a NamedTuple)
    ``posterior`` and ``sample_stats``: dicts of numpy arrays shaped (chain, draw, ...); ``attrs``: JSON-able
    scalars with at least ``sampling_seconds`` (warm-up and kept draws, compilation excluded where the sampler
    can separate it) and ``compile_seconds`` (0.0 when nothing is compiled), plus ``interrupted`` (0/1) where a
    KeyboardInterrupt can cut a run short. ``last_state``: the sampler's state after the last iteration (per
    chain; what a resumed run starts from), like numpyro's ``MCMC.last_state``; ``extra``: a sampler's outputs
    that are not per-draw arrays (e.g. values kept per draw, the twin's raw numpyro sites). ``draws[name]``
    looks a variable up in posterior, then sample_stats, then attrs. A chapter may subclass ``Draws`` to add
    read-only properties naming these fields in its own terms (``inference.scene.SceneDraws``). numpyro
    samplers name their statistics as ``az.from_numpyro`` does (``acceptance_rate``, ``step_size``,
    ``tree_depth``, ``n_steps``, ``diverging``, ``energy``, ``lp``); variables on the exact model's scale are
    added to the dicts after those.
    ``draws.to_inference_data(observed_data=, dims=, coords=, attrs=)``: arviz InferenceData (attrs on the
    posterior group); ``draws.get_samples(group_by_chain=False)``: the posterior like numpyro's
    ``MCMC.get_samples``; ``draws.n_chains`` / ``draws.n_draws``.

``run_blocks(advance, state, *, warmup, draws, block, ...) -> Blocks``
    The shared loop: calls ``advance(state) -> (state, records)`` until ``warmup + draws`` iterations are done;
    each call does ``block`` iterations and returns a pytree of records with the iteration axis at ``axis``
    (default 1, after the chain axis). Keeps the records after warm-up, cut to ``draws``; shows a tqdm bar; a
    KeyboardInterrupt stops at the last finished block and keeps the draws made so far (``interrupted``), or
    re-raises when no draw after warm-up exists yet. ``Blocks(state, records, done, interrupted, seconds,
    warmup_seconds)``.

``run_kernel(kernel, *, chains, draws, warmup, seed, ...) -> Draws``
    A numpyro ``MCMCKernel`` (NUTS, HMCGibbs, ...) driven through ``run_blocks``: chains initialised with
    ``jax_keys(seed, chains)`` (the keys numpyro's ``MCMC`` would use), the block of iterations compiled ahead of
    time (``compile_seconds``), chains vectorized (``chain_method="vectorized"``, one ``vmap``) or one after the
    other per block (``"sequential"``). ``posterior``: the constrained sites (the kernel's ``postprocess_fn``);
    ``sample_stats``: ``numpyro_stats`` of the kernel's fields ``NUTS_FIELDS``.

``numpyro_stats(fields) -> dict``
    numpyro extra fields (numpyro's names, (chain, draw) arrays, e.g. ``MCMC.get_extra_fields(group_by_chain=True)``
    collected with ``extra_fields=NUTS_FIELDS``) renamed and derived by ``az.from_numpyro`` itself.

``jax_keys(seed, chains)``, ``numpy_seeds(seed, chains)``
    Per-chain seeds: jax PRNG keys (``split(PRNGKey(seed), chains)``) and ``SeedSequence(seed).spawn(chains)``
    (chain c always gets the c-th, whatever the number of workers).

Importing this module imports numpy only; jax, numpyro, arviz and tqdm are imported by the functions using them.
"""

import time
from collections.abc import Callable, Mapping
from operator import attrgetter
from types import MappingProxyType, SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

from spatialzoo import runs_in_x64

NUTS_FIELDS = ("diverging", "energy", "num_steps", "accept_prob", "adapt_state.step_size", "potential_energy")
"""The HMC/NUTS state fields ``run_kernel`` records (numpyro's names; pass as ``MCMC.run(extra_fields=...)``)."""


class Draws(NamedTuple):
    """A sampler's result: (chain, draw, ...) arrays and run attributes (module docstring)."""

    posterior: dict
    sample_stats: dict
    attrs: dict
    last_state: Any = None
    extra: Mapping = MappingProxyType({})

    def __getitem__(self, key):
        """``draws["name"]``: the posterior variable, sample statistic or attribute of that name (in that order);
        an integer index is the tuple's."""
        if not isinstance(key, str):
            return tuple.__getitem__(self, key)
        for group in (self.posterior, self.sample_stats, self.attrs):
            if key in group:
                return group[key]
        raise KeyError(f"{key!r}: not a posterior variable, sample statistic or attribute; have "
                       f"{sorted({*self.posterior, *self.sample_stats, *self.attrs})}")

    @property
    def n_chains(self) -> int:
        return int(np.shape(next(iter(self.posterior.values())))[0])

    @property
    def n_draws(self) -> int:
        return int(np.shape(next(iter(self.posterior.values())))[1])

    def get_samples(self, group_by_chain: bool = False) -> dict:
        """The posterior as numpyro's ``MCMC.get_samples``: (chain, draw, ...) or flattened to (chain * draw, ...)."""
        if group_by_chain:
            return dict(self.posterior)
        return {k: np.reshape(v, (-1,) + np.shape(v)[2:]) for k, v in self.posterior.items()}

    def to_inference_data(self, *, observed_data: Mapping | None = None, dims: Mapping | None = None,
                          coords: Mapping | None = None, attrs: Mapping | None = None):
        """arviz InferenceData with groups posterior, sample_stats (and observed_data); ``attrs`` are added to
        (and override) the run's attrs on the posterior group."""
        from spatialzoo.inference import arviz_bridge

        return arviz_bridge.to_inference_data(self.posterior, sample_stats=self.sample_stats,
                                              observed_data=observed_data, dims=dims, coords=coords,
                                              attrs={**self.attrs, **(attrs or {})})


class Blocks(NamedTuple):
    """What ``run_blocks`` returns."""

    state: Any  # the state after the last finished block
    records: Any  # pytree of numpy arrays: the kept iterations (warm-up dropped, at most ``draws``) on ``axis``
    done: int  # iterations finished, warm-up included
    interrupted: bool
    seconds: float  # wall seconds of the loop
    warmup_seconds: float  # wall seconds up to the end of the block in which warm-up ends


def _tree_map(fn, *trees):
    import jax

    return jax.tree.map(fn, *trees)


def run_blocks(advance: Callable[[Any], tuple[Any, Any]], state, *, warmup: int, draws: int, block: int,
               axis: int = 1, desc: str = "sampling", unit: str = "it", progress: bool = True,
               postfix: Callable[[Any], Mapping] | None = None) -> Blocks:
    """Advance ``state`` block by block for ``warmup + draws`` iterations (module docstring).

    ``advance(state) -> (state, records)`` does exactly ``block`` iterations (the last call may go past the end;
    the surplus is dropped); ``postfix(records)`` gives the progress bar's postfix after each block.
    """
    from tqdm.auto import tqdm

    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
        raise ValueError(f"block: must be an integer >= 1, got {block!r}")
    total = warmup + draws
    kept, done, interrupted, warm_seconds = [], 0, False, 0.0
    bar = tqdm(total=total, desc=desc, unit=unit, disable=not progress)
    start = time.perf_counter()
    try:
        while done < total:
            state, rec = advance(state)
            rec = _tree_map(np.asarray, rec)
            first = max(warmup - done, 0)
            if first < block:
                kept.append(_tree_map(lambda a, f=first: np.take(a, np.arange(f, a.shape[axis]), axis=axis), rec))
            if done < warmup <= done + block:
                warm_seconds = time.perf_counter() - start
            bar.update(min(block, total - done))
            done += block
            if postfix is not None:
                bar.set_postfix(postfix(rec))
    except KeyboardInterrupt:
        interrupted = True
        bar.write("interrupted: keeping the draws made so far")
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    if not kept:
        raise KeyboardInterrupt("interrupted before the first draw after warm-up")
    records = _tree_map(lambda *parts: np.take(np.concatenate(parts, axis=axis),
                                               np.arange(min(draws, sum(p.shape[axis] for p in parts))), axis=axis),
                        *kept)
    return Blocks(state, records, min(done, total), interrupted, seconds, warm_seconds)


def jax_keys(seed: int, chains: int):
    """One jax PRNG key per chain: ``split(PRNGKey(seed), chains)``, as numpyro's ``MCMC`` splits its key."""
    import jax

    return jax.random.split(jax.random.PRNGKey(seed), chains)


def numpy_seeds(seed: int, chains: int) -> list[np.random.SeedSequence]:
    """One ``SeedSequence`` per chain: the c-th child of ``SeedSequence(seed)``."""
    return np.random.SeedSequence(seed).spawn(chains)


class _ExtraFields:
    """The part of numpyro's ``MCMC`` that ``az.from_numpyro`` reads for the sample_stats group."""

    def __init__(self, fields: Mapping):
        self.thinning, self._args, self._kwargs = 1, (), {}
        self.sampler = SimpleNamespace(model=None)  # no model: no dims to infer, no observed data
        self._fields = {k: np.asarray(v) for k, v in fields.items()}
        shape = np.shape(next(iter(self._fields.values())))
        self.num_chains, self.num_samples = int(shape[0]), int(shape[1])

    def get_samples(self, group_by_chain=True):
        return {"_": np.zeros((self.num_chains, self.num_samples))}

    def get_extra_fields(self, group_by_chain=True):
        return self._fields


def numpyro_stats(fields: Mapping) -> dict:
    """numpyro extra fields (numpyro's names, (chain, draw) arrays) as ``az.from_numpyro`` names and derives them:
    accept_prob -> acceptance_rate, adapt_state.step_size -> step_size, num_steps -> n_steps (+ tree_depth),
    potential_energy -> lp (negated); diverging and energy as they are."""
    if not fields:
        return {}
    import arviz as az

    idata = az.from_numpyro(_ExtraFields(fields), dims={}, pred_dims={}, log_likelihood=False)
    return {k: np.asarray(v.values) for k, v in idata.sample_stats.data_vars.items()}


def _fields_of(state) -> dict:
    hmc = getattr(state, "hmc_state", state)  # HMCGibbsState carries the HMC block's state
    return {name: attrgetter(name)(hmc) for name in NUTS_FIELDS}


@runs_in_x64
def run_kernel(kernel, *, chains: int, draws: int, warmup: int, seed: int = 0, model_args: tuple = (),
               model_kwargs: Mapping | None = None, init_params=None, init: Callable | None = None,
               progress: bool = True, block: int = 25, chain_method: str = "vectorized",
               desc: str | None = None) -> Draws:
    """Run a numpyro ``MCMCKernel`` (module docstring) and return its ``Draws``.

    ``init_params``: a pytree of unconstrained starting values with a leading chain axis (None: the kernel's
    init strategy); ``init(key, params) -> state`` replaces ``kernel.init(key, warmup, params, model_args,
    model_kwargs)`` (e.g. to start Gibbs sites). attrs: sampling_seconds, warmup_seconds, compile_seconds
    (initial states and ahead-of-time compilation of the block), interrupted.
    """
    import jax

    if chain_method not in ("vectorized", "sequential"):
        raise ValueError(f"chain_method: must be 'vectorized' or 'sequential', got {chain_method!r}")
    model_kwargs = dict(model_kwargs or {})
    if init is None:
        def init(key, params):
            return kernel.init(key, warmup, params, model_args, model_kwargs)

    t0 = time.perf_counter()
    keys = jax_keys(seed, chains)
    in_axes = (0, None if init_params is None else 0)
    state = jax.jit(jax.vmap(init, in_axes=in_axes))(keys, init_params)
    init_seconds = time.perf_counter() - t0
    block = min(block, warmup + draws)

    def one(st, _):
        st = kernel.sample(st, model_args, model_kwargs)
        return st, (st.z, _fields_of(st))

    t0 = time.perf_counter()
    if chain_method == "vectorized":
        compiled = jax.jit(jax.vmap(lambda st: jax.lax.scan(one, st, None, length=block))).lower(state).compile()
        advance = compiled
    else:
        state = [jax.tree.map(lambda a, c=c: a[c:c + 1], state) for c in range(chains)]
        compiled = jax.jit(jax.vmap(lambda st: jax.lax.scan(one, st, None, length=block))).lower(state[0]).compile()

        def advance(states):
            out = [compiled(st) for st in states]
            return [o[0] for o in out], jax.tree.map(lambda *r: jax.numpy.concatenate(r), *(o[1] for o in out))
    compile_seconds = init_seconds + time.perf_counter() - t0
    run = run_blocks(advance, state, warmup=warmup, draws=draws, block=block, progress=progress,
                     desc=desc or f"{type(kernel).__name__} ({chains} chains)",
                     postfix=lambda rec: {"accept": f"{float(np.mean(rec[1]['accept_prob'])):.2f}"})
    z, fields = run.records
    post = jax.jit(jax.vmap(jax.vmap(kernel.postprocess_fn(model_args, model_kwargs))))
    samples = {k: np.asarray(v) for k, v in post(z).items()}
    attrs = {"sampling_seconds": float(run.seconds), "warmup_seconds": float(run.warmup_seconds),
             "compile_seconds": float(compile_seconds), "interrupted": int(run.interrupted)}
    return Draws(samples, numpyro_stats(fields), attrs)
