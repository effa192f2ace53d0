"""The written pytorch_model.bin loads strictly into a PyTorch module tree with the original's names,
and that module's forward (the reference's dense formulation, §3) gives our logits.

The original package is not installable here, so the module tree is built from the reference
(§2 key list and sharing, §3 forward, 2-D masks): one word embedding handed to five places and
tied to `lm_head`, one coordinate projection shared by scene and object embeddings, and a
`final_logits_bias` buffer.
"""

import math

import numpy as np
import pytest
import torch
from test_convert_names import load_golden
from torch import nn
from torch.nn import functional as F

from emma_jax.configs import EmmaConfig
from emma_jax.convert import expected_tree_shapes, from_torch_state_dict, original, torch_keys
from emma_jax.data.batch import BatchShape, synthetic_batch
from emma_jax.model.params import unflatten

NEG = -1e9
INPUTS = (
    "scene_features", "scene_coordinates", "scene_frame_tokens", "object_features", "object_coordinates",
    "object_frame_tokens", "visual_token_ids", "language_token_ids", "attention_mask", "global_attention_mask",
    "decoder_input_ids", "decoder_attention_mask",
)  # fmt: skip


def layer_norm(d):
    return nn.LayerNorm(d, eps=1e-5)


class ImagePositionEmbeddings(nn.Module):
    def __init__(self, c, word):
        super().__init__()
        self.register_buffer("position_ids", torch.arange(c.max_frame_embeddings)[None])
        self.word_embeddings = word
        self.projection = nn.Linear(c.image_coordinates_dim, c.d_model)


class VisualEmbeddings(nn.Module):
    def __init__(self, c, features_dim, position, word=None):
        super().__init__()
        self.obj_embedding = nn.Linear(features_dim, c.d_model)
        self.layer_norm = layer_norm(c.d_model)
        if word is not None:
            self.word_embeddings = word
        self.image_position_embeddings = position


class LongformerSelfAttention(nn.Module):
    def __init__(self, c):
        super().__init__()
        for name in ("query", "key", "value", "query_global", "key_global", "value_global"):
            setattr(self, name, nn.Linear(c.d_model, c.d_model))


