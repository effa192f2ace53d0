"""Cached, jitted decoding against plain step-by-step decoding without a cache.

The references here run the full model on a fixed-size decoder buffer at every step (causal
attention makes the later slots irrelevant) and re-implement HF 4.18's greedy and beam search
with Python lists, so they share no code with `emma_jax.evaluation.decoding`.
"""

import dataclasses
import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.linen import meta

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.convert import from_torch_state_dict
from emma_jax.data.batch import BatchShape, EncodedExample, collate, synthetic_batch, synthetic_examples
from emma_jax.evaluation import decoding
from emma_jax.model import Emma, Runtime, check_params
from emma_jax.model.emma import init_variables
from emma_jax.model_inputs import ENCODER_INPUT_FIELDS

EOS, PAD, START = vocabulary.EOS_ID, vocabulary.PAD_ID, vocabulary.EOS_ID
CONFIG = EmmaConfig(
    vocab_size=vocabulary.variant("cr").vocab_size,
    d_model=16,
    encoder_layers=1,
    decoder_layers=2,
    encoder_attention_heads=2,
    decoder_attention_heads=2,
    encoder_ffn_dim=32,
    decoder_ffn_dim=32,
    max_decoder_position_embeddings=32,
    attention_window=(8,),
    scene_features_dim=8,
    object_features_dim=8,
    init_std=0.5,  # peaked logits: no near-ties between candidate tokens
)
SHAPE = BatchShape(batch_size=3, num_frames=2, num_objects=6, text_length=7, target_length=10)


def random_params(model, seed=1):
    """N(0, init_std) parameters of the model's shapes, drawn with numpy (no init compilation)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: meta.unbox(init_variables(model, jax.random.key(0))["params"]))
    return jax.tree.map(lambda s: (rng.standard_normal(s.shape) * model.config.init_std).astype(np.float32), shapes)


@pytest.fixture(scope="module")
def tiny():
    model = Emma(CONFIG)
    params = random_params(model)
    batch = synthetic_batch(SHAPE, seed=3, scene_features_dim=8, object_features_dim=8)
    return model, params, batch


def full_logits_fn(model, params, batch, length):
    """ids (N, length) -> logits (N, length, V) of the uncached model; N = B * beams."""
    fields = {k: batch[k] for k in ENCODER_INPUT_FIELDS}
    cross = batch.get("decoder_encoder_attention_mask")

    @jax.jit
    def run(ids):
        beams = ids.shape[0] // fields["language_token_ids"].shape[0]
        inputs = {k: jnp.repeat(v, beams, axis=0) for k, v in fields.items()}
        extra = {} if cross is None else {"decoder_encoder_attention_mask": jnp.repeat(cross[:, :length], beams, axis=0)}
        out = model.apply(
            {"params": params}, **inputs, decoder_input_ids=ids, decoder_attention_mask=jnp.ones_like(ids), **extra
        )
        return out.logits

    return lambda ids: np.array(run(jnp.asarray(ids)), np.float32)


def log_softmax(x):
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def banned(length, prefix_length, vocab, min_length=0, forbidden=(), allowed=None):
    mask = np.zeros(vocab, bool)
    mask[list(forbidden)] = True
    if length < min_length:
        mask[EOS] = True
    if allowed is not None and length - prefix_length < len(allowed):
        mask |= ~allowed[length - prefix_length]
    return mask


def reference_greedy(logits_fn, prefix, max_length, **constraints):
    batch, p = prefix.shape
    tokens = np.full((batch, max_length), PAD, np.int32)
    tokens[:, :p] = prefix
    finished = np.zeros(batch, bool)
    for t in range(p, max_length):
        logits = logits_fn(tokens)[:, t - 1]
        logits[:, banned(t, p, logits.shape[-1], **constraints)] = -np.inf
        token = np.where(finished, PAD, logits.argmax(-1))
        tokens[:, t] = token
        finished |= token == EOS
        if finished.all():
            break
    return tokens


def initial_beam_scores(batch, beams):
    """HF's start: beam 0 of each row at 0, the others at -1e9, flattened (B*K,)."""
    scores = np.zeros((batch, beams), np.float32)
    scores[:, 1:] = -1e9
    return scores.reshape(-1)


def add_hypothesis(hyps, beams, tokens, total, length_penalty=1.0):
    """HF 4.18 `BeamHypotheses.add` on a list of (score, tokens): keep the `beams` best."""
    score = total / len(tokens) ** length_penalty
    if len(hyps) < beams or score > min(s for s, _ in hyps):
        hyps.append((score, list(tokens)))
        if len(hyps) > beams:
            hyps.remove(min(hyps, key=lambda h: h[0]))


