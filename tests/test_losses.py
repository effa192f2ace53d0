"""The loss: per-sequence mean cross-entropy averaged over examples, as (sum, normaliser)."""

import jax
import jax.numpy as jnp
import numpy as np

from emma_jax.data.batch import FILLER_TASK_ID, IGNORE_LABEL, task_id
from emma_jax.training.losses import NUM_TASKS, sequence_loss_terms, token_cross_entropy

V = 7


def _logits(seed: int, b: int, t: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(b, t, V)).astype(np.float32) * 3


def _nll(logits_row: np.ndarray, label: int) -> float:
    """-log softmax(logits)[label] in float64, by hand."""
    z = logits_row.astype(np.float64)
    return float(np.log(np.exp(z - z.max()).sum()) + z.max() - z[label])


def test_unequal_target_lengths_average_per_sequence_then_over_examples():
    logits = _logits(0, 2, 4)
    labels = np.array([[3, 5, IGNORE_LABEL, IGNORE_LABEL], [1, 2, 6, 0]])
    row0 = (_nll(logits[0, 0], 3) + _nll(logits[0, 1], 5)) / 2
    row1 = sum(_nll(logits[1, t], labels[1, t]) for t in range(4)) / 4
    terms = sequence_loss_terms(jnp.asarray(logits), jnp.asarray(labels))
    assert float(terms.normaliser) == 2
    np.testing.assert_allclose(float(terms.mean()), (row0 + row1) / 2, rtol=1e-6)
    # A token mean would weight row 1 twice as much; the rule must not.
    token_mean = (2 * row0 + 4 * row1) / 6
    assert abs(float(terms.mean()) - token_mean) > 1e-3
    assert float(terms.num_tokens) == 6


def test_label_smoothing_matches_torch_formula():
    logits = _logits(1, 1, 3)
    labels = np.array([[2, IGNORE_LABEL, 4]])
    eps = 0.1
    per_token = token_cross_entropy(jnp.asarray(logits), jnp.asarray(labels), eps)
    for t, y in ((0, 2), (2, 4)):
        uniform = np.mean([_nll(logits[0, t], k) for k in range(V)])
        np.testing.assert_allclose(float(per_token[0, t]), (1 - eps) * _nll(logits[0, t], y) + eps * uniform, rtol=1e-6)
    assert float(per_token[0, 1]) == 0.0


def test_filler_rows_count_nothing_and_tasks_split_the_sum():
    logits = _logits(2, 4, 3)
    labels = np.array([[3, 1, 2], [4, IGNORE_LABEL, IGNORE_LABEL], [5, 6, 0], [IGNORE_LABEL] * 3])
    tasks = np.array([task_id("mlm"), task_id("vqa"), task_id("mlm"), FILLER_TASK_ID])
    full = sequence_loss_terms(jnp.asarray(logits), jnp.asarray(labels), jnp.asarray(tasks))
    real = sequence_loss_terms(jnp.asarray(logits[:3]), jnp.asarray(labels[:3]), jnp.asarray(tasks[:3]))
    assert float(full.normaliser) == 3
    np.testing.assert_allclose(float(full.mean()), float(real.mean()), rtol=1e-7)
    per_example = [np.mean([_nll(logits[b, t], labels[b, t]) for t in range(3) if labels[b, t] != IGNORE_LABEL]) for b in range(3)]
    means = np.asarray(full.task_means())
    np.testing.assert_allclose(means[task_id("mlm")], (per_example[0] + per_example[2]) / 2, rtol=1e-6)
    np.testing.assert_allclose(means[task_id("vqa")], per_example[1], rtol=1e-6)
    assert np.isnan(means[task_id("itm")]) and full.task_count.shape == (NUM_TASKS,)


def test_sums_and_normalisers_combine_exactly_across_shards():
    logits = _logits(3, 6, 5)
    labels = np.random.default_rng(3).integers(0, V, size=(6, 5))
    labels[np.arange(6), np.arange(6) % 5] = IGNORE_LABEL
    tasks = np.array([0, 1, 2, FILLER_TASK_ID, 4, 5])
    whole = sequence_loss_terms(jnp.asarray(logits), jnp.asarray(labels), jnp.asarray(tasks))
    parts = [sequence_loss_terms(jnp.asarray(logits[s]), jnp.asarray(labels[s]), jnp.asarray(tasks[s])) for s in (slice(0, 1), slice(1, 6))]
    summed = jax.tree.map(lambda a, b: a + b, *parts)
    np.testing.assert_allclose(float(summed.mean()), float(whole.mean()), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(summed.task_loss_sum), np.asarray(whole.task_loss_sum), rtol=1e-6)


def test_golden_loss_of_the_original(golden_dir):
    from golden_utils import load_golden, model_inputs

    from emma_jax.convert import from_torch_state_dict
    from emma_jax.model import Emma

    config, state_dict, arrays = load_golden(golden_dir, "emma_small_public")
    variables = from_torch_state_dict(state_dict, config)
    logits = Emma(config).apply(variables, **model_inputs(arrays)).logits
    loss = sequence_loss_terms(logits, jnp.asarray(arrays["labels"])).mean()
    np.testing.assert_allclose(float(loss), float(arrays["loss"]), atol=1e-5, rtol=0)
