"""The parameter tree (emma_jax.model.params): layouts, checks, and vocabulary resizes by token,
in the training loop's init from another run too."""

import jax
import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.configs import EMMA_TINY
from emma_jax.model import Emma, Runtime, init_variables
from emma_jax.model import params as model_params
from emma_jax.training import components
from emma_jax.training.run_config import default_config

SMALL = dict(d_model=16, encoder_ffn_dim=32, decoder_ffn_dim=32)


def tiny_params(variant: str, seed: int = 0):
    config = EMMA_TINY.replace(**SMALL).with_vocabulary(variant)
    params = init_variables(Emma(config), jax.random.PRNGKey(seed))["params"]
    return jax.tree.map(np.asarray, jax.device_get(jax.tree.map(lambda x: x.value, params, is_leaf=lambda x: hasattr(x, "value")))), config


def test_stack_and_unstack_are_inverse_and_match_the_scanned_model():
    params, config = tiny_params("base")
    stacked = model_params.stack_layers(params)
    model_params.check_params(stacked, Emma(config, Runtime(scan_layers=True)))
    back = model_params.unstack_layers(stacked)
    assert jax.tree.structure(back) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, b)
    assert model_params.is_scanned(stacked) and not model_params.is_scanned(params)


def test_check_params_names_what_differs():
    params, _ = tiny_params("base")
    with pytest.raises(ValueError, match=r"word_embeddings/embedding has shape \(10252, 16\), the config expects \(10259, 16\)"):
        model_params.check_params(params, Emma(EMMA_TINY.replace(**SMALL).with_vocabulary("combined")))


def test_base_to_every_variant_keeps_rows_bitwise_and_draws_new_ones():
    params, config = tiny_params("base")
    for target in ("action", "cr", "combined"):
        grown, grown_config = model_params.resize_vocabulary(params, config, target, seed=5, vocab_pad_multiple=16)
        size = vocabulary.variant(target).vocab_size
        table, bias = grown["word_embeddings"]["embedding"], grown["final_logits_bias"]
        assert grown_config.vocab_size == size and table.shape == (-(-size // 16) * 16, 16)
        np.testing.assert_array_equal(table[:10252], params["word_embeddings"]["embedding"])
        np.testing.assert_array_equal(bias[:10252], params["final_logits_bias"])
        new = table[10252:size]
        assert abs(new.std() - config.init_std) < 0.5 * config.init_std and np.all(new != 0)
        assert not bias[10252:].any() and not table[size:].any()
        np.testing.assert_array_equal(grown["encoder"]["layers_0"]["fc1"]["kernel"], params["encoder"]["layers_0"]["fc1"]["kernel"])


def test_rows_are_matched_by_token_not_by_id():
    action, config = tiny_params("action", seed=1)
    combined, _ = model_params.resize_vocabulary(action, config, "combined", seed=2)
    table = combined["word_embeddings"]["embedding"]
    stop_action = vocabulary.VARIANTS["action"].token_id("<stop>")  # 10252 = combined's <act>
    stop_combined = vocabulary.VARIANTS["combined"].token_id("<stop>")
    act_combined = vocabulary.VARIANTS["combined"].token_id("<act>")
    assert stop_action == act_combined
    np.testing.assert_array_equal(table[stop_combined], action["word_embeddings"]["embedding"][stop_action])
    assert not np.array_equal(table[act_combined], action["word_embeddings"]["embedding"][stop_action])
    assert model_params.row_sources("combined", "action")[-1] == stop_combined


def _run_config(preset: str, **overrides):
    c = default_config()
    c.model.update(preset=preset, overrides=overrides or SMALL, scan_layers=True)
    c.train.update(batch_size=8, num_steps=1)
    return c


def test_the_loops_init_moves_rows_by_token(tmp_path):
    """--init_checkpoint from an action run into the combined preset: <stop> keeps its trained row,
    <act> (action's <stop> id) gets a fresh one."""
    action, action_config = tiny_params("action", seed=1)
    setup = components.build(_run_config("emma-tiny-combined"))
    state = components.with_init_params(setup, components.initial_state(setup, 0), components.InitParams(action, action_config, "action run"), seed=0)
    table = np.asarray(model_params.unstack_layers(jax.device_get(state.params))["word_embeddings"]["embedding"])
    source = action["word_embeddings"]["embedding"]
    combined = vocabulary.VARIANTS["combined"]
    np.testing.assert_array_equal(table[combined.token_id("<stop>")], source[10252])
    np.testing.assert_array_equal(table[:10252], source[:10252])
    assert not np.array_equal(table[combined.token_id("<act>")], source[10252])


def test_the_loops_init_names_sizes_that_differ():
    base, base_config = tiny_params("base")
    setup = components.build(_run_config("emma-tiny", decoder_layers=1))  # d_model 8, not 16
    with pytest.raises(ValueError, match=r"init checkpoint here is another architecture: d_model 16 \(init\) vs 8 \(this run\); "
                       r"decoder_layers 3 \(init\) vs 1 \(this run\); encoder_ffn_dim 32 \(init\) vs 8 \(this run\)$"):
        components.with_init_params(setup, components.initial_state(setup, 0), components.InitParams(base, base_config, "here"), seed=0)


def test_same_vocabulary_is_only_padded():
    params, _ = tiny_params("base")
    padded = model_params.pad_vocabulary(params, 10252, 128)
    table = padded["word_embeddings"]["embedding"]
    assert table.shape == (10368, 16) and padded["final_logits_bias"].shape == (10368,)
    np.testing.assert_array_equal(table[:10252], params["word_embeddings"]["embedding"])
    assert not table[10252:].any() and not padded["final_logits_bias"][10252:].any()