def reference_beam(logits_fn, prefix, max_length, beams, length_penalty=1.0, **constraints):
    """HF 4.18 BeamSearchScorer, literally: lists of hypotheses, candidates visited in rank order."""
    batch, p = prefix.shape
    ids = np.repeat(prefix, beams, axis=0)
    beam_scores = initial_beam_scores(batch, beams)
    hyps = [[] for _ in range(batch)]
    done = [False] * batch

    def add(b, tokens, total):
        add_hypothesis(hyps[b], beams, tokens, total, length_penalty)

    cur = p
    while True:
        buffer = np.full((batch * beams, max_length), PAD, np.int32)
        buffer[:, :cur] = ids
        logp = log_softmax(logits_fn(buffer)[:, cur - 1])
        vocab = logp.shape[-1]
        logp[:, banned(cur, p, vocab, **constraints)] = -np.inf
        scores = (logp + beam_scores[:, None]).reshape(batch, beams * vocab)
        next_scores = np.zeros((batch, beams), np.float32)
        next_tokens = np.full((batch, beams), PAD)
        next_rows = np.zeros((batch, beams), int)
        for b in range(batch):
            order = np.argsort(-scores[b], kind="stable")[: 2 * beams]
            if done[b]:
                next_rows[b] = b * beams
                continue
            j = 0
            for rank, flat in enumerate(order):
                row, token, score = b * beams + flat // vocab, flat % vocab, scores[b, flat]
                if token == EOS:
                    if rank < beams:
                        add(b, ids[row].copy(), score)
                else:
                    next_scores[b, j], next_tokens[b, j], next_rows[b, j] = score, token, row
                    j += 1
                if j == beams:
                    break
            best = scores[b, order[0]]
            done[b] = len(hyps[b]) >= beams and min(s for s, _ in hyps[b]) >= best / cur**length_penalty
        beam_scores = next_scores.reshape(-1)
        ids = np.concatenate([ids[next_rows.reshape(-1)], next_tokens.reshape(-1, 1)], axis=1)
        cur += 1
        if all(done) or cur >= max_length:
            break
    out = np.full((batch, max_length), PAD, np.int32)
    best_scores = np.zeros(batch, np.float32)
    for b in range(batch):
        if not done[b]:
            for j in range(beams):
                add(b, ids[b * beams + j], beam_scores[b * beams + j])
        score, tokens = max(hyps[b], key=lambda h: h[0])
        out[b, : len(tokens)] = tokens
        if len(tokens) < max_length:
            out[b, len(tokens)] = EOS
        best_scores[b] = score
    return out, best_scores


def constraint_progress(phrases, sequence):
    """HF 4.18 `ConstraintListState.reset(sequence)` with one `DisjunctiveConstraint`, literally:
    (completed, the phrase prefix in progress)."""
    current = []
    for token in sequence:
        if len(current) + 1 <= max(map(len, phrases)) and any(p[: len(current) + 1] == current + [token] for p in phrases):
            current = current + [token]
            if current in phrases:
                return True, []
        else:
            current = []  # a token that does not advance resets the constraint; it is not re-read
    return False, current


def advance_tokens(phrases, current):
    """`DisjunctiveConstraint.advance()`: the trie's next tokens in insertion order."""
    tokens = []
    for phrase in phrases:
        if phrase[: len(current)] == current and len(phrase) > len(current) and phrase[len(current)] not in tokens:
            tokens.append(phrase[len(current)])
    return tokens


