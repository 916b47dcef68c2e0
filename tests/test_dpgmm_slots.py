"""The cluster slots of the DP mixture's samplers (``inference.dpgmm.compact`` and the runner's resizing) and the
compile seconds a run reports."""

import jax
import numpy as np
import pytest
from test_dpgmm import CONFIG6

from spatialzoo.inference import dpgmm as inference
from spatialzoo.inference import dpgmm_subcluster as subcluster
from spatialzoo.models import dpgmm as model
from spatialzoo.models.processes import relabel_by_first_appearance

N = 90
X = np.concatenate([np.random.default_rng(0).normal(loc, 0.01, size=(N // 3, 2)) for loc in (-0.1, 0.0, 0.1)])
SINGLETONS = np.tile(np.arange(N), (2, 1))  # two chains, every point alone


@pytest.fixture(scope="module")
def from_singletons():
    return inference.sample_gibbs(X, CONFIG6, chains=2, draws=30, warmup=0, seed=1, progress=False, block=5,
                                  initial_assignment=SINGLETONS, capacity=2)


def test_slots_shrink_to_the_occupied_clusters(from_singletons):
    """From 90 singletons (91 slots) the clusters merge to a handful, and the slots follow them down: the last
    state holds its clusters in 16 slots or fewer, not the 91 it started with."""
    d = from_singletons
    k = int(d["n_clusters"][:, -1].max())
    assert k <= 8
    assert k + 1 <= d["capacity"] <= 16
    assert d.last_state.counts.shape == (2, d["capacity"])


def test_resizing_changes_no_draw(from_singletons):
    """The runner's draws (91 slots shrunk to 16 or fewer) are those of the kernel stepped at N slots throughout
    from the same keys (each chain's key split once per sweep, as the runner does)."""
    kernel = inference.build_kernel(CONFIG6, N, 2)
    states = jax.vmap(kernel.init, in_axes=(None, 0))(X, SINGLETONS)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)

    @jax.jit
    def sweep(keys, states):
        pairs = jax.vmap(jax.random.split)(keys)
        return pairs[:, 0], jax.vmap(kernel.step)(pairs[:, 1], states)[0]

    assignments = []
    for _ in range(30):
        keys, states = sweep(keys, states)
        assignments.append(np.asarray(states.assignment))
    assert from_singletons["capacity"] <= 16
    assert np.array_equal(relabel_by_first_appearance(np.stack(assignments, axis=1)), from_singletons["assignment"])


def test_compact_keeps_the_partition_and_resets_empty_slots():
    """compact moves the occupied slots first in their order, relabels the points, and gives every empty slot
    zero statistics and the prior predictive, whatever round-off removing points left in it."""
    c = np.array([4, 4, 1, 1, 6, 4])
    kernel = inference.build_kernel(CONFIG6, 6, 2, 8)
    state = kernel.init(X[:6], c)
    state = state._replace(sx=state.sx.at[3].set(1e-17), sxx=state.sxx.at[0].set(1e-19))  # round-off in empties
    packed = inference.compact(state, CONFIG6.prior(2))
    assert np.array_equal(packed.assignment, [1, 1, 0, 0, 2, 1])
    fresh = kernel.init(X[:6], np.asarray(packed.assignment))
    for ours, expected in ((packed.counts, fresh.counts), (packed.sx, fresh.sx), (packed.sxx, fresh.sxx)):
        assert np.array_equal(ours, expected)
    for ours, expected in zip(packed.pred, fresh.pred):
        assert np.allclose(ours, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("build", [inference.build_kernel, subcluster.build_kernel], ids=["gibbs", "subcluster"])
def test_steps_depend_on_the_ordered_partition_only(build):
    """A kernel's steps from a partition held in scattered slots of 12 and from the same partition, its clusters in
    the same order, in the first slots of 8 are the same steps (what lets the runner compact and resize)."""
    x = X[::3]
    c = np.repeat([0, 3, 7, 9, 10], 6)  # the three groups of x, the last two split in halves, slots scattered
    kernels = [build(CONFIG6, 30, 2, 12), build(CONFIG6, 30, 2, 8)]
    states = [kernels[0].init(x, c), kernels[1].init(x, relabel_by_first_appearance(c))]
    steps = [jax.jit(k.step) for k in kernels]
    changed = 0
    for i in range(25):
        key = jax.random.PRNGKey(i)
        before = states[0].assignment
        states = [step(key, state)[0] for step, state in zip(steps, states)]
        labels = [relabel_by_first_appearance(np.asarray(state.assignment)) for state in states]
        assert np.array_equal(labels[0], labels[1])
        changed += not np.array_equal(relabel_by_first_appearance(np.asarray(before)), labels[0])
    assert changed > 5


def test_a_cached_run_reports_no_compile_seconds():
    """A second run with the same shapes reuses the compiled functions of the first and reports (almost) no
    compile seconds; the first reports its compilation."""
    kwargs = {"chains": 3, "draws": 6, "warmup": 0, "seed": 0, "progress": False, "block": 3}
    first = inference.sample_gibbs(X[:7], CONFIG6, **kwargs)
    second = inference.sample_gibbs(X[:7], CONFIG6, **kwargs)
    assert first["compile_seconds"] > 0.05
    assert second["compile_seconds"] < 0.01
    assert np.array_equal(first["assignment"], second["assignment"])


@pytest.mark.parametrize("bad, message", [(np.zeros((2, 5), int), "shape"), (np.zeros(90, int), "shape"),
                                          (-np.ones((1, 90), int), ">= 0"), (np.zeros((1, 90)), "integer")])
def test_bad_initial_assignment_is_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        inference.sample_gibbs(X, CONFIG6, chains=1, draws=2, warmup=0, progress=False, initial_assignment=bad)


def test_bad_capacity_is_refused():
    with pytest.raises(ValueError, match="capacity"):
        inference.sample_gibbs(X, CONFIG6, chains=1, draws=2, warmup=0, progress=False, capacity=0)


def test_log_joint_of_the_shrunk_state_is_the_models(from_singletons):
    lj = np.asarray(model.log_joint(X, from_singletons["assignment"][:, -5:], CONFIG6))
    assert np.allclose(lj, from_singletons["log_joint"][:, -5:], rtol=0, atol=1e-8)
