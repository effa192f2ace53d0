"""The Flax model's contract: shapes, jit, dropout, dtypes, vocabulary padding, input checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from emma_jax import configs, vocabulary
from emma_jax.data.batch import BatchShape, synthetic_batch
from emma_jax.model import Emma, Runtime
from emma_jax.model.summary import parameter_count
from emma_jax.model.validation import validate_inputs
from emma_jax.model_inputs import MODEL_INPUT_FIELDS

CONFIG = configs.EMMA_TINY
SHAPE = BatchShape(batch_size=4, num_frames=2, num_objects=6, text_length=7, target_length=5)


def model_inputs(batch):
    return {k: v for k, v in batch.items() if k in MODEL_INPUT_FIELDS}


@pytest.fixture(scope="module")
def batch():
    return model_inputs(synthetic_batch(SHAPE, vocab_size=CONFIG.vocab_size, seed=3))


@pytest.fixture(scope="module")
def variables(batch):
    return nn.meta.unbox(Emma(CONFIG).init(jax.random.PRNGKey(0), **batch))


def test_output_shapes(batch, variables):
    out = Emma(CONFIG).apply(variables, **batch, output_hidden_states=True)
    b, t, s = SHAPE.batch_size, SHAPE.target_length, SHAPE.encoder_length
    assert out.logits.shape == (b, t, CONFIG.vocab_size) and out.logits.dtype == jnp.float32
    assert out.encoder_last_hidden_state.shape == (b, s, CONFIG.d_model)
    assert out.encoder_hidden_states.shape == (CONFIG.encoder_layers + 1, b, s, CONFIG.d_model)
    assert out.decoder_hidden_states.shape == (CONFIG.decoder_layers + 1, b, t, CONFIG.d_model)
    np.testing.assert_array_equal(out.encoder_hidden_states[-1], out.encoder_last_hidden_state)


def test_jit_compiles_once_per_shape(batch, variables):
    traces = []

    @jax.jit
    def forward(v, x):
        traces.append(1)
        return Emma(CONFIG).apply(v, **x).logits

    forward(variables, batch)
    other = dict(batch, object_features=batch["object_features"] + 1.0)
    forward(variables, other)
    assert len(traces) == 1
    smaller = model_inputs(synthetic_batch(BatchShape(2, 1, 3, 4, 3), vocab_size=CONFIG.vocab_size))
    forward(variables, smaller)
    assert len(traces) == 2


def test_dropout_only_in_training_and_driven_by_the_rng(batch, variables):
    model = Emma(CONFIG.replace(dropout=0.3))
    eval_a = model.apply(variables, **batch).logits
    eval_b = model.apply(variables, **batch, deterministic=True).logits
    np.testing.assert_array_equal(eval_a, eval_b)
    train = lambda seed: model.apply(variables, **batch, deterministic=False, rngs={"dropout": jax.random.PRNGKey(seed)}).logits
    np.testing.assert_array_equal(train(1), train(1))
    assert np.abs(train(1) - train(2)).max() > 1e-4
    assert np.abs(train(1) - eval_a).max() > 1e-4


def test_dropout_of_an_example_does_not_depend_on_its_batch(batch, variables):
    """Splitting a batch (as devices do) with global example ids gives the same numbers."""
    model = Emma(CONFIG.replace(dropout=0.3))
    rngs = {"dropout": jax.random.PRNGKey(7)}
    full = model.apply(variables, **batch, deterministic=False, rngs=rngs).logits
    half = {k: v[2:] for k, v in batch.items()}
    part = model.apply(variables, **half, example_ids=jnp.arange(2, 4), deterministic=False, rngs=rngs).logits
    np.testing.assert_allclose(part, full[2:], atol=1e-6)


def test_bfloat16_compute_keeps_float32_params_and_logits(batch, variables):
    out = Emma(CONFIG, Runtime(jnp.bfloat16)).apply(variables, **batch)
    ref = Emma(CONFIG).apply(variables, **batch)
    assert out.logits.dtype == jnp.float32
    assert out.encoder_last_hidden_state.dtype == jnp.bfloat16
    assert np.abs(out.logits - ref.logits).max() < 0.05


def test_vocabulary_padding_stays_inside_the_model(batch):
    model = Emma(CONFIG, vocab_pad_multiple=128)
    boxed = model.init(jax.random.PRNGKey(0), **batch)
    table = boxed["params"]["word_embeddings"]["embedding"]
    assert table.value.shape[0] == 10368 and table.names == ("vocab", "embed")
    out = model.apply(nn.meta.unbox(boxed), **batch)
    assert out.logits.shape[-1] == CONFIG.vocab_size


def test_every_parameter_has_logical_axes(batch):
    boxed = Emma(CONFIG).init(jax.random.PRNGKey(0), **batch)
    leaves = jax.tree_util.tree_leaves(boxed["params"], is_leaf=lambda x: isinstance(x, nn.LogicallyPartitioned))
    assert leaves and all(isinstance(x, nn.LogicallyPartitioned) and len(x.names) == x.value.ndim for x in leaves)


def test_pad_row_of_the_word_embedding_starts_at_zero(variables):
    table = variables["params"]["word_embeddings"]["embedding"]
    np.testing.assert_array_equal(table[vocabulary.PAD_ID], 0.0)
    assert np.abs(table[vocabulary.BOS_ID]).max() > 0


def test_parameter_counts_match_the_original():
    """The original's trainable parameters: 19.5M (small) and 133.5M (base), ties counted once."""
    assert parameter_count(configs.EMMA_SMALL) == 19_514_432
    assert parameter_count(configs.EMMA_BASE) == 133_482_240