def reference_constrained_beam(logits_fn, prefix, max_length, beams, phrases, **constraints):
    """HF 4.18 `constrained_beam_search` + `ConstrainedBeamSearchScorer`, literally (lists, banks,
    round-robin over banks, advancing candidates scored by their token's log-prob alone)."""
    batch, p = prefix.shape
    seqlen = max(map(len, phrases))
    ids = [list(row) for row in np.repeat(prefix, beams, axis=0)]
    beam_scores = initial_beam_scores(batch, beams)
    hyps = [[] for _ in range(batch)]
    done = [False] * batch

    def add(b, tokens, total):
        add_hypothesis(hyps[b], beams, tokens, total)

    def bank(sequence):
        completed, current = constraint_progress(phrases, sequence)
        return seqlen if completed else len(current)

    cur = p
    while True:
        buffer = np.full((batch * beams, max_length), PAD, np.int32)
        buffer[:, :cur] = np.array(ids)
        logp = log_softmax(logits_fn(buffer)[:, cur - 1])
        vocab = logp.shape[-1]
        logp[:, banned(cur, p, vocab, **constraints)] = -np.inf
        scores = (logp + beam_scores[:, None]).reshape(batch, beams * vocab)
        chosen = []
        for b in range(batch):
            order = np.argsort(-scores[b], kind="stable")[: 2 * beams]
            if done[b]:
                chosen += [(0.0, PAD, 0)] * beams
                continue
            sent = []
            for rank, flat in enumerate(order):
                row, token, score = b * beams + flat // vocab, flat % vocab, scores[b, flat]
                if token == EOS:
                    if rank < beams and constraint_progress(phrases, ids[row])[0]:
                        add(b, ids[row], score)
                    continue
                sent.append((score, token, row))
                if len(sent) == beams:
                    break
            seqs = [ids[row] + [token] for _, token, row in sent]
            new = []
            for j in range(beams):
                row = b * beams + j
                completed, current = constraint_progress(phrases, ids[row])
                if completed:
                    continue
                for token in advance_tokens(phrases, current):
                    if ids[row] + [token] not in seqs:
                        seqs.append(ids[row] + [token])
                        new.append((logp[row, token], token, row))
            if new:
                candidates = sent + new
                banks = [bank(ids[row] + [token]) for _, token, row in candidates]
                zipped = [k * 100 + score for k, (score, _, _) in zip(banks, candidates)]
                indices = sorted(range(len(candidates)), key=lambda i: -zipped[i])
                increments, counter, current_bank = [], -1, banks[indices[0]]
                for i in indices:
                    counter = counter + 1 if banks[i] == current_bank else 0
                    current_bank = banks[i]
                    increments.append(counter)
                picked = [indices[i] for i in np.argsort(increments, kind="mergesort")][:beams]
                sent = [candidates[i] for i in picked]
            chosen += sent
            best = scores[b, order[0]]
            done[b] = done[b] or (len(hyps[b]) >= beams and min(s for s, _ in hyps[b]) >= best / cur)
        beam_scores = np.array([c[0] for c in chosen], np.float32)
        ids = [ids[row] + [token] for _, token, row in chosen]
        cur += 1
        if all(done) or cur >= max_length:
            break
    out = np.full((batch, max_length), PAD, np.int32)
    for b in range(batch):
        if not done[b]:
            met = [j for j in range(beams) if constraint_progress(phrases, ids[b * beams + j])[0]]
            for j in met or range(beams):
                add(b, ids[b * beams + j], beam_scores[b * beams + j])
        _, tokens = sorted(hyps[b], key=lambda h: h[0])[-1]
        out[b, : len(tokens)] = tokens
        if len(tokens) < max_length:
            out[b, len(tokens)] = EOS
    return out


def start_prefix(batch_size):
    return np.full((batch_size, 1), START, np.int32)


LENGTH = 10  # one decoder length for most tests, so compilations are shared


@pytest.fixture(scope="module")
def logits_fn(tiny):
    model, params, batch = tiny
    return full_logits_fn(model, params, batch, LENGTH)


def test_greedy_equals_uncached_step_by_step(tiny, logits_fn):
    model, params, batch = tiny
    out = decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH))
    np.testing.assert_array_equal(np.asarray(out.tokens), reference_greedy(logits_fn, start_prefix(3), LENGTH))
    assert (np.asarray(out.tokens)[:, 2:] != PAD).any()


def test_beam_search_equals_hf_reference(tiny, logits_fn):
    model, params, batch = tiny
    out = decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH, num_beams=3))
    tokens, scores = reference_beam(logits_fn, start_prefix(3), LENGTH, 3)
    np.testing.assert_array_equal(np.asarray(out.tokens), tokens)
    np.testing.assert_allclose(np.asarray(out.scores), scores, rtol=1e-4)


def test_one_compilation_per_shape(tiny):
    model, params, batch = tiny
    cfg = decoding.DecodingConfig(max_length=LENGTH, num_beams=3)
    decoding.generate(model, params, batch, cfg)
    before = decoding._generate._cache_size()
    other = synthetic_batch(SHAPE, seed=11, scene_features_dim=8, object_features_dim=8)
    decoding.generate(model, params, other, cfg, forbidden_token_ids=[7, 8])
    assert decoding._generate._cache_size() == before


