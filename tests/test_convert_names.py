"""The mapping table ours <-> original state dict, on the golden weights and on small random ones."""

import json

import ml_dtypes
import numpy as np
import pytest

from emma_jax.configs import EMMA_BASE, EMMA_SMALL, EMMA_TINY, EmmaConfig
from emma_jax.convert import (
    ConversionError,
    expected_tree_shapes,
    from_torch_state_dict,
    to_torch_state_dict,
    torch_keys,
)
from emma_jax.model.params import flatten, unflatten

GOLDEN_CASES = ("emma_small_public", "emma_small_multiframe_public")


def load_golden(golden_dir, case):
    """The golden original state dict with its tied aliases restored, and its config."""
    sidecar = json.loads((golden_dir / f"{case}.json").read_text())
    config = EmmaConfig.from_dict(sidecar["config"], strict=False)
    with np.load(golden_dir / f"{case}.npz") as z:
        aliases = json.loads(str(z["__tied_aliases__"]))
        order = [e["key"] for e in sidecar["weights"]["state_dict_keys"]]
        stored = {e["stored_as"] for e in sidecar["weights"]["state_dict_keys"]}
        state = {k: z[k] for k in stored}
    for alias, target in aliases.items():
        state[alias] = state[target]
    return {k: state[k] for k in order}, config


def random_state_dict(config, seed=0, dtype=np.float32):
    """A state dict with the original's names and random values (aliases share one array)."""
    rng = np.random.default_rng(seed)
    flat = {path: rng.standard_normal(shape).astype(dtype) for path, shape in expected_tree_shapes(config).items()}
    return to_torch_state_dict({"params": unflatten(flat)}, config, dtype=dtype)


def test_key_counts_and_order_match_the_original(golden_dir):
    assert len(torch_keys(EMMA_SMALL)) == 171
    assert len(torch_keys(EMMA_TINY)) == 171
    assert len(set(torch_keys(EMMA_BASE))) == 315
    for case in GOLDEN_CASES:
        sidecar = json.loads((golden_dir / f"{case}.json").read_text())
        config = EmmaConfig.from_dict(sidecar["config"], strict=False)
        assert torch_keys(config) == [e["key"] for e in sidecar["weights"]["state_dict_keys"]]


def test_parameter_counts_match_the_original():
    # Trainable parameters of the original (reference §1) plus the final_logits_bias buffer.
    for config, trainable in ((EMMA_SMALL, 19_514_432), (EMMA_BASE, 133_482_240)):
        total = sum(int(np.prod(s)) for s in expected_tree_shapes(config).values())
        assert total == trainable + config.vocab_size


@pytest.mark.parametrize("case", GOLDEN_CASES)
def test_golden_round_trip_is_exact(golden_dir, case):
    state, config = load_golden(golden_dir, case)
    variables = from_torch_state_dict(state, config)
    flat = flatten(variables["params"])
    assert {p: v.shape for p, v in flat.items()} == expected_tree_shapes(config)
    assert all(v.dtype == np.float32 for v in flat.values())

    back = to_torch_state_dict(variables, config)
    assert list(back) == list(state)
    for key, value in state.items():
        assert back[key].shape == value.shape, key
        expected = value if value.dtype == np.int64 else value.astype(np.float32)
        assert back[key].dtype == expected.dtype, key
        np.testing.assert_array_equal(back[key], expected, err_msg=key)


def test_golden_transforms_place_heads_and_vectors(golden_dir):
    state, config = load_golden(golden_dir, "emma_small_public")
    params = from_torch_state_dict(state, config)["params"]
    dh = config.encoder_head_dim
    weight = state["emma.encoder.layers.1.self_attn.longformer_self_attn.key_global.weight"].astype(np.float32)
    bias = state["emma.encoder.layers.1.self_attn.longformer_self_attn.key_global.bias"].astype(np.float32)
    kernel = params["encoder"]["layers_1"]["self_attn"]["key_global"]["kernel"]
    for h in (0, 5):
        np.testing.assert_array_equal(kernel[:, h, :], weight[h * dh : (h + 1) * dh].T)
        np.testing.assert_array_equal(params["encoder"]["layers_1"]["self_attn"]["key_global"]["bias"][h], bias[h * dh : (h + 1) * dh])
    out_weight = state["emma.decoder.layers.0.encoder_attn.out_proj.weight"].astype(np.float32)
    out_kernel = params["decoder"]["layers_0"]["encoder_attn"]["out_proj"]["kernel"]
    np.testing.assert_array_equal(out_kernel[3], out_weight[:, 3 * dh : 4 * dh].T)
    np.testing.assert_array_equal(params["final_logits_bias"], state["final_logits_bias"][0].astype(np.float32))
    np.testing.assert_array_equal(params["decoder"]["layers_1"]["fc1"]["kernel"], state["emma.decoder.layers.1.fc1.weight"].astype(np.float32).T)
    np.testing.assert_array_equal(
        params["scene_embeddings"]["layer_norm"]["scale"], state["emma.scene_embeddings.layer_norm.weight"].astype(np.float32)
    )