# --- input validation ----------------------------------------------------------------------


def broken(batch, **changes):
    return {**batch, **changes}


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda b: {"object_features": b["object_features"][..., :100]}, "object_features: expected shape (4, 6, 2048)"),
        (lambda b: {"scene_features": b["scene_features"][..., :10]}, "scene_features: expected shape (4, 2, 1024)"),
        (lambda b: {"attention_mask": b["attention_mask"][:, :-1]}, "attention_mask: expected (B, S) = (4, 15)"),
        (lambda b: {"global_attention_mask": b["global_attention_mask"][:, 1:]}, "global_attention_mask: expected shape (4, 15)"),
        (
            lambda b: {"global_attention_mask": np.ones_like(b["global_attention_mask"])},
            "global_attention_mask: only text tokens (the last 7 positions) may be global, rows [0, 1, 2, 3]",
        ),
        (
            lambda b: {"scene_frame_tokens": np.full_like(b["scene_frame_tokens"], 50)},
            "scene_frame_tokens: expected frame sentinel ids 105..354 or pad 1, got 50",
        ),
        (lambda b: {"object_frame_tokens": np.full_like(b["object_frame_tokens"], 400)}, "object_frame_tokens: expected frame sentinel ids"),
        (
            lambda b: {"visual_token_ids": np.full_like(b["visual_token_ids"], 200)},
            "visual_token_ids: expected visual sentinel ids 5..104 or pad 1, got 200",
        ),
        (lambda b: {"language_token_ids": np.full_like(b["language_token_ids"], 99999)}, "language_token_ids: expected token ids in 0..10251"),
        (lambda b: {"decoder_attention_mask": b["decoder_attention_mask"][:, :2]}, "decoder_attention_mask: expected shape (4, 5)"),
        (lambda b: {"attention_mask": np.ones((4, 15, 15), np.int32)}, "decoder_encoder_attention_mask: required with a 3-D attention_mask"),
    ],
)
def test_bad_inputs_are_refused_with_a_clear_message(batch, change, message):
    with pytest.raises(ValueError, match=None) as error:
        validate_inputs(CONFIG, broken(batch, **change(batch)))
    assert message in str(error.value)


def test_valid_inputs_pass_and_all_problems_are_listed(batch):
    validate_inputs(CONFIG, batch)
    bad = broken(batch, visual_token_ids=np.full_like(batch["visual_token_ids"], 200), object_features=batch["object_features"][..., :3])
    with pytest.raises(ValueError) as error:
        validate_inputs(CONFIG, bad)
    assert "visual_token_ids" in str(error.value) and "object_features" in str(error.value)


@pytest.mark.parametrize("kernels", ["xla", "native"])
@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("rows", [8, 6, 1])
def test_flat_affine_accumulates_bfloat16_in_float32(rows, transposed, kernels, request, traced_with):
    """bf16 operands, a float32 dot (the form XLA:CPU runs on AMX), the bias added, one rounding.

    Summed in bf16, the 256 products of (1 + 2^-7)^2 would lose most of their fractions; the sum,
    260.016, plus a bias of 1 rounds to 262, where rounding first and adding the bias in bf16
    gives 260 (a tie, to even). XLA's dot gets one row padded to four, so that XLA:CPU keeps the
    bf16 kernel; a few rows times a transposed matrix go to the native kernel where it is built.
    """
    from emma_jax import native
    from emma_jax.model.layers import flat_affine

    if kernels == "native":
        request.getfixturevalue("native_kernel")  # skips where the kernel cannot run
    x = jnp.full((rows, 256), 1.0 + 2.0**-7, jnp.bfloat16)
    kernel = jnp.full((4, 256) if transposed else (256, 4), 1.0 + 2.0**-7, jnp.bfloat16)
    bias = jnp.ones((4,), jnp.float32)
    affine = jax.jit(flat_affine, static_argnames="transposed")
    with traced_with(native_kernel=kernels == "native"):
        lowered = affine.lower(x, kernel, bias, transposed=transposed).as_text()
        got = affine(x, kernel, bias, transposed=transposed)
    dot_rows = max(rows, 4)
    xla_dot = f"(tensor<{dot_rows}x256xbf16>, tensor<{'4x256' if transposed else '256x4'}xbf16>) -> tensor<{dot_rows}x4xf32>"
    native_call = f"custom_call @{native.TARGET}"
    if kernels == "native" and transposed and rows <= native.MAX_ROWS:
        assert native_call in lowered and "dot_general" not in lowered
    else:
        assert xla_dot in lowered and native_call not in lowered
    matrix = kernel.T if transposed else kernel
    exact = (x.astype(jnp.float32) @ matrix.astype(jnp.float32) + bias).astype(jnp.bfloat16)
    assert got.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(exact, np.float32))