def _while_bodies(hlo: str) -> list[str]:
    """The text of every while loop body computation in a compiled module's HLO."""
    names = set(re.findall(r"while\(.*?body=%?([\w.\-]+)", hlo))
    computations = re.split(r"\n(?=\S)", hlo)
    return [c for c in computations if c.split(" ", 1)[0].lstrip("%") in names]


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_greedy_loop_does_not_copy_the_self_attention_cache(tiny, dtype):
    """Each step writes its keys/values into the carried cache in place: no cache-sized copy in
    the loop body. (Read through a (B, H, …) view, or converted from bfloat16 for the attention
    dots, each cache was written by two fusions and copied two to four times a step.)"""
    model, params, batch = tiny
    model, params = decoding.prepare(Emma(CONFIG, Runtime(dtype)), params)
    inputs = {k: batch[k][:1] for k in ENCODER_INPUT_FIELDS}  # batch 1, the agent's
    cache_elements = CONFIG.decoder_attention_heads * LENGTH * (CONFIG.d_model // CONFIG.decoder_attention_heads)
    vocab = CONFIG.vocab_size
    args = (params, inputs, start_prefix(1), None, decoding._forbidden_mask((), vocab), decoding._allowed_mask(None, 1, vocab), None)
    cfg = decoding.DecodingConfig(max_length=LENGTH)
    hlo = decoding._generate.lower(model, *args, config=cfg, prefix_length=1, search="greedy").compile().as_text()
    bodies = _while_bodies(hlo)
    assert bodies
    copied = [math.prod(map(int, dims.split(","))) for body in bodies for dims in re.findall(r"= \w+\[([\d,]+)\]\S* copy\(", body)]
    assert cache_elements not in copied, f"the loop body copies {copied.count(cache_elements)} cache-sized buffers"


def test_beam_one_equals_greedy(tiny):
    model, params, batch = tiny
    cfg = decoding.DecodingConfig(max_length=LENGTH)
    greedy = decoding.generate(model, params, batch, cfg)
    beam = decoding.generate(model, params, batch, cfg, search="beam")
    np.testing.assert_array_equal(np.asarray(beam.tokens), np.asarray(greedy.tokens))


def test_decoder_prefix_is_continued(tiny, logits_fn):
    model, params, batch = tiny
    prefix = np.array([[START, 0, 400, 401, 402]] * 3, np.int32)
    prefix[1, 2:] = [500, 501, 502]
    out = np.asarray(decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH), decoder_prefix=prefix).tokens)
    np.testing.assert_array_equal(out[:, :5], prefix)
    np.testing.assert_array_equal(out, reference_greedy(logits_fn, prefix, LENGTH))


def test_contextual_routing_first_tokens_are_forced(tiny, logits_fn):
    model, params, batch = tiny
    steps = decoding.contextual_routing_first_tokens("cr")
    allowed = decoding.allowed_token_mask(CONFIG.vocab_size, steps)
    cfg = decoding.DecodingConfig(max_length=LENGTH, num_beams=2)
    out = np.asarray(decoding.generate(model, params, batch, cfg, allowed_tokens=allowed).tokens)
    for k, ids in enumerate(steps):
        assert np.isin(out[:, 1 + k], ids).all(), (k, out[:, 1 + k])
    expected, _ = reference_beam(logits_fn, start_prefix(3), LENGTH, 2, allowed=allowed)
    np.testing.assert_array_equal(out, expected)


CR_PHRASES = [[vocabulary.variant("cr").token_id(kind), vocabulary.variant("cr").token_id(match)]
              for kind in ("<act>", "<search>") for match in vocabulary.CR_TOKENS[2:]]


@pytest.mark.parametrize("beams, min_length, prefix_tokens", [(2, 1, ()), (3, 0, ()), (2, 0, (CR_PHRASES[5][0],))])
def test_constrained_beam_search_equals_hf_reference(tiny, logits_fn, beams, min_length, prefix_tokens):
    """The CR policy's force_words_ids: HF 4.18's constrained beam search, token for token; every
    output holds one of the eight <act>|<search> x match pairs (a prefix ending in <search> counts)."""
    model, params, batch = tiny
    prefix = np.concatenate([start_prefix(3), np.full((3, len(prefix_tokens)), prefix_tokens, np.int32)], axis=1)
    cfg = decoding.DecodingConfig(max_length=LENGTH, num_beams=beams, min_length=min_length)
    constraint = decoding.contextual_routing_constraint(CONFIG.vocab_size, "cr")
    out = np.asarray(decoding.generate(model, params, batch, cfg, decoder_prefix=prefix, constraint=constraint).tokens)
    expected = reference_constrained_beam(logits_fn, prefix, LENGTH, beams, CR_PHRASES, min_length=min_length)
    np.testing.assert_array_equal(out, expected)
    for row in out:
        assert any(list(row[i : i + 2]) in CR_PHRASES for i in range(len(row) - 1)), row
    unconstrained = np.asarray(decoding.generate(model, params, batch, cfg, decoder_prefix=prefix).tokens)
    assert not all(any(list(r[i : i + 2]) in CR_PHRASES for i in range(len(r) - 1)) for r in unconstrained)


def test_constraint_phrases_are_checked(tiny):
    model, params, batch = tiny
    with pytest.raises(ValueError, match="prefix of another"):
        decoding.disjunctive_constraint([[5, 6], [5]], CONFIG.vocab_size)
    with pytest.raises(ValueError, match="needs beam search with num_beams >= 2"):
        decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH),
                          constraint=decoding.contextual_routing_constraint(CONFIG.vocab_size))


def temporal_batch():
    """A batch with 3-D (temporal) masks: frame 1 is history (-1), frame 2 future; targets see frame 2 late."""
    examples = []
    for ex in synthetic_examples(2, SHAPE, seed=5, scene_features_dim=8, object_features_dim=8):
        f, t = len(ex.scene_features), len(ex.target_token_ids)
        scene_ids = np.where(np.arange(f) == 0, -1, 1)
        object_ids = np.where(ex.object_frame_tokens == vocabulary.frame_token_id(1), -1, 1)
        target_ids = np.where(np.arange(t) < 3, -1, 1)
        examples.append(
            EncodedExample(**{**ex.__dict__, "scene_temporal_ids": scene_ids, "object_temporal_ids": object_ids,
                              "target_temporal_ids": target_ids})
        )
    return collate(examples, BatchShape(2, SHAPE.num_frames, SHAPE.num_objects, SHAPE.text_length, LENGTH))


