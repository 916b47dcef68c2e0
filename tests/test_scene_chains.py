"""Chains of the exact scene sampler in parallel processes (same seed, same draws for any number of workers),
the --workers refusals, the canonical type_of variable, and completion averaged over the kept draws."""

import functools

import numpy as np
import pytest

from spatialzoo import cli
from spatialzoo.data import scene as sd
from spatialzoo.data.scene import SceneData
from spatialzoo.experiments import scene_compare as C
from spatialzoo.inference import scene as I
from spatialzoo.inference import scene_completion as SC
from spatialzoo.models import scene as M
from spatialzoo.zoo import RunSettings
from spatialzoo.zoo import scene as Z


@pytest.fixture(scope="module")
def problem():
    full = sd.load(None)
    return I.make_problem(SceneData(full.labels, full.scenes[:2]), M.SceneConfig())


def _assert_same(a: I.ChainResult, b: I.ChainResult):
    assert set(a.draws) == set(b.draws)
    for k in a.draws:
        np.testing.assert_array_equal(a.draws[k], b.draws[k], err_msg=k)
    for m in a.counts:
        for x, y in zip(a.counts[m], b.counts[m]):
            np.testing.assert_array_equal(x, y, err_msg=m)
    assert [s.log_joint for s in a.final_states] == [s.log_joint for s in b.final_states]


def test_the_draws_do_not_depend_on_the_number_of_workers(problem):
    serial = I.run_chains(problem, 3, 3, 1, seed=11, progress=False, workers=1)
    parallel = I.run_chains(problem, 3, 3, 1, seed=11, progress=False, workers=2)  # chains 0 and 2 share a process
    _assert_same(serial, parallel)
    assert not parallel.interrupted
    # resuming from the final states (pickled to the workers) too
    more = [I.run_chains(problem, 3, 2, 0, seed=12, progress=False, workers=w, init_states=serial.final_states)
            for w in (1, 3)]
    _assert_same(*more)


def test_keep_collects_a_value_per_kept_draw_in_every_process(problem):
    keep = functools.partial(SC.draw_completion, first_scene=1)
    a, b = (I.run_chains(problem, 2, 3, 4, seed=3, progress=False, workers=w, keep=keep) for w in (1, 2))
    assert a.kept == b.kept and [len(k) for k in a.kept] == [3, 3]
    entries = [e for k in a.kept for d in k for e in d]
    assert entries and {e["scene"] for e in entries} == {problem.data.scenes[1].id}


def test_an_interrupt_keeps_the_finished_blocks_of_every_worker(problem, monkeypatch):
    """Ctrl-C while the parent collects the workers' third round of blocks, raised where it stacks them. (A timer's
    ``_thread.interrupt_main`` here was once lost when it fired while the pool was starting under load, and the
    run of 100,000 draws went on.)"""
    stack, calls = I._stack_chains, []

    def interrupted_third(results):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return stack(results)

    monkeypatch.setattr(I, "_stack_chains", interrupted_third)
    res = I.run_chains(problem, 3, 1_000, 2, seed=2, progress=False, workers=2)
    n = res.draws["log_joint"].shape[1]
    assert n == 2 * I.PARALLEL_BLOCK - 2
    assert res.interrupted and n > 0 and (n + 2) % I.PARALLEL_BLOCK == 0
    # every chain stops at the same finished block, and its final state is the one of its last draw
    assert [s.log_joint for s in res.final_states] == list(res.draws["log_joint"][:, -1])


@pytest.mark.parametrize("value", [0, -1, 1.5, True])
def test_run_chains_refuses_bad_workers(problem, value):
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        I.run_chains(problem, 2, 1, 0, seed=0, progress=False, workers=value)
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        RunSettings(workers=value)


