"""The capped temperature sampler: formula, empirical frequencies, determinism, restart, slicing."""

import numpy as np
import pytest

from emma_jax.data.sampler import SamplerState, TaskSampler, capped_temperature_probabilities, process_slots

SIZES = (1_000, 2_500, 10_000, 600, 40_000, 3_100, 900)  # n_min = 600


def _formula(sizes, r, t):
    capped = np.minimum(np.asarray(sizes, float), r * min(sizes))
    w = capped ** (1 / t)
    return w / w.sum()


def test_probabilities_follow_formula_by_hand():
    # n = (10, 50, 100), R=3 caps at 30 -> (10, 30, 30); T=1 -> (1/7, 3/7, 3/7).
    np.testing.assert_allclose(capped_temperature_probabilities([10, 50, 100], cap_ratio=3), [1 / 7, 3 / 7, 3 / 7])
    # T=2: sqrt weights (sqrt10, sqrt30, sqrt30).
    w = np.sqrt([10, 30, 30])
    np.testing.assert_allclose(capped_temperature_probabilities([10, 50, 100], cap_ratio=3, temperature=2), w / w.sum())
    # Uncapped, T=1 is proportional to size (the original's proportional sampling).
    np.testing.assert_allclose(capped_temperature_probabilities([10, 50, 100], cap_ratio=None), [1 / 16, 5 / 16, 10 / 16])


@pytest.mark.parametrize("bad", [dict(sizes=[]), dict(sizes=[3, 0]), dict(sizes=[3], temperature=0), dict(sizes=[3], cap_ratio=0.5)])
def test_probabilities_reject_bad_arguments(bad):
    with pytest.raises(ValueError):
        capped_temperature_probabilities(bad.pop("sizes"), **bad)


@pytest.mark.parametrize("mixing", ["example", "epoch", "batch"])
@pytest.mark.parametrize("r,t", [(3, 1.0), (2, 2.0)])
def test_empirical_frequencies_match_formula(mixing, r, t):
    sampler = TaskSampler(SIZES, 256, cap_ratio=r, temperature=t, mixing=mixing, seed=17)
    if mixing == "batch":  # one draw per batch: count 100K batches
        tasks = np.array([sampler.tasks_at(s)[0] for s in range(100_000)])
    else:  # 391 batches of 256 slots
        tasks = np.concatenate([sampler.tasks_at(s) for s in range(391)])
    assert len(tasks) >= 100_000
    freq = np.bincount(tasks, minlength=len(SIZES)) / len(tasks)
    expected = _formula(SIZES, r, t)
    assert np.abs(freq - expected).max() < 0.01, (freq, expected)
    assert not np.allclose(expected, np.asarray(SIZES) / sum(SIZES), atol=0.01)  # the cap matters here


def test_epoch_mixing_gives_each_task_its_quota_per_epoch():
    sizes = (10, 50, 100)  # R=2 caps at 20: quotas (10, 20, 20), epochs of 50
    sampler = TaskSampler(sizes, 10, cap_ratio=2, mixing="epoch", seed=4)
    np.testing.assert_array_equal(sampler.epoch_quotas, [10, 20, 20])
    draws, state = _run(sampler, sampler.initial_state(), 20)  # 200 slots: 4 epochs
    tasks = draws[:, 0].ravel()
    for epoch in range(4):
        np.testing.assert_array_equal(np.bincount(tasks[epoch * 50 : (epoch + 1) * 50]), [10, 20, 20])
    assert not np.array_equal(tasks[:50], tasks[50:100])  # reshuffled every epoch
    assert state.task_counts == (40, 80, 80)
    with pytest.raises(ValueError, match="not a position"):
        sampler.draw(SamplerState(3, (0, 0, 30)))


def test_epoch_quotas_follow_the_temperature():
    sampler = TaskSampler(SIZES, 8, cap_ratio=3, temperature=2.0, mixing="epoch")
    quotas = sampler.epoch_quotas
    assert quotas.sum() == np.minimum(SIZES, 1800).sum()
    np.testing.assert_allclose(quotas / quotas.sum(), _formula(SIZES, 3, 2.0), atol=1e-3)


def test_batch_mixing_fills_each_batch_with_one_task():
    sampler = TaskSampler(SIZES, 8, mixing="batch", seed=0)
    state = sampler.initial_state()
    for _ in range(20):
        draw, state = sampler.draw(state)
        assert len(set(draw.tasks.tolist())) == 1


def _run(sampler, state, steps):
    draws = []
    for _ in range(steps):
        draw, state = sampler.draw(state)
        draws.append(np.stack([draw.tasks, draw.examples]))
    return np.stack(draws), state


def test_deterministic_for_seed_and_differs_across_seeds():
    a, _ = _run(TaskSampler(SIZES, 16, seed=3), SamplerState(0, (0,) * 7), 30)
    b, _ = _run(TaskSampler(SIZES, 16, seed=3), SamplerState(0, (0,) * 7), 30)
    c, _ = _run(TaskSampler(SIZES, 16, seed=4), SamplerState(0, (0,) * 7), 30)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("mixing", ["example", "epoch", "batch"])
def test_restart_from_saved_state_continues_the_sequence(mixing):
    sizes = (7, 20, 50)  # small tasks, so the run crosses several per-task passes
    sampler = TaskSampler(sizes, 12, seed=5, mixing=mixing)
    full, _ = _run(sampler, sampler.initial_state(), 60)
    head, saved = _run(TaskSampler(sizes, 12, seed=5, mixing=mixing), sampler.initial_state(), 25)
    restored = SamplerState.from_dict(saved.to_dict())  # through the checkpoint's JSON form
    tail, _ = _run(TaskSampler(sizes, 12, seed=5, mixing=mixing), restored, 35)  # a fresh sampler (new process)
    np.testing.assert_array_equal(np.concatenate([head, tail]), full)
    assert saved.step == 25 and sum(saved.task_counts) == 25 * 12
    replayed = sampler.initial_state()
    for _ in range(25):
        replayed = sampler.advance(replayed)
    assert replayed == saved


def test_each_task_reads_every_example_once_per_epoch():
    sizes = (13, 29)
    sampler = TaskSampler(sizes, 6, cap_ratio=None, seed=1)
    draws, state = _run(sampler, sampler.initial_state(), 40)
    tasks, examples = draws[:, 0].ravel(), draws[:, 1].ravel()
    for task, n in enumerate(sizes):
        seen = examples[tasks == task]
        assert state.task_counts[task] == len(seen)
        for epoch in range(len(seen) // n):
            np.testing.assert_array_equal(np.sort(seen[epoch * n : (epoch + 1) * n]), np.arange(n))
        assert seen.max() < n


def test_process_slices_partition_the_global_batch():
    sampler = TaskSampler(SIZES, 24, seed=2)
    draw, _ = sampler.draw(sampler.initial_state())
    for count in (1, 2, 3, 8):
        parts = [draw.process_slice(i, count) for i in range(count)]
        np.testing.assert_array_equal(np.concatenate([p.tasks for p in parts]), draw.tasks)
        np.testing.assert_array_equal(np.concatenate([p.examples for p in parts]), draw.examples)
    assert process_slots(24, 1, 4) == slice(6, 12)
    with pytest.raises(ValueError, match="does not split"):
        process_slots(24, 0, 5)
    with pytest.raises(ValueError, match="process_index"):
        process_slots(24, 4, 4)


def test_state_with_wrong_task_count_is_refused():
    with pytest.raises(ValueError, match="task counters"):
        TaskSampler(SIZES, 8).draw(SamplerState(0, (0, 0)))