@pytest.mark.parametrize("transposed", [False, True])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_flat_affine_gradients_are_the_plain_matmuls_and_a_float32_sum(dtype, transposed):
    from emma_jax.model.layers import flat_affine

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 5, 8)), dtype)
    kernel = jnp.asarray(rng.normal(size=(8, 3)), dtype)
    bias = jnp.asarray(rng.normal(size=(3,)), jnp.float32)
    stored = kernel.T if transposed else kernel
    cotangent = jnp.asarray(rng.normal(size=(2, 5, 3)), dtype)
    _, vjp = jax.vjp(lambda x, k, b: flat_affine(x, k, b, transposed=transposed), x, stored, bias)
    grad_x, grad_kernel, grad_bias = vjp(cotangent)
    f32 = lambda a: np.asarray(a, np.float32)
    want_x = f32(cotangent) @ f32(kernel).T
    want_kernel = f32(x).reshape(10, 8).T @ f32(cotangent).reshape(10, 3)
    grad_kernel = grad_kernel.T if transposed else grad_kernel
    assert grad_x.dtype == dtype and grad_kernel.dtype == dtype and grad_bias.dtype == jnp.float32
    tol = 1e-6 if dtype == jnp.float32 else 2**-8  # bf16: one rounding of the float32 result
    np.testing.assert_allclose(f32(grad_x), want_x, rtol=tol, atol=tol)
    np.testing.assert_allclose(f32(grad_kernel), want_kernel, rtol=tol, atol=tol)
    np.testing.assert_allclose(f32(grad_bias), f32(cotangent).sum(axis=(0, 1)), rtol=1e-6, atol=1e-6)  # summed in float32


@pytest.mark.parametrize("scan_layers", [False, True])
def test_out_in_kernel_layout_computes_the_same_function(batch, variables, scan_layers):
    """Kernels relaid by axis name to torch's (out, in) give the same logits, and relay back exactly."""
    from flax.linen import meta

    from emma_jax.model import init_variables, with_kernel_layout

    model = Emma(CONFIG, Runtime(scan_layers=scan_layers))
    params = meta.unbox(init_variables(model, jax.random.PRNGKey(0))["params"]) if scan_layers else variables["params"]
    relaid_model, relaid = with_kernel_layout(model, params, "out_in")
    attention = lambda p: (p["decoder"]["layers"] if scan_layers else p["decoder"]["layers_0"])["self_attn"]
    q, q_out_in = attention(params)["q_proj"]["kernel"], attention(relaid)["q_proj"]["kernel"]
    lead = 1 if scan_layers else 0  # the stacked layers axis stays first
    assert q_out_in.shape == q.shape[:lead] + q.shape[lead + 1 :] + q.shape[lead : lead + 1]
    boxed = jax.eval_shape(lambda: init_variables(relaid_model, jax.random.PRNGKey(0)))["params"]
    assert attention(boxed)["q_proj"]["kernel"].names == ("layers",) * lead + ("heads", "kv", "embed")
    want = model.apply({"params": params}, **batch).logits
    got = relaid_model.apply({"params": relaid}, **batch).logits
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    back_model, back = with_kernel_layout(relaid_model, relaid, "in_out")
    assert back_model.runtime.kernel_layout == "in_out"
    jax.tree.map(np.testing.assert_array_equal, back, params)


def test_unknown_kernel_layout_is_refused(batch):
    with pytest.raises(ValueError, match="kernel_layout must be one of"):
        Emma(CONFIG, Runtime(kernel_layout="columns")).init(jax.random.PRNGKey(0), **batch)


def test_relayout_names_a_parameter_the_model_lacks(variables):
    from emma_jax.model import with_kernel_layout

    params = dict(variables["params"], extra_head={"kernel": np.zeros((3, 4), np.float32)})
    with pytest.raises(ValueError, match="extra_head.*is not one of the model's"):
        with_kernel_layout(Emma(CONFIG), params, "out_in")