@pytest.mark.parametrize("value", ["0", "-1", "x"])
@pytest.mark.parametrize("verb", ["fit", "parse", "complete", "resume"])
def test_cli_refuses_bad_workers_and_writes_nothing(tmp_path, capsys, verb, value):
    out = tmp_path / "out"
    args = {"fit": ["fit", "scene", "--sampler", "exact"],
            "parse": ["parse", "scene", "--train", str(tmp_path), "--data", "unused.json"],
            "complete": ["complete", "scene", "--train", str(tmp_path), "--data", "unused.json"],
            "resume": ["resume", "scene", "--train", str(tmp_path)]}[verb]
    argv = args + ["--workers", value, "--no-progress", "--out", str(out)]
    if value == "x":
        with pytest.raises(SystemExit) as exit_:
            cli.main(argv)
        assert exit_.value.code == 2
        assert "--workers: invalid int value: 'x'" in capsys.readouterr().err
    else:
        assert cli.main(argv) == 2
        assert f"error: workers must be a positive integer, got {value}" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_type_of_numbers_the_types_by_first_appearance_over_the_objects(problem):
    pose = [0.0, 0.0, 0.0]
    # the first instance listed (type "a", sampler id 0) owns later objects than the second (type "b", id 1)
    structure = [[{"pose": pose, "type": "a", "parts": {0: 3, 1: 4}}, {"pose": pose, "type": "b", "parts": {0: 0}}],
                 [{"pose": pose, "type": "a", "parts": {0: 1}}]]
    state = I.state_from_structure(problem, structure)
    assert [inst.type for inst in state.scenes[0].instances] == [0, 1]
    out = I.summarize(state, problem)
    n0 = problem.data.scenes[0].n_objects
    type_of = out["type_of"]
    assert list(type_of[:5]) == [0, -1, -1, 1, 1] and np.all(type_of[5:n0] == -1)
    assert type_of[n0 + 1] == 1 and np.sum(type_of[n0:] >= 0) == 1
    np.testing.assert_array_equal(type_of < 0, out["cover_of"] < 0)


def test_type_of_in_the_draws_is_canonical(problem):
    res = I.run_chains(problem, 2, 4, 2, seed=1, progress=False, workers=1)
    type_of, cover_of = res.draws["type_of"], res.draws["cover_of"]
    np.testing.assert_array_equal(type_of < 0, cover_of < 0)
    for draw in type_of.reshape(-1, type_of.shape[-1]):
        seen = draw[draw >= 0]
        firsts = seen[np.sort(np.unique(seen, return_index=True)[1])]
        assert list(firsts) == list(range(len(firsts)))


def _entry(scene, x, p, plate=0.9, cov=0.01):
    return {"scene": scene, "chain": 0, "instance": 0, "type": 0, "part": 0, "p_missing": p,
            "label_probabilities": {"plate": plate, "cup": 1 - plate}, "mean": [x, 0.0],
            "cov": [[cov, 0.0], [0.0, cov]]}


def test_posterior_completion_averages_over_the_kept_draws():
    kept = [[[_entry("a", 0.50, 0.8), _entry("a", -0.5, 0.9)],  # draw 0
             [_entry("a", 0.52, 0.7)],  # draw 1
             [],  # draw 2: no cover predicts a missing object
             [_entry("a", 0.50, 0.6), _entry("a", 0.51, 0.5), _entry("a", 0.55, 0.6, plate=0.1)]]]  # draw 3
    res = I.ChainResult({}, {}, {}, [], {"kept": kept})  # posterior, sample_stats, attrs, last_state, extra
    entries = Z.posterior_completion(res)
    assert [e["chain"] for e in entries] == [0, 0, 0] and {e["scene"] for e in entries} == {"a"}
    near, far, cup = entries  # in decreasing p_missing
    # draw 3 has two plates there: missing with probability 1 - (1 - 0.6)(1 - 0.5)
    assert near["p_missing"] == pytest.approx((0.8 + 0.7 + 0 + 0.8) / 4)
    assert near["draws"] == 0.75
    w = np.array([0.8, 0.7, 0.6, 0.5]) / 2.6
    x = np.array([0.50, 0.52, 0.50, 0.51])
    assert near["mean"][0] == pytest.approx(w @ x)
    assert near["label_probabilities"]["plate"] == pytest.approx(0.9)
    np.testing.assert_allclose(near["cov"], np.diag([0.01 + w @ (x - w @ x) ** 2, 0.01]))  # the mixture's
    assert far["p_missing"] == pytest.approx(0.9 / 4) and far["mean"] == [-0.5, 0.0]
    assert cup["p_missing"] == pytest.approx(0.6 / 4) and cup["label_probabilities"]["cup"] == pytest.approx(0.9)
    truth = {"scenes": [{"id": "a", "removed": [{"x": 0.5, "y": 0.0, "label": "plate"}]}]}
    assert C.plates_recovered(entries, truth) == 1.0
    fewer = Z.posterior_completion(res._replace(extra={"kept": [kept[0][:3] + [[]]]}))
    assert fewer[0]["p_missing"] == pytest.approx((0.8 + 0.7) / 4)
    assert C.plates_recovered(fewer, truth) == 0.0
    with pytest.raises(ValueError, match="complete=True"):
        Z.posterior_completion(res._replace(extra={"kept": None}))