class EncoderAttention(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.longformer_self_attn = LongformerSelfAttention(c)
        self.output = nn.Linear(c.d_model, c.d_model)


class EncoderLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.self_attn = EncoderAttention(c)
        self.self_attn_layer_norm = layer_norm(c.d_model)
        self.fc1 = nn.Linear(c.d_model, c.encoder_ffn_dim)
        self.fc2 = nn.Linear(c.encoder_ffn_dim, c.d_model)
        self.final_layer_norm = layer_norm(c.d_model)


class Attention(nn.Module):
    def __init__(self, c):
        super().__init__()
        for name in ("k_proj", "v_proj", "q_proj", "out_proj"):
            setattr(self, name, nn.Linear(c.d_model, c.d_model))


class DecoderLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.self_attn = Attention(c)
        self.self_attn_layer_norm = layer_norm(c.d_model)
        self.encoder_attn = Attention(c)
        self.encoder_attn_layer_norm = layer_norm(c.d_model)
        self.fc1 = nn.Linear(c.d_model, c.decoder_ffn_dim)
        self.fc2 = nn.Linear(c.decoder_ffn_dim, c.d_model)
        self.final_layer_norm = layer_norm(c.d_model)


class Encoder(nn.Module):
    def __init__(self, c, word):
        super().__init__()
        self.embed_tokens = word
        self.layers = nn.ModuleList(EncoderLayer(c) for _ in range(c.encoder_layers))
        self.layernorm_embedding = layer_norm(c.d_model)
        self.embed_text_positions = nn.Embedding(c.max_encoder_position_embeddings, c.d_model)


class Decoder(nn.Module):
    def __init__(self, c, word):
        super().__init__()
        self.embed_tokens = word
        self.embed_positions = nn.Embedding(c.max_decoder_position_embeddings, c.d_model)
        self.layers = nn.ModuleList(DecoderLayer(c) for _ in range(c.decoder_layers))
        self.layernorm_embedding = layer_norm(c.d_model)


class EmmaModel(nn.Module):
    def __init__(self, c):
        super().__init__()
        word = nn.Embedding(c.vocab_size, c.d_model, padding_idx=c.pad_token_id)
        position = ImagePositionEmbeddings(c, word)
        self.scene_embeddings = VisualEmbeddings(c, c.scene_features_dim, position)
        self.object_embeddings = VisualEmbeddings(c, c.object_features_dim, position, word)
        self.encoder = Encoder(c, word)
        self.decoder = Decoder(c, word)


class EmmaForConditionalGeneration(nn.Module):
    def __init__(self, c: EmmaConfig):
        super().__init__()
        self.config = c
        self.register_buffer("final_logits_bias", torch.zeros(1, c.vocab_size))
        self.emma = EmmaModel(c)
        self.lm_head = nn.Linear(c.d_model, c.vocab_size, bias=False)
        self.lm_head.weight = self.emma.encoder.embed_tokens.weight

    def forward(self, **x):
        c, m = self.config, self.emma
        word, proj = m.encoder.embed_tokens, m.scene_embeddings.image_position_embeddings.projection
        scene = m.scene_embeddings
        scene = scene.layer_norm(scene.obj_embedding(x["scene_features"]) + word(x["scene_frame_tokens"])
                                 + proj(x["scene_coordinates"]))  # fmt: skip
        obj = m.object_embeddings
        obj = obj.layer_norm(obj.obj_embedding(x["object_features"]) + word(x["visual_token_ids"])
                             + word(x["object_frame_tokens"]) + proj(x["object_coordinates"]))  # fmt: skip
        text_ids = x["language_token_ids"]
        positions = m.encoder.embed_text_positions(torch.arange(text_ids.shape[1]))
        text = m.encoder.layernorm_embedding(word(text_ids) + positions)
        h = m.encoder.layernorm_embedding(torch.cat([scene, obj, text], dim=1))
        real, glob = x["attention_mask"].bool(), x["global_attention_mask"].bool()
        for layer, window in zip(m.encoder.layers, c.attention_window):
            h = encoder_layer(layer, h, real, glob, window // 2, c.encoder_attention_heads)
        dec_ids = x["decoder_input_ids"]
        y = m.decoder.layernorm_embedding(word(dec_ids) + m.decoder.embed_positions(torch.arange(dec_ids.shape[1])))
        t = dec_ids.shape[1]
        causal = torch.tril(torch.ones(t, t, dtype=torch.bool))[None] & x["decoder_attention_mask"].bool()[:, None, :]
        cross = real[:, None, :].expand(-1, t, -1)
        for layer in m.decoder.layers:
            y = layer.self_attn_layer_norm(y + attend(layer.self_attn, y, y, causal, c.decoder_attention_heads))
            y = layer.encoder_attn_layer_norm(y + attend(layer.encoder_attn, y, h, cross, c.decoder_attention_heads))
            y = layer.final_layer_norm(y + layer.fc2(F.gelu(layer.fc1(y))))
        return self.lm_head(y) + self.final_logits_bias


def heads(x, n):
    b, s, d = x.shape
    return x.view(b, s, n, d // n).transpose(1, 2)


def scores_to_output(q, k, v, allowed):
    """Masked softmax attention per head: q,k,v (B,H,S,dh), allowed (B,S,S) -> (B,S,D)."""
    scores = (q @ k.transpose(-1, -2)).masked_fill(~allowed[:, None], NEG)
    out = torch.softmax(scores.float(), dim=-1) @ v
    return out.transpose(1, 2).flatten(2)


def attend(attn, y, memory, allowed, n):
    dh = y.shape[-1] // n
    q = heads(attn.q_proj(y) / math.sqrt(dh), n)
    return attn.out_proj(scores_to_output(q, heads(attn.k_proj(memory), n), heads(attn.v_proj(memory), n), allowed))


def encoder_layer(layer, h, real, glob, w, n):
    """One post-LN encoder layer with the dense Longformer formulation (reference §3.6)."""
    a = layer.self_attn.longformer_self_attn
    dh = h.shape[-1] // n
    s = h.shape[1]
    idx = torch.arange(s)
    band = (idx[:, None] - idx[None, :]).abs() <= w
    local_allowed = (band[None] & real[:, None, :] & ~glob[:, None, :]) | glob[:, None, :]
    local = scores_to_output(heads(a.query(h) / math.sqrt(dh), n), heads(a.key(h), n), heads(a.value(h), n), local_allowed)
    global_allowed = real[:, None, :].expand(-1, s, -1)
    glob_out = scores_to_output(heads(a.query_global(h) / math.sqrt(dh), n), heads(a.key_global(h), n),
                                heads(a.value_global(h), n), global_allowed)  # fmt: skip
    mixed = torch.where(glob[..., None], glob_out, local) * real[..., None]
    h = layer.self_attn_layer_norm(h + layer.self_attn.output(mixed))
    return layer.final_layer_norm(h + layer.fc2(F.gelu(layer.fc1(h))))


def torch_logits(module, inputs):
    tensors = {k: torch.from_numpy(np.asarray(inputs[k])) for k in INPUTS}
    tensors = {k: (v.long() if not v.is_floating_point() else v) for k, v in tensors.items()}
    with torch.no_grad():
        return module(**tensors).numpy()


def load_strict(folder, config):
    module = EmmaForConditionalGeneration(config)
    state = torch.load(folder / "pytorch_model.bin", weights_only=True)
    module.load_state_dict(state, strict=True)
    return module.eval()


def random_variables(config, seed):
    """Our parameters with random weights, biases and norms (std 0.1; norm scales around 1)."""
    rng = np.random.default_rng(seed)
    flat = {path: (path.endswith("/scale") + 0.1 * rng.standard_normal(shape)).astype(np.float32)
            for path, shape in expected_tree_shapes(config).items()}  # fmt: skip
    return {"params": unflatten(flat)}


def test_module_tree_has_the_table_keys():
    config = EmmaConfig(d_model=8, encoder_layers=2, decoder_layers=1, encoder_attention_heads=2,
                        decoder_attention_heads=2, encoder_ffn_dim=4, decoder_ffn_dim=4,
                        max_decoder_position_embeddings=8, attention_window=(4, 4))  # fmt: skip
    assert list(EmmaForConditionalGeneration(config).state_dict()) == torch_keys(config)


def test_reference_module_reproduces_the_golden_logits(golden_dir):
    state, config = load_golden(golden_dir, "emma_small_multiframe_public")
    module = EmmaForConditionalGeneration(config)
    module.load_state_dict({k: torch.from_numpy(v.astype(np.int64 if v.dtype == np.int64 else np.float32))
                            for k, v in state.items()}, strict=True)  # fmt: skip
    with np.load(golden_dir / "emma_small_multiframe_public.npz") as z:
        logits = torch_logits(module.eval(), z)
        valid = z["decoder_valid_mask"]
        assert np.abs(logits - z["logits"])[valid].max() < 1e-4


@pytest.mark.parametrize("case", [pytest.param("golden", marks=pytest.mark.slow), "random"])
def test_written_bin_loads_strictly_and_gives_our_logits(golden_dir, tmp_path, case):
    import jax

    from emma_jax.model import Emma

    if case == "golden":
        state, config = load_golden(golden_dir, "emma_small_multiframe_public")
        variables = from_torch_state_dict(state, config)
        with np.load(golden_dir / "emma_small_multiframe_public.npz") as z:
            inputs = {k: z[k] for k in INPUTS}
    else:  # windows shorter than the sequence, different per layer; random biases and norms
        config = EmmaConfig(d_model=16, encoder_layers=2, decoder_layers=2, encoder_attention_heads=4,
                            decoder_attention_heads=4, encoder_ffn_dim=24, decoder_ffn_dim=20,
                            max_decoder_position_embeddings=16, max_frame_embeddings=64, attention_window=(4, 8))  # fmt: skip
        variables = random_variables(config, seed=1)
        inputs = synthetic_batch(BatchShape(2, 3, 24, 10, 6), seed=2, vocab_size=config.vocab_size)
        inputs = {k: inputs[k] for k in INPUTS}
    out = original.export_original(variables, config, tmp_path / "out", formats=["hf"])
    module = load_strict(out / "hf", config)
    forward = jax.jit(lambda v, x: Emma(config).apply(v, **x, deterministic=True).logits)
    ours = np.asarray(forward(variables, inputs))
    theirs = torch_logits(module, inputs)
    valid = np.asarray(inputs["decoder_attention_mask"]).astype(bool)
    assert ours.shape == theirs.shape
    assert np.abs(ours - theirs)[valid].max() < 1e-4


@pytest.mark.parametrize("policy, vocab_size", [("pretrain", 10252), ("action", 10253), ("cr", 10258), ("combined", 10259)])
def test_lightning_checkpoint_loads_strictly_into_each_policy_class(tmp_path, policy, vocab_size):
    """`Policy.load_from_checkpoint` builds the module (`self.emma`) from the class's config folder
    and loads `state_dict` with strict=True; this does the same with the reference module tree."""
    from emma_jax.configs import EMMA_TINY

    variables = random_variables(EMMA_TINY.with_vocabulary("combined"), seed=2)
    out = original.export_original(variables, EMMA_TINY.with_vocabulary("combined"), tmp_path / "out",
                                   formats=["lightning"], policies=[policy], model_name="hw/emma")  # fmt: skip
    suffix = {"pretrain": ""}.get(policy, f"-{policy}")
    config = EmmaConfig.from_json(out / "hw" / f"emma{suffix}" / "config.json")
    assert config.vocab_size == vocab_size
    lightning_module = nn.Module()
    lightning_module.emma = EmmaForConditionalGeneration(config)
    checkpoint = torch.load(out / f"{policy}.ckpt", weights_only=True)
    lightning_module.load_state_dict(checkpoint["state_dict"], strict=True)
    assert checkpoint["hyper_parameters"]["model_name"] == "hw/emma"