def test_scanned_and_padded_layout_round_trips():
    config = EMMA_TINY
    state = random_state_dict(config)
    plain = flatten(from_torch_state_dict(state, config)["params"])
    scanned = flatten(from_torch_state_dict(state, config, scan_layers=True, vocab_pad_multiple=128)["params"])
    assert {p: v.shape for p, v in scanned.items()} == expected_tree_shapes(config, scan_layers=True, vocab_pad_multiple=128)
    for i in range(config.encoder_layers):
        np.testing.assert_array_equal(scanned["encoder/layers/fc2/kernel"][i], plain[f"encoder/layers_{i}/fc2/kernel"])
    padded = scanned["word_embeddings/embedding"]
    assert padded.shape[0] == 10368
    np.testing.assert_array_equal(padded[: config.vocab_size], plain["word_embeddings/embedding"])
    assert not padded[config.vocab_size :].any() and not scanned["final_logits_bias"][config.vocab_size :].any()

    back = to_torch_state_dict(unflatten(scanned), config)
    assert list(back) == list(state)
    for key in state:
        np.testing.assert_array_equal(back[key], state[key], err_msg=key)
    assert back["lm_head.weight"] is back["emma.encoder.embed_tokens.weight"]


def test_any_float_dtype_in_float32_or_given_dtype_out():
    config = EMMA_TINY
    state = {k: (v.astype(ml_dtypes.bfloat16) if v.dtype == np.float32 else v) for k, v in random_state_dict(config).items()}
    params = flatten(from_torch_state_dict(state, config)["params"])
    assert {v.dtype for v in params.values()} == {np.dtype(np.float32)}
    np.testing.assert_array_equal(params["encoder/layers_2/fc1/bias"], state["emma.encoder.layers.2.fc1.bias"].astype(np.float32))
    half = flatten(from_torch_state_dict(state, config, dtype=ml_dtypes.bfloat16)["params"])
    assert {v.dtype for v in half.values()} == {np.dtype(ml_dtypes.bfloat16)}


def test_bad_state_dict_lists_every_problem_in_one_error():
    config = EMMA_TINY
    state = dict(random_state_dict(config))
    del state["emma.decoder.layers.1.fc2.bias"]
    state["emma.encoder.embed_positions.weight"] = np.zeros((4, 8), np.float32)
    state["emma.encoder.layers.0.fc1.weight"] = np.zeros((9, 8), np.float32)
    state["lm_head.weight"] = state["lm_head.weight"] + 1.0
    state["emma.object_embeddings.image_position_embeddings.position_ids"] = np.zeros((1, 256), np.int64)
    state["emma.encoder.layers.2.fc1.bias"] = np.zeros((8,), np.int32)
    with pytest.raises(ConversionError) as info:
        from_torch_state_dict(state, config)
    message = str(info.value)
    assert "6 problem(s)" in message
    for fragment in (
        "missing key 'emma.decoder.layers.1.fc2.bias'",
        "unexpected key 'emma.encoder.embed_positions.weight'",
        "key 'emma.encoder.layers.0.fc1.weight': shape (9, 8), expected (8, 8)",
        "key 'lm_head.weight': tied alias of 'emma.scene_embeddings.image_position_embeddings.word_embeddings.weight'",
        "position_ids buffer is not arange(256)",
        "key 'emma.encoder.layers.2.fc1.bias': dtype int32, expected a float dtype",
    ):
        assert fragment in message


def test_lightning_prefixed_keys_get_a_hint():
    state = {"emma." + k: v for k, v in random_state_dict(EMMA_TINY).items()}
    with pytest.raises(ConversionError, match="a Lightning state dict; strip that prefix"):
        from_torch_state_dict(state, EMMA_TINY)


def test_parameters_of_another_config_are_refused():
    variables = from_torch_state_dict(random_state_dict(EMMA_TINY), EMMA_TINY)
    other = EMMA_TINY.replace(encoder_ffn_dim=16, decoder_layers=2, attention_window=(128,) * 3)
    with pytest.raises(ConversionError) as info:
        to_torch_state_dict(variables, other)
    message = str(info.value)
    assert "parameter 'encoder/layers_0/fc1/kernel': shape (8, 8), expected (8, 16)" in message
    assert "unexpected parameter 'decoder/layers_2/fc1/bias'" in message


def test_progress_reports_each_group():
    lines = []
    from_torch_state_dict(random_state_dict(EMMA_TINY), EMMA_TINY, progress=lines.append)
    assert any("encoder layer 2" in line for line in lines)
    assert any("decoder layer 0" in line for line in lines)
    assert sum(int(line.split("(")[1].split()[0]) for line in lines) == 171


@pytest.mark.parametrize("scan_layers, multiple", [(False, 1), (True, 128)])
def test_table_gives_exactly_the_model_tree(scan_layers, multiple):
    import jax
    from flax.linen import meta

    from emma_jax.model import Emma, Runtime, init_variables

    model = Emma(EMMA_TINY, Runtime(scan_layers=scan_layers), vocab_pad_multiple=multiple)
    abstract = jax.eval_shape(lambda: init_variables(model, jax.random.key(0)))
    assert set(abstract) == {"params"}
    model_shapes = {p: tuple(x.shape) for p, x in flatten(meta.unbox(abstract["params"])).items()}
    state = random_state_dict(EMMA_TINY)
    ours = from_torch_state_dict(state, EMMA_TINY, scan_layers=scan_layers, vocab_pad_multiple=multiple)
    assert {p: v.shape for p, v in flatten(ours["params"]).items()} == model_shapes