def _scored(state, problem):
    """``keep`` of the annealing test: the kept state's log joint and the model's for its structure."""
    from spatialzoo.models import scene as M

    return state.log_joint, M.log_joint(I.structure_of(state), problem.data, problem.config)


def test_annealed_warmup_keeps_draws_of_the_model_whatever_the_workers(problem):
    """From all-noise, 12 warm-up sweeps anneal the noise rate over sweeps 0-5 (``NoiseAnnealing.for_warmup``),
    across the workers' 5-sweep blocks: 1 and 2 processes give the same draws, those of a plain loop of
    ``annealed`` + ``sweep``, and every kept draw is scored by the model itself (fails when the runner keeps the
    last cooling rate's scene factors, or applies the schedule at other sweeps in the workers)."""
    anneal = I.NoiseAnnealing.for_warmup(problem, 12)
    assert (anneal.hot, anneal.cool) == (3, 3) and anneal.start == problem.data.n_objects / 2
    a, b = (I.run_chains(problem, 2, 3, 12, seed=5, progress=False, workers=w, keep=_scored) for w in (1, 2))
    _assert_same(a, b)
    for chain in a.kept:
        for ours, model in chain:
            assert ours == pytest.approx(model, abs=1e-8)
    rng = np.random.default_rng(I.numpy_seeds(5, 2)[0])
    state = I.empty_state(problem)
    for i in range(15):
        here, state = I.annealed(problem, state, i, anneal)
        state = I.sweep(rng, here, state)
    assert state.log_joint == a.final_states[0].log_joint


def test_noise_annealing_schedule():
    """Hot at ``start``, then geometric to alpha_eps, reached exactly at the last cooling sweep (hot + cool - 1);
    the model before and after; no schedule for a warm-up under 4 sweeps or tables whose mean object count is not above alpha_eps; the
    rescored state of another rate is the state built under it."""
    a = I.NoiseAnnealing(2, 4, 8.0)
    rates = [a.alpha_at(i, 0.5) for i in range(-1, 8)]
    assert rates[:3] == [0.5, 8.0, 8.0] and rates[-3:] == [0.5, 0.5, 0.5]
    assert np.allclose(np.diff(np.log(rates[2:7])), np.log(0.5 / 8.0) / 4)
    full = sd.load(None)
    small = I.make_problem(SceneData(full.labels, full.scenes[:2]), M.SceneConfig())
    assert I.NoiseAnnealing.for_warmup(small, 3) is None
    assert I.NoiseAnnealing.for_warmup(small._replace(config=M.SceneConfig(alpha_eps=50.0)), 40) is None
    state = I.state_from_structure(small, [[{"pose": [0.0, 0.0, 0.0], "type": 0, "parts": {0: 0, 1: 1}}], []])
    hot = small._replace(config=M.SceneConfig(alpha_eps=8.0))
    assert I.rescored(hot, state).log_joint == pytest.approx(
        I.state_from_structure(hot, I.structure_of(state)).log_joint, abs=1e-10)
    assert I.rescored(hot, state).log_joint != pytest.approx(state.log_joint)
    for i in range(-1, a.hot + a.cool + 2):  # ``annealed`` hands over the state scored for sweep i's problem
        here, state = I.annealed(small, state, i, a)
        assert here.config.alpha_eps == a.alpha_at(i, small.config.alpha_eps)
        assert state.log_joint == pytest.approx(I.rescored(here, state).log_joint, abs=1e-10)