def test_beam_search_with_3d_masks_reads_the_current_row(tiny):
    model, params, _ = tiny
    batch = temporal_batch()
    cross = batch["decoder_encoder_attention_mask"]
    assert (cross[:, 0] != cross[:, 5]).any()  # rows differ, so reading row 0 everywhere would show
    cfg = decoding.DecodingConfig(max_length=LENGTH, min_length=LENGTH, num_beams=3)
    out = np.asarray(decoding.generate(model, params, batch, cfg).tokens)
    expected, _ = reference_beam(full_logits_fn(model, params, batch, LENGTH), start_prefix(2), LENGTH, 3, min_length=LENGTH)
    np.testing.assert_array_equal(out, expected)


@pytest.mark.slow
def test_beam_length_penalty_min_length_forbidden_and_prefix(tiny, logits_fn):
    model, params, batch = tiny
    free = np.asarray(decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH)).tokens)
    forbidden = sorted(set(free[:, 1:].ravel().tolist()) - {EOS, PAD})[:3]
    prefix = np.array([[START, 0, 400]] * 3, np.int32)
    cfg = decoding.DecodingConfig(max_length=LENGTH, min_length=LENGTH - 2, num_beams=3, length_penalty=2.0)
    out = decoding.generate(model, params, batch, cfg, forbidden_token_ids=forbidden, decoder_prefix=prefix)
    tokens = np.asarray(out.tokens)
    assert not np.isin(tokens, forbidden).any()
    assert not (tokens[:, 1 : LENGTH - 2] == EOS).any()
    expected, scores = reference_beam(
        logits_fn, prefix, LENGTH, 3, length_penalty=2.0, min_length=LENGTH - 2, forbidden=forbidden
    )
    np.testing.assert_array_equal(tokens, expected)
    np.testing.assert_allclose(np.asarray(out.scores), scores, rtol=1e-4)


def test_beam_search_on_scanned_layers_equals_hf_reference(tiny):
    _, _, batch = tiny
    model = Emma(CONFIG, Runtime(scan_layers=True))  # caches stacked on a leading layer axis
    params = random_params(model, seed=2)
    out = decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH, num_beams=3))
    expected, _ = reference_beam(full_logits_fn(model, params, batch, LENGTH), start_prefix(3), LENGTH, 3)
    np.testing.assert_array_equal(np.asarray(out.tokens), expected)


def test_chunked_top_k_equals_lax_top_k():
    rng = np.random.default_rng(0)
    for trial in range(12):
        x = rng.standard_normal((3, int(rng.integers(50, 3000)))).astype(np.float32)
        if trial % 2:
            x = np.round(x, 1)  # many ties: the lower index must come first
        k = int(rng.integers(1, 11))
        values, indices = decoding._top_k(jnp.asarray(x), k, chunk=64)
        expected_values, expected_indices = jax.lax.top_k(jnp.asarray(x), k)
        np.testing.assert_array_equal(np.asarray(values), np.asarray(expected_values))
        np.testing.assert_array_equal(np.asarray(indices), np.asarray(expected_indices))


def test_prefix_longer_than_max_length_is_refused(tiny):
    model, params, batch = tiny
    prefix = np.full((3, 6), START, np.int32)
    with pytest.raises(ValueError, match="decoder prefix of 6 tokens leaves no room under max_length 6"):
        decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=6), decoder_prefix=prefix)
    with pytest.raises(ValueError, match="exceeds the model's 32 decoder positions"):
        decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=40))


@pytest.mark.parametrize(
    "other, parameter",
    [
        (CONFIG.replace(vocab_size=10252), "parameter final_logits_bias has shape (10252,), the config expects (10258,)"),
        (CONFIG.replace(d_model=24), "parameter word_embeddings/embedding has shape (10258, 24), the config expects (10258, 16)"),
    ],
)
def test_params_of_another_config_are_refused(other, parameter):
    params = jax.eval_shape(lambda: meta.unbox(init_variables(Emma(other), jax.random.key(0))["params"]))
    with pytest.raises(ValueError, match=r"checkpoint does not match the model config") as error:
        check_params(params, Emma(CONFIG))
    assert parameter in str(error.value)


def load_golden(golden_dir, case="emma_small_public"):
    sidecar = json.loads((golden_dir / f"{case}.json").read_text())
    config = EmmaConfig.from_dict(sidecar["config"], strict=False)
    with np.load(golden_dir / f"{case}.npz") as z:
        aliases = json.loads(str(z["__tied_aliases__"]))
        state = {e["key"]: None for e in sidecar["weights"]["state_dict_keys"]}
        stored = {e["key"]: e["stored_as"] for e in sidecar["weights"]["state_dict_keys"]}
        arrays = {name: z[name] for name in set(stored.values())}
        inputs = {k: z[k] for k in ENCODER_INPUT_FIELDS}
    for key, name in stored.items():
        state[key] = arrays[aliases.get(name, name)]
    state = {k: v.astype(np.float32) if v.dtype == np.float16 else v for k, v in state.items()}
    return config, from_torch_state_dict(state, config)["params"], inputs


@pytest.mark.parametrize(
    "case, num_beams",
    [
        ("emma_small_public", 1),
        pytest.param("emma_small_public", 2, marks=pytest.mark.slow),
        pytest.param("emma_small_multiframe_public", 3, marks=pytest.mark.slow),
    ],
)
def test_golden_weights_cached_equals_uncached(golden_dir, case, num_beams):
    config, params, batch = load_golden(golden_dir, case)
    model = Emma(config)
    check_params(params, model)
    max_length = 8
    cfg = decoding.DecodingConfig(max_length=max_length, min_length=max_length, num_beams=num_beams)
    out = np.asarray(decoding.generate(model, params, batch, cfg).tokens)
    logits_fn = full_logits_fn(model, params, batch, max_length)
    prefix = start_prefix(out.shape[0])
    if num_beams == 1:
        expected = reference_greedy(logits_fn, prefix, max_length, min_length=max_length)
    else:
        expected, _ = reference_beam(logits_fn, prefix, max_length, num_beams, min_length=max_length)
    np.testing.assert_array_equal(out, expected)


def test_bfloat16_greedy_equals_uncached_bfloat16(tiny):
    """bf16 compute: weights cast once per call give the tokens of the uncached bf16 model."""
    _, params, batch = tiny
    model = Emma(CONFIG, Runtime(jnp.bfloat16))
    out = decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH))
    reference = reference_greedy(full_logits_fn(model, params, batch, LENGTH), start_prefix(3), LENGTH)
    np.testing.assert_array_equal(np.asarray(out.tokens), reference)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_prepared_pair_decodes_as_the_uncached_model(tiny, dtype):
    """`prepare`: out_in kernels and matrices in the compute dtype; greedy equals the uncached model."""
    model, params, batch = tiny
    prepared_model, prepared = decoding.prepare(Emma(CONFIG, Runtime(dtype)), params)
    assert prepared_model.runtime.kernel_layout == "out_in"
    layer = prepared["decoder"]["layers_0"]
    assert layer["self_attn"]["q_proj"]["kernel"].dtype == jnp.dtype(dtype)
    assert layer["self_attn"]["q_proj"]["kernel"].shape == (2, 8, 16)  # (heads, head_dim, d_model)
    assert layer["final_layer_norm"]["scale"].dtype == jnp.float32  # vectors stay as stored
    check_params(prepared, prepared_model)
    out = decoding.generate(prepared_model, prepared, batch, decoding.DecodingConfig(max_length=LENGTH))
    reference = reference_greedy(full_logits_fn(prepared_model, prepared, batch, LENGTH), start_prefix(3), LENGTH)
    np.testing.assert_array_equal(np.asarray(out.tokens), reference)
    if dtype == jnp.float32:  # the same tokens as the parameters as stored
        plain = decoding.generate(model, params, batch, decoding.DecodingConfig(max_length=LENGTH))
        np.testing.assert_array_equal(np.asarray(out.tokens), np.asarray(plain.tokens))


def test_golden_weights_prepared_decode_the_golden_tokens(golden_dir):
    """On the original's weights, the prepared pair gives the tokens of the stored one (greedy and beam)."""
    config, params, batch = load_golden(golden_dir, "emma_small_public")
    model = Emma(config)
    prepared_model, prepared = decoding.prepare(model, params)
    for beams in (1, 2):
        cfg = decoding.DecodingConfig(max_length=8, min_length=8, num_beams=beams)
        want = decoding.generate(model, params, batch, cfg)
        got = decoding.generate(prepared_model, prepared, batch, cfg)
        np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))
        np.testing.assert_allclose(np.asarray(got.scores), np.asarray(want.scores), rtol=1e-5)


def decode_with_kernels(model, params, batch, cfg, *, native_kernel: bool, traced_with, target: str | None = None):
    """`generate` traced afresh with the native kernels on or off; checks that it lowered to
    `target` (default: the bf16 kernel's) exactly when they are on."""
    from emma_jax import native

    with traced_with(native_kernel=native_kernel):
        lowered = jax.jit(lambda p, b: decoding.generate(model, p, b, cfg).tokens).lower(params, batch).as_text()
        assert (f"custom_call @{target or native.TARGET}" in lowered) == native_kernel
        return jax.block_until_ready(decoding.generate(model, params, batch, cfg))


@pytest.mark.parametrize("num_beams, batch_size", [(1, 3), (5, 1)])
@pytest.mark.usefixtures("native_kernel")
def test_native_kernel_decodes_the_tokens_of_xla_in_bfloat16(tiny, num_beams, batch_size, traced_with):
    """bf16 prepared decoding, the loop's projections in the native kernel (3 rows; 5 beams) or in
    XLA's dots: the same tokens, and scores to bf16 rounding."""
    model, params, batch = tiny
    batch = {k: v[:batch_size] for k, v in batch.items()}
    prepared_model, prepared = decoding.prepare(Emma(CONFIG, Runtime(jnp.bfloat16)), params)
    cfg = decoding.DecodingConfig(max_length=LENGTH, min_length=LENGTH, num_beams=num_beams)
    got = decode_with_kernels(prepared_model, prepared, batch, cfg, native_kernel=True, traced_with=traced_with)
    want = decode_with_kernels(prepared_model, prepared, batch, cfg, native_kernel=False, traced_with=traced_with)
    np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))
    np.testing.assert_allclose(np.asarray(got.scores), np.asarray(want.scores), rtol=2e-2)


@pytest.mark.usefixtures("native_kernel")
def test_golden_weights_native_kernel_decodes_as_xla_in_bfloat16(golden_dir, traced_with):
    """On the original's weights in bf16, greedy and 2-beam tokens are the same with the native
    kernel as with XLA's dots."""
    config, params, batch = load_golden(golden_dir, "emma_small_public")
    prepared_model, prepared = decoding.prepare(Emma(config, Runtime(jnp.bfloat16)), params)
    for beams in (1, 2):
        cfg = decoding.DecodingConfig(max_length=8, min_length=8, num_beams=beams)
        got = decode_with_kernels(prepared_model, prepared, batch, cfg, native_kernel=True, traced_with=traced_with)
        want = decode_with_kernels(prepared_model, prepared, batch, cfg, native_kernel=False, traced_with=traced_with)
        np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))


def test_int8_weights_round_each_step_matrix_per_row(tiny):
    """`prepare(weight_format="int8")`: the decoder's per-step kernels and the word embeddings
    become int8 with a float32 scale per output row (w ≈ q · scale to half a step, 127 the
    largest |q|); the encoder's and the cross-attention key/value kernels stay float."""
    _, params, _ = tiny
    model, prepared = decoding.prepare(Emma(CONFIG, Runtime(jnp.bfloat16)), params, weight_format="int8")
    assert model.runtime.weight_format == "int8"
    check_params(prepared, model)
    float_model, floats = decoding.prepare(Emma(CONFIG), params)
    layer, float_layer = prepared["decoder"]["layers_0"], floats["decoder"]["layers_0"]
    for matrix, original in [
        (layer["self_attn"]["q_proj"], float_layer["self_attn"]["q_proj"]),
        (layer["encoder_attn"]["out_proj"], float_layer["encoder_attn"]["out_proj"]),
        (layer["fc2"], float_layer["fc2"]),
        ({"kernel": prepared["word_embeddings"]["embedding"], "kernel_scale": prepared["word_embeddings_scale"]},
         {"kernel": floats["word_embeddings"]["embedding"]}),
    ]:  # fmt: skip
        q, scale = np.asarray(matrix["kernel"]), np.asarray(matrix["kernel_scale"])
        w = np.asarray(original["kernel"], np.float32)
        assert q.dtype == np.int8 and scale.dtype == np.float32 and scale.shape == q.shape[: scale.ndim]
        per_row = scale.reshape(scale.shape + (1,) * (q.ndim - scale.ndim))
        assert np.all(np.abs(q * per_row - w) <= per_row / 2 * (1 + 1e-6))
        largest = np.abs(q).reshape(scale.size, -1).max(axis=1)
        zero_rows = np.abs(w).reshape(scale.size, -1).max(axis=1) == 0  # the pad embedding row: q 0, scale 1
        assert np.all(largest[~zero_rows] == 127) and np.all(largest[zero_rows] == 0)
        assert np.all(scale.reshape(-1)[zero_rows] == 1)
    assert prepared["encoder"]["layers_0"]["fc1"]["kernel"].dtype == jnp.bfloat16
    assert prepared["decoder"]["layers_0"]["encoder_attn"]["k_proj"]["kernel"].dtype == jnp.bfloat16
    assert "kernel_scale" not in prepared["decoder"]["layers_0"]["encoder_attn"]["v_proj"]


def test_int8_weights_without_the_kernel_warn_that_they_are_slower(tiny, traced_with, caplog):
    _, params, _ = tiny
    with traced_with(native_kernel=False), caplog.at_level("WARNING", logger="emma_jax.evaluation.decoding"):
        decoding.prepare(Emma(CONFIG), params, weight_format="int8")
    assert "slower than float weights" in caplog.text


def test_int8_weights_need_the_out_in_layout_and_a_known_format(tiny):
    _, params, _ = tiny
    with pytest.raises(ValueError, match='needs kernel_layout "out_in"'):
        Runtime(weight_format="int8")
    with pytest.raises(ValueError, match="weight_format must be one of"):
        Runtime(weight_format="int4")
    with pytest.raises(ValueError, match=r"weight_format must be one of \('float', 'int8'\), got 'int4'"):
        decoding.prepare(Emma(CONFIG), params, weight_format="int4")


@pytest.mark.parametrize("case", ["emma_small_public", pytest.param("emma_small_multiframe_public", marks=pytest.mark.slow)])
def test_golden_weights_in_int8_decode_the_float_tokens(golden_dir, case):
    """On the original's weights, int8 weights keep the tokens of float weights: in float32 for 1,
    2 and 5 beams, in bfloat16 for 1 and 2 (in bfloat16 with 5 beams, the multi-frame batch's
    first row ends on another beam: docs/benchmarks.md)."""
    config, params, batch = load_golden(golden_dir, case)
    for dtype, beams in [(jnp.float32, (1, 2, 5)), (jnp.bfloat16, (1, 2))]:
        float_pair = decoding.prepare(Emma(config, Runtime(dtype)), params)
        int8_pair = decoding.prepare(Emma(config, Runtime(dtype)), params, weight_format="int8")
        for num_beams in beams:
            cfg = decoding.DecodingConfig(max_length=20, min_length=1, num_beams=num_beams)
            want, got = (decoding.generate(*pair, batch, cfg) for pair in (float_pair, int8_pair))
            np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))
            np.testing.assert_allclose(np.asarray(got.scores), np.asarray(want.scores), atol=1e-2)


@pytest.mark.usefixtures("native_int8_kernel")
def test_native_int8_kernel_decodes_the_tokens_of_xla(tiny, traced_with):
    """int8 prepared decoding in bf16, the loop's projections in the native int8 kernel or in XLA's
    dot of the int8 matrices: the same tokens (greedy, 3 rows; 5 beams, 1 row)."""
    from emma_jax import native

    model, params, batch = tiny
    prepared_model, prepared = decoding.prepare(Emma(CONFIG, Runtime(jnp.bfloat16)), params, weight_format="int8")
    for num_beams, batch_size in [(1, 3), (5, 1)]:
        rows = {k: v[:batch_size] for k, v in batch.items()}
        cfg = decoding.DecodingConfig(max_length=LENGTH, min_length=LENGTH, num_beams=num_beams)
        got = decode_with_kernels(prepared_model, prepared, rows, cfg, native_kernel=True, traced_with=traced_with, target=native.INT8_TARGET)
        want = decode_with_kernels(prepared_model, prepared, rows, cfg, native_kernel=False, traced_with=traced_with, target=native.INT8_TARGET)
        np.testing.assert_array_equal(np.asarray(got.tokens), np.asarray(want.tokens))


@pytest.mark.parametrize("num_beams", [1, 3])
def test_output_scores_are_each_tokens_log_prob_and_its_beam(tiny, logits_fn, num_beams):
    """With output_scores, every generated token's score is the log-prob the model gives it after
    the returned prefix (uncached forward), the scores sum to the sequence score (beam: before
    the length normalisation), and beam indices mark exactly the generated positions."""
    model, params, batch = tiny
    cfg = decoding.DecodingConfig(max_length=LENGTH, num_beams=num_beams, output_scores=True)
    out = decoding.generate(model, params, batch, cfg)
    tokens, token_scores, beams = (np.asarray(x) for x in (out.tokens, out.token_scores, out.beam_indices))
    plain = decoding.generate(model, params, batch, dataclasses.replace(cfg, output_scores=False))
    np.testing.assert_array_equal(tokens, np.asarray(plain.tokens))
    assert plain.token_scores is None and plain.beam_indices is None
    logp = log_softmax(logits_fn(tokens))
    for b, row in enumerate(tokens):
        end = int(np.argmax(row[1:] == EOS)) + 1 if (row[1:] == EOS).any() else LENGTH - 1
        generated = np.arange(LENGTH)
        generated = (generated >= 1) & (generated <= end)
        want = np.array([logp[b, t - 1, row[t]] if generated[t] else 0.0 for t in range(LENGTH)])
        np.testing.assert_allclose(token_scores[b], want, atol=2e-5)
        assert np.all((beams[b] >= 0) == generated) and beams[b].max() < num_beams
        length = end if row[end] == EOS else end + 1  # HF's hypothesis length: the tokens before </s>
        total = want.sum() / (length if num_beams > 1 else 1)
        np.testing.assert_allclose(float(out.scores[b]), total, rtol=1e-5)
