"""Greedy and beam-search decoding written for XLA, with the semantics of HF 4.18 `generate`.

The encoder runs once; the decoder runs incrementally on a fixed-size key/value cache
(`Emma.decode(decode=True)`); the loop is a `lax.while_loop` inside one `jit`, so each
(batch shape, `DecodingConfig`) pair compiles once. A decoding produces `max_length` token
slots: the decoder prefix (by default the start token 2), then generated tokens, `</s>`,
and pads.

`generate` takes any (model, params) pair; `prepare(model, params)`, called once per checkpoint,
gives the pair it runs fastest on (kernels in torch's (out, in) layout, matrices in the compute
dtype) and the same tokens.

Per step the logits are processed as the original's logits processors do: `</s>` is forbidden
while the sequence is shorter than `min_length`, `forbidden_token_ids` are never chosen, and
an optional per-step allowed-token mask (row k constrains the k-th generated token) restricts
the first tokens, e.g. to the contextual-routing `<act>|<search>` × match-token pairs. Beam
search scores a finished hypothesis as `sum_logprob / length ** length_penalty`, the length
counting the start token and the prefix but not `</s>`, and stops a row as HF 4.18 does
(`early_stopping=False`). With a `DisjunctiveConstraint` (HF's `force_words_ids=[phrases]`, the
CR policy's) beam search is HF 4.18's constrained beam search, its quirks included.
`DecodingConfig.output_scores` also returns each generated token's log-prob and the beam it was
chosen on.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax.linen import meta

from emma_jax import native, vocabulary
from emma_jax.evaluation import programs
from emma_jax.model import Emma
from emma_jax.model.params import quantize_weights, with_kernel_layout
from emma_jax.model.runtime import WEIGHT_FORMATS
from emma_jax.model_inputs import ENCODER_INPUT_FIELDS

_NEG_INF = -jnp.inf
logger = logging.getLogger(__name__)
_INITIAL_BEAM_SCORE = -1e9  # beams 1.. start here so the first step expands beam 0 only (HF)
_SELF_CACHE_LEAVES = ("cached_key", "cached_value")
_BATCHED_CACHE_LEAVES = _SELF_CACHE_LEAVES + ("cross_key", "cross_value")


@dataclasses.dataclass(frozen=True)
class DecodingConfig:
    """Static decoding settings (part of the compilation key).

    `max_length` is the total decoder length, start token and prefix included, as HF's;
    `min_length` counts the same way.
    """

    max_length: int = 20
    min_length: int = 0
    num_beams: int = 1
    length_penalty: float = 1.0
    eos_token_id: int = vocabulary.EOS_ID
    pad_token_id: int = vocabulary.PAD_ID
    decoder_start_token_id: int = vocabulary.EOS_ID
    output_scores: bool = False  # also return each token's log-prob and the beam it was chosen on

    def __post_init__(self):
        if self.max_length < 2:
            raise ValueError(f"max_length must be at least 2 (start token + one new token), got {self.max_length}")
        if self.num_beams < 1:
            raise ValueError(f"num_beams must be at least 1, got {self.num_beams}")
        if not 0 <= self.min_length <= self.max_length:
            raise ValueError(f"min_length {self.min_length} must lie in 0..max_length ({self.max_length})")


class DecodeOutput(NamedTuple):
    """`token_scores` and `beam_indices` only with `DecodingConfig.output_scores` (HF's
    `output_scores` / `beam_indices`, per returned token rather than per vocabulary entry)."""

    tokens: jax.Array  # (B, max_length) int32: prefix, generated tokens, </s>, pads
    scores: jax.Array  # (B,) float32: greedy sum of log-probs; beam: the length-normalised score
    token_scores: jax.Array | None = None  # (B, max_length): each generated token's processed log-prob, 0 elsewhere
    beam_indices: jax.Array | None = None  # (B, max_length): the beam (0..K-1) it was chosen on, -1 elsewhere


# --- constraints ------------------------------------------------------------------------

def allowed_token_mask(vocab_size: int, allowed_per_step: Sequence[Sequence[int]]) -> np.ndarray:
    """(K, V) bool: row k allows exactly the ids of `allowed_per_step[k]` at generated step k."""
    mask = np.zeros((len(allowed_per_step), vocab_size), bool)
    for k, ids in enumerate(allowed_per_step):
        ids = list(ids)
        if not ids or min(ids) < 0 or max(ids) >= vocab_size:
            raise ValueError(f"step {k}: allowed ids {ids} must be non-empty and within 0..{vocab_size - 1}")
        mask[k, ids] = True
    return mask


def contextual_routing_first_tokens(variant: str = "cr", token_id: Callable[[str], int] | None = None) -> list[list[int]]:
    """`<s>`, then `<act>`/`<search>`, then a match token: the CR policy's forced opening.

    Ids are the variant's (`vocabulary`), or `token_id`'s (a tokenizer's `token_to_id`, for a
    tokenizer that places the added tokens elsewhere, such as a small sentencepiece model).
    """
    token_id = token_id or vocabulary.variant(variant).token_id
    return [
        [vocabulary.BOS_ID],
        [token_id("<act>"), token_id("<search>")],
        [token_id(t) for t in vocabulary.CR_TOKENS[2:]],
    ]


def process_logits(
    logits: jax.Array,
    length: jax.Array,
    *,
    config: DecodingConfig,
    prefix_length: int,
    forbidden: jax.Array,
    allowed: jax.Array,
) -> jax.Array:
    """Logits (N, V) of the token at position `length` with disallowed tokens set to -inf.

    `forbidden` (V,) bool; `allowed` (N, K, V) bool, row k applying to position prefix_length + k.
    """
    vocab = logits.shape[-1]
    banned = forbidden[None, :]
    banned = banned | ((length < config.min_length) & (jnp.arange(vocab) == config.eos_token_id))[None, :]
    steps = allowed.shape[1]
    if steps:
        k = length - prefix_length
        row = jnp.take(allowed, jnp.clip(k, 0, steps - 1), axis=1)
        banned = banned | ((k < steps) & ~row)
    return jnp.where(banned, _NEG_INF, logits)


# --- a disjunctive constraint (HF 4.18 `force_words_ids`) -------------------------------

class DisjunctiveConstraint(NamedTuple):
    """HF 4.18's `DisjunctiveConstraint` over token phrases, as a trie state machine on device.

    States are trie nodes (0 the root, each phrase's prefix a node) and `complete`. A token that
    continues the current node's prefix moves to the child, or to `complete` at a leaf; any other
    token goes back to the root (HF resets without re-reading that token); `complete` stays.
    `children` lists each node's continuing tokens in the trie's insertion order (HF's
    `advance()`), -1 padded; `depth` is HF's bank: tokens of the phrase matched so far.
    """

    transitions: jax.Array  # (S, V) int32: next state of each state (S = nodes + complete) and token
    children: jax.Array  # (S, C) int32
    depth: jax.Array  # (S,) int32: bank; the phrase length for `complete`
    complete: int


def disjunctive_constraint(phrases: Sequence[Sequence[int]], vocab_size: int) -> DisjunctiveConstraint:
    """The constraint that the output contains one of `phrases` (HF's `force_words_ids=[phrases]`)."""
    phrases = [list(map(int, p)) for p in phrases]
    if not phrases or any(not p for p in phrases):
        raise ValueError(f"a disjunctive constraint needs non-empty phrases, got {phrases}")
    if any(t < 0 or t >= vocab_size for p in phrases for t in p):
        raise ValueError(f"constraint phrases hold ids outside 0..{vocab_size - 1}: {phrases}")
    nodes: dict[tuple[int, ...], int] = {(): 0}
    for phrase in phrases:
        for k in range(1, len(phrase)):
            nodes.setdefault(tuple(phrase[:k]), len(nodes))
    leaves = {tuple(p) for p in phrases}
    if any(prefix in leaves for prefix in nodes):
        raise ValueError(f"one constraint phrase is a prefix of another: {phrases} (HF refuses these too)")
    complete = len(nodes)
    transitions = np.zeros((complete + 1, vocab_size), np.int32)  # any other token: back to the root
    transitions[complete] = complete
    children: dict[int, list[int]] = {i: [] for i in range(complete + 1)}
    for phrase in phrases:
        for k, token in enumerate(phrase):
            parent, child = nodes[tuple(phrase[:k])], nodes.get(tuple(phrase[: k + 1]), complete)
            if token not in children[parent]:
                children[parent].append(token)
            transitions[parent, token] = child
    width = max(len(c) for c in children.values())
    table = np.full((complete + 1, width), -1, np.int32)
    for state, tokens in children.items():
        table[state, : len(tokens)] = tokens
    depth = np.array([len(prefix) for prefix in nodes] + [max(map(len, phrases))], np.int32)
    return DisjunctiveConstraint(jnp.asarray(transitions), jnp.asarray(table), jnp.asarray(depth), complete)


@functools.lru_cache(maxsize=8)
def contextual_routing_constraint(vocab_size: int, variant: str = "cr", token_id: Callable[[str], int] | None = None):
    """The CR policy's `force_words_ids`: one of `<act>|<search>` followed by a match token (built
    once per vocabulary; the agent asks for it every turn)."""
    token_id = token_id or vocabulary.variant(variant).token_id
    phrases = [[token_id(kind), token_id(match)] for kind in ("<act>", "<search>") for match in vocabulary.CR_TOKENS[2:]]
    return disjunctive_constraint(phrases, vocab_size)


# --- the jitted loops -------------------------------------------------------------------

def _encode(model: Emma, params, inputs: Mapping[str, jax.Array]) -> jax.Array:
    states, _ = model.apply({"params": params}, **inputs, method=Emma.encode)
    return states


def _decode_step(model: Emma, params, cache, tokens, encoder_states, encoder_mask, cross_mask, max_length):
    """Feed `tokens` (N, t) at the cache index -> (logits of the last position (N, V), new cache)."""
    variables = {"params": params} if cache is None else {"params": params, "cache": cache}
    (logits, _), updated = model.apply(
        variables,
        tokens,
        encoder_states,
        encoder_mask,
        decoder_encoder_attention_mask=cross_mask,
        decode=True,
        max_decode_length=max_length,
        method=Emma.decode,
        mutable=["cache"],
    )
    return logits[:, -1, :], updated["cache"]


def _per_example(leaf: jax.Array, batch_axis: int, examples: int, fn: Callable[[jax.Array], jax.Array]) -> jax.Array:
    """`fn` on a cache leaf whose (example·head) axis `batch_axis` is viewed as (examples, heads)."""
    shape = leaf.shape
    split = fn(leaf.reshape(shape[:batch_axis] + (examples, -1) + shape[batch_axis + 1 :]))
    return split.reshape(shape[:batch_axis] + (-1,) + shape[batch_axis + 1 :])


def _reorder_self_cache(cache, rows: jax.Array, batch_axis: int):
    """Gather the self-attention K/V of beams `rows`; cross-attention K/V are equal across a row's beams."""

    def take(path, leaf):
        if getattr(path[-1], "key", None) in _SELF_CACHE_LEAVES:
            return _per_example(leaf, batch_axis, rows.shape[0], lambda x: jnp.take(x, rows, axis=batch_axis))
        return leaf

    return jax.tree_util.tree_map_with_path(take, cache)


def _expand_cache(cache, examples: int, beams: int, batch_axis: int):
    """Every example's self- and cross-attention K/V repeated for its `beams` beams."""

    def repeat(path, leaf):
        if getattr(path[-1], "key", None) in _BATCHED_CACHE_LEAVES:
            return _per_example(leaf, batch_axis, examples, lambda x: jnp.repeat(x, beams, axis=batch_axis))
        return leaf

    return jax.tree_util.tree_map_with_path(repeat, cache)


class _GreedyState(NamedTuple):
    length: jax.Array  # scalar: the position of the next token
    tokens: jax.Array  # (B, L)
    finished: jax.Array  # (B,)
    scores: jax.Array  # (B,)
    logits: jax.Array  # (B, V): logits of the token at `length`
    cache: Any
    trace: jax.Array  # (B, L) each token's log-prob with output_scores, else (B, 0)


def _first_argmax(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(first index of the maximum, the maximum) over the last axis of (N, V).

    Two plain reductions: XLA:CPU runs `jnp.argmax`'s index-carrying reduction about twice as
    slowly (0.34 ms of a 4 ms emma-small step at batch 16). A row without a maximum (NaN) gives V - 1.
    """
    top = jnp.max(x, axis=-1)
    positions = jnp.arange(x.shape[-1], dtype=jnp.int32)
    return jnp.min(jnp.where(x == top[:, None], positions, x.shape[-1] - 1), axis=-1), top


def _greedy_choose(state: _GreedyState, process, cfg: DecodingConfig) -> _GreedyState:
    """Pick the argmax at `length`, write it, pad rows that had already finished.

    As HF's greedy search, the argmax is taken over the processed logits. The token's log-softmax
    is -log Σ exp(logits - max), without the full log-softmax array (within 1 ulp of
    `jax.nn.log_softmax` at the maximum).
    """
    logits = process(state.logits, state.length)
    best, top = _first_argmax(logits)
    token = jnp.where(state.finished, cfg.pad_token_id, best)
    gained = jnp.where(state.finished, 0.0, -jnp.log(jnp.sum(jnp.exp(logits - top[:, None]), axis=-1)))
    tokens = jax.lax.dynamic_update_slice(state.tokens, token[:, None], (0, state.length))
    trace = state.trace
    if cfg.output_scores:
        trace = jax.lax.dynamic_update_slice(trace, gained[:, None], (0, state.length))
    return state._replace(
        trace=trace,
        length=state.length + 1,
        tokens=tokens,
        finished=state.finished | (token == cfg.eos_token_id),
        scores=state.scores + gained,
    )


def _greedy(model, params, config, encoder_states, encoder_mask, cross_mask, prefix, process):
    batch, prefix_length = prefix.shape
    logits, cache = _decode_step(model, params, None, prefix, encoder_states, encoder_mask, cross_mask, config.max_length)
    tokens = jnp.full((batch, config.max_length), config.pad_token_id, jnp.int32).at[:, :prefix_length].set(prefix)
    trace = jnp.zeros((batch, config.max_length if config.output_scores else 0), jnp.float32)
    state = _GreedyState(
        jnp.asarray(prefix_length, jnp.int32), tokens, jnp.zeros(batch, bool), jnp.zeros(batch, jnp.float32), logits, cache, trace
    )
    state = _greedy_choose(state, process, config)

    def cond(s: _GreedyState):
        return (s.length < config.max_length) & ~jnp.all(s.finished)

    def body(s: _GreedyState):
        last = jax.lax.dynamic_slice_in_dim(s.tokens, s.length - 1, 1, axis=1)
        logits, cache = _decode_step(model, params, s.cache, last, encoder_states, encoder_mask, cross_mask, config.max_length)
        return _greedy_choose(s._replace(logits=logits, cache=cache), process, config)

    state = jax.lax.while_loop(cond, body, state)
    if not config.output_scores:
        return DecodeOutput(state.tokens, state.scores)
    generated = _generated_positions(state.tokens, prefix_length, config.eos_token_id)
    return DecodeOutput(state.tokens, state.scores, state.trace, jnp.where(generated, 0, -1))


def _generated_positions(tokens: jax.Array, prefix_length: int, eos_token_id: int) -> jax.Array:
    """(B, L) bool: the positions a decoding generated, its first `</s>` after the prefix included."""
    positions = jnp.arange(tokens.shape[-1])
    is_end = (tokens == eos_token_id) & (positions >= prefix_length)
    end = jnp.min(jnp.where(is_end, positions, tokens.shape[-1] - 1), axis=-1, keepdims=True)
    return (positions >= prefix_length) & (positions <= end)


_CANDIDATE_CHUNK = 16


def _top_k(x: jax.Array, k: int, chunk: int = 128) -> tuple[jax.Array, jax.Array]:
    """`lax.top_k` over the last axis of (N, M), best first, ties to the lower index.

    XLA:CPU lowers `top_k` inside a loop to a full sort of each row (beams × V entries), which
    costs more than the decoder step. The k best entries lie in the k chunks with the largest
    maxima, so one max pass, a top_k over the chunk maxima and a top_k over those k chunks do.
    In the beam loop a top_k over the k chunks' entries still runs as a sort, so they are
    narrowed the same way, in chunks of 16: 128-entry chunks made emma-small's beam-5 decoding
    12% faster than 256.
    """
    rows, width = x.shape
    chunks = -(-width // chunk)
    if chunks <= k:
        return jax.lax.top_k(x, k)
    padded = jnp.pad(x, ((0, 0), (0, chunks * chunk - width)), constant_values=_NEG_INF).reshape(rows, chunks, chunk)
    _, best_chunks = jax.lax.top_k(padded.max(axis=-1), k)
    best_chunks = jnp.sort(best_chunks, axis=-1)  # ascending, so equal values keep index order
    candidates = jnp.take_along_axis(padded, best_chunks[:, :, None], axis=1).reshape(rows, k * chunk)
    values, position = _top_k(candidates, k, chunk=_CANDIDATE_CHUNK)
    index = jnp.take_along_axis(best_chunks, position // chunk, axis=1) * chunk + position % chunk
    return values, index.astype(jnp.int32)


class _BeamState(NamedTuple):
    length: jax.Array  # scalar: the position of the next token
    tokens: jax.Array  # (B, K, L) running beams
    beam_scores: jax.Array  # (B, K) running sums of log-probs
    hyp_tokens: jax.Array  # (B, K, L) finished hypotheses (</s> written), pads after
    hyp_scores: jax.Array  # (B, K) their normalised scores, -inf in empty slots
    hyp_count: jax.Array  # (B,) hypotheses kept, at most K
    done: jax.Array  # (B,)
    logits: jax.Array  # (B*K, V): logits of the token at `length`
    cache: Any
    constraint_state: jax.Array  # (B, K) each running beam's `DisjunctiveConstraint` state (0 unconstrained)
    trace: tuple[jax.Array, jax.Array]  # (B, K, L) each token's log-prob and source beam (L = 0 without output_scores)
    hyp_trace: tuple[jax.Array, jax.Array]  # the same for the hypotheses


def _take_beams(x: jax.Array, index: jax.Array) -> jax.Array:
    """Rows `index` (B, C) of x (B, K, ...) along its beam axis."""
    return jnp.take_along_axis(x, index.reshape(index.shape + (1,) * (x.ndim - 2)), axis=1)


def _write_step(trace, logprob: jax.Array, source: jax.Array, length: jax.Array):
    """A beam trace with (log-prob, source beam) (B, C) written at position `length` (no-op when empty)."""
    scores, beams = trace
    if scores.shape[-1] == 0:
        return trace
    write = lambda x, v: jax.lax.dynamic_update_slice(x, v[:, :, None].astype(x.dtype), (0, 0, length))  # noqa: E731
    return write(scores, logprob), write(beams, source)


def _keep_best_hypotheses(state: _BeamState, candidates, scores, added):
    """Merge candidate hypotheses ((tokens (B, C, L), trace), scores (B, C)) into the K best
    (HF BeamHypotheses.add): returns ((tokens, trace), scores, count)."""
    beams = state.hyp_scores.shape[1]
    all_scores = jnp.concatenate([state.hyp_scores, jnp.where(added, scores, _NEG_INF)], axis=1)
    best_scores, best = jax.lax.top_k(all_scores, beams)
    kept = jax.tree.map(lambda old, new: _take_beams(jnp.concatenate([old, new], axis=1), best),
                        (state.hyp_tokens, state.hyp_trace), candidates)  # fmt: skip
    count = jnp.minimum(state.hyp_count + added.sum(axis=1), beams)
    return kept, best_scores, count


def _beam_choose(state: _BeamState, process, config: DecodingConfig, constraint: DisjunctiveConstraint | None):
    """One HF 4.18 beam step at `length` (its `ConstrainedBeamSearchScorer` step with a
    `constraint`): returns the new state and the chosen source beams (B, K)."""
    batch, beams, max_length = state.tokens.shape
    length = state.length
    logprobs = process(jax.nn.log_softmax(state.logits), length).reshape(batch, beams, -1)
    vocab = logprobs.shape[-1]
    scores = (logprobs + state.beam_scores[:, :, None]).reshape(batch, beams * vocab)
    top_scores, top = _top_k(scores, 2 * beams)
    source, token = top // vocab, (top % vocab).astype(jnp.int32)
    is_eos = token == config.eos_token_id
    rank = jnp.arange(2 * beams)

    # Finished hypotheses: an </s> among the top K candidates ends its beam (if it meets the constraint).
    normaliser = length.astype(jnp.float32) ** config.length_penalty
    added = is_eos & (rank < beams)[None] & ~state.done[:, None]
    if constraint is not None:
        added &= jnp.take_along_axis(state.constraint_state, source, axis=1) == constraint.complete
    finished = jnp.take_along_axis(state.tokens, source[:, :, None], axis=1)
    finished = jnp.where(jnp.arange(max_length) == length, config.eos_token_id, finished)
    flat_logprobs = logprobs.reshape(batch, beams * vocab)
    finished_trace = _write_step(jax.tree.map(lambda x: _take_beams(x, source), state.trace),
                                 jnp.take_along_axis(flat_logprobs, top, axis=1), source, length)  # fmt: skip
    (hyp_tokens, hyp_trace), hyp_scores, hyp_count = _keep_best_hypotheses(
        state, (finished, finished_trace), top_scores / normaliser, added
    )

    # Running beams: the first K candidates that are not </s>, in rank order.
    choice = jnp.argsort(jnp.where(is_eos, rank + 2 * beams, rank), axis=1)[:, :beams]
    next_scores = jnp.take_along_axis(top_scores, choice, axis=1)
    next_source = jnp.take_along_axis(source, choice, axis=1)
    next_token = jnp.take_along_axis(token, choice, axis=1)
    constraint_state = state.constraint_state
    if constraint is not None:
        next_scores, next_source, next_token = _constrained_candidates(state, constraint, logprobs, next_scores, next_source, next_token)
        previous = jnp.take_along_axis(state.constraint_state, next_source, axis=1)
        constraint_state = constraint.transitions[previous, next_token]

    done = state.done[:, None]
    next_scores = jnp.where(done, 0.0, next_scores)
    next_source = jnp.where(done, 0, next_source)
    next_token = jnp.where(done, config.pad_token_id, next_token)
    tokens = jnp.take_along_axis(state.tokens, next_source[:, :, None], axis=1)
    tokens = jax.lax.dynamic_update_slice(tokens, next_token[:, :, None], (0, 0, length))
    chosen_logprob = jnp.take_along_axis(flat_logprobs, next_source * vocab + next_token, axis=1)
    trace = _write_step(jax.tree.map(lambda x: _take_beams(x, next_source), state.trace), chosen_logprob, next_source, length)

    # A row is done when its K hypotheses all beat the best score still reachable now.
    best_now = top_scores[:, 0] / normaliser
    worst_kept = hyp_scores[:, -1]
    new_state = state._replace(
        length=length + 1,
        tokens=tokens,
        beam_scores=next_scores,
        hyp_tokens=hyp_tokens,
        hyp_scores=hyp_scores,
        hyp_count=hyp_count,
        done=state.done | ((hyp_count >= beams) & (worst_kept >= best_now)),
        constraint_state=constraint_state,
        trace=trace,
        hyp_trace=hyp_trace,
    )
    return new_state, next_source


def _constrained_candidates(state: _BeamState, constraint: DisjunctiveConstraint, logprobs, scores, source, token):
    """HF 4.18 `step_sentence_constraint`: the K beams from the top-K candidates (B, K) and the
    tokens that advance each beam's constraint, banked by constraint progress and taken round-robin
    from the banks.

    As in 4.18, an advancing candidate is scored by its token's log-prob alone (`scores_for_all_vocab`
    holds no beam score there); a candidate whose sequence is already among the others is dropped.
    """
    batch, beams, _ = state.tokens.shape
    states = state.constraint_state
    topk_states = constraint.transitions[jnp.take_along_axis(states, source, axis=1), token]

    advance = constraint.children[states]  # (B, K, C) tokens that advance each beam's constraint
    width = advance.shape[-1]
    same = jnp.all(state.tokens[:, :, None, :] == state.tokens[:, None, :, :], axis=-1)  # (B, K, K)
    earlier_twin = jnp.any(same & (jnp.arange(beams)[None, :] < jnp.arange(beams)[:, None]), axis=-1)
    twin_of_source = jnp.take_along_axis(same, jnp.broadcast_to(source[:, None, :], same.shape), axis=2)
    among_topk = jnp.any(twin_of_source[:, :, None, :] & (advance[..., None] == token[:, None, None, :]), axis=-1)
    valid = (advance >= 0) & (states != constraint.complete)[..., None] & ~earlier_twin[..., None] & ~among_topk
    safe = jnp.maximum(advance, 0)
    advance_scores = jnp.take_along_axis(logprobs, safe, axis=2)
    advance_states = constraint.transitions[states[..., None], safe]

    flat = lambda x: x.reshape(batch, beams * width)  # noqa: E731
    all_scores = jnp.concatenate([scores, flat(advance_scores)], axis=1)
    all_tokens = jnp.concatenate([token, flat(safe)], axis=1)
    all_source = jnp.concatenate([source, flat(jnp.broadcast_to(jnp.arange(beams)[None, :, None], advance.shape))], axis=1)
    all_valid = jnp.concatenate([jnp.ones_like(token, bool), flat(valid)], axis=1)
    banks = constraint.depth[jnp.concatenate([topk_states, flat(advance_states)], axis=1)]

    # Sorted by bank * 100 + score, best first; then the i-th best of each bank run before any (i+1)-th.
    zipped = jnp.where(all_valid, banks * 100.0 + all_scores, 0.0)
    positions = jnp.arange(all_scores.shape[1])
    order = jnp.lexsort((jnp.broadcast_to(positions, zipped.shape), -zipped, ~all_valid), axis=-1)
    sorted_banks = jnp.take_along_axis(banks, order, axis=1)
    starts = jnp.concatenate([jnp.ones((batch, 1), bool), sorted_banks[:, 1:] != sorted_banks[:, :-1]], axis=1)
    run_start = jax.lax.cummax(jnp.where(starts, positions, 0), axis=1)
    increments = jnp.where(jnp.take_along_axis(all_valid, order, axis=1), positions - run_start, positions.size)
    picked = jnp.take_along_axis(order, jnp.argsort(increments, axis=1, stable=True)[:, :beams], axis=1)

    keep = ~jnp.any(valid, axis=(1, 2))[:, None]  # no advancing candidate: HF leaves the top-K as they are
    pick = lambda full, original: jnp.where(keep, original, jnp.take_along_axis(full, picked, axis=1))  # noqa: E731
    return pick(all_scores, scores), pick(all_source, source), pick(all_tokens, token)


def _beam(model, params, config, encoder_states, encoder_mask, cross_mask, prefix, process, batch_axis, constraint):
    beams = config.num_beams
    batch, prefix_length = prefix.shape
    expand = lambda x: None if x is None else jnp.repeat(x, beams, axis=0)
    # The prefix step is the same for every beam of a row: run it once per row, then copy.
    logits, cache = _decode_step(model, params, None, prefix, encoder_states, encoder_mask, cross_mask, config.max_length)
    logits, cache = expand(logits), _expand_cache(cache, batch, beams, batch_axis)
    encoder_states, encoder_mask, cross_mask = expand(encoder_states), expand(encoder_mask), expand(cross_mask)
    tokens = jnp.full((batch, beams, config.max_length), config.pad_token_id, jnp.int32)
    tokens = tokens.at[:, :, :prefix_length].set(prefix[:, None, :])
    constraint_state = jnp.zeros((batch, beams), jnp.int32)
    if constraint is not None:  # the prefix's tokens count, as HF resets the state on the whole sequence
        for k in range(prefix_length):
            constraint_state = constraint.transitions[constraint_state, jnp.broadcast_to(prefix[:, k : k + 1], (batch, beams))]
    state = _BeamState(
        length=jnp.asarray(prefix_length, jnp.int32),
        tokens=tokens,
        beam_scores=jnp.full((batch, beams), _INITIAL_BEAM_SCORE, jnp.float32).at[:, 0].set(0.0),
        hyp_tokens=jnp.full_like(tokens, config.pad_token_id),
        hyp_scores=jnp.full((batch, beams), _NEG_INF, jnp.float32),
        hyp_count=jnp.zeros(batch, jnp.int32),
        done=jnp.zeros(batch, bool),
        logits=logits,
        cache=cache,
        constraint_state=constraint_state,
        trace=_empty_trace(batch, beams, config.max_length if config.output_scores else 0),
        hyp_trace=_empty_trace(batch, beams, config.max_length if config.output_scores else 0),
    )
    row_offsets = (jnp.arange(batch) * beams)[:, None]

    def advance(s: _BeamState) -> _BeamState:
        s, source = _beam_choose(s, process, config, constraint)
        return s._replace(cache=_reorder_self_cache(s.cache, (row_offsets + source).reshape(-1), batch_axis))

    def cond(s: _BeamState):
        return (s.length < config.max_length) & ~jnp.all(s.done)

    def body(s: _BeamState):
        last = jax.lax.dynamic_slice_in_dim(s.tokens, s.length - 1, 1, axis=2).reshape(batch * beams, 1)
        logits, cache = _decode_step(model, params, s.cache, last, encoder_states, encoder_mask, cross_mask, config.max_length)
        return advance(s._replace(logits=logits, cache=cache))

    state = jax.lax.while_loop(cond, body, advance(state))

    # Rows still open at max_length add their running beams (with a constraint: those that meet
    # it, or all if none does), then the best hypothesis wins.
    final_scores = state.beam_scores / state.length.astype(jnp.float32) ** config.length_penalty
    open_beams = jnp.broadcast_to(~state.done[:, None], final_scores.shape)
    if constraint is not None:
        met = state.constraint_state == constraint.complete
        open_beams &= met | ~jnp.any(met, axis=1, keepdims=True)
    (hyp_tokens, (logprobs, sources)), hyp_scores, _ = _keep_best_hypotheses(
        state, (state.tokens, state.trace), final_scores, open_beams
    )
    if not config.output_scores:
        return DecodeOutput(hyp_tokens[:, 0], hyp_scores[:, 0])
    return DecodeOutput(hyp_tokens[:, 0], hyp_scores[:, 0], logprobs[:, 0], sources[:, 0])


def _empty_trace(batch: int, beams: int, length: int) -> tuple[jax.Array, jax.Array]:
    return jnp.zeros((batch, beams, length), jnp.float32), jnp.full((batch, beams, length), -1, jnp.int32)


def _matrices_in_compute_dtype(params: Any, dtype: Any) -> Any:
    """Float parameters of two or more axes cast to `dtype` once, not in every decoding step.

    The model casts each of them to its compute dtype before use, so values are unchanged;
    vectors (layer-norm scales, most biases), int8 matrices and their float32 row scales stay
    as stored.
    """
    def cast(path, x):
        is_scale = str(getattr(path[-1], "key", "")).endswith("_scale")
        floating = jnp.issubdtype(x.dtype, jnp.floating)
        return x.astype(dtype) if x.ndim >= 2 and floating and x.dtype != dtype and not is_scale else x

    return jax.tree_util.tree_map_with_path(cast, params)


def prepare(model: Emma, params: Mapping[str, Any], *, weight_format: str = "float") -> tuple[Emma, Any]:
    """The (model, params) pair `generate` runs fastest with; call it once per checkpoint.

    Kernels move to the "out_in" layout (torch's (out, in)) and the weight matrices to the
    compute dtype. XLA:CPU multiplies activations by a transposed kernel faster, most of all in
    bfloat16 (docs/benchmarks.md), and the once-per-call cast of `generate` is then a no-op.
    The pair computes what (model, params) computes, up to the order of float32 summation.
    `weight_format="int8"` then rounds the matrices each decoding step reads to int8 with a
    scale per row (`params.quantize_weights`): half bfloat16's bytes per step, and not the same
    function: check its outputs on your checkpoint (`launch/eval.py --weight_format=int8`;
    docs/benchmarks.md has the golden weights').
    """
    model, params = with_kernel_layout(model, meta.unbox(params), "out_in")
    if weight_format == "int8":
        if jax.default_backend() == "cpu" and not native.int8_matvec_available():
            logger.warning(
                "int8 weights without emma_jax.native's int8 kernel (no compiler or no AVX512-VNNI): "
                "XLA converts every matrix in every step, slower than float weights"
            )
        model, params = quantize_weights(model, params)
    elif weight_format != "float":
        raise ValueError(f"weight_format must be one of {WEIGHT_FORMATS}, got {weight_format!r}")
    return model, _matrices_in_compute_dtype(params, model.runtime.dtype)


def _generate_program(model, params, inputs, prefix, cross_mask, forbidden, allowed, constraint, *, config, prefix_length, search):
    params = _matrices_in_compute_dtype(params, model.runtime.dtype)
    encoder_states = _encode(model, params, inputs)
    encoder_mask = inputs["attention_mask"]
    if encoder_mask.ndim == 3:
        # The decoder then reads only the 3-D `cross_mask`; a (B, S) stand-in keeps beam expansion small.
        encoder_mask = jnp.ones(encoder_mask.shape[:2], encoder_mask.dtype)
    if search == "beam":
        allowed = jnp.repeat(allowed, config.num_beams, axis=0)
    process = functools.partial(process_logits, config=config, prefix_length=prefix_length, forbidden=forbidden, allowed=allowed)
    if search == "greedy":
        return _greedy(model, params, config, encoder_states, encoder_mask, cross_mask, prefix, process)
    batch_axis = 1 if model.runtime.scan_layers else 0
    return _beam(model, params, config, encoder_states, encoder_mask, cross_mask, prefix, process, batch_axis, constraint)


_generate = jax.jit(_generate_program, static_argnames=("model", "config", "prefix_length", "search"))
_PROGRAMS = programs.ProgramStore()  # traced programs kept beside the compilation cache
jax.export.register_namedtuple_serialization(DecodeOutput, serialized_name="emma_jax.DecodeOutput")
jax.export.register_namedtuple_serialization(DisjunctiveConstraint, serialized_name="emma_jax.DisjunctiveConstraint")


# --- the host-side entry point ----------------------------------------------------------

def _host_or_device_array(value) -> np.ndarray | jax.Array:
    return value if isinstance(value, (np.ndarray, jax.Array)) else np.asarray(value)


def _cross_mask_rows(mask: np.ndarray, max_length: int) -> np.ndarray:
    """A 3-D (B, T, S) decoder-encoder mask with exactly `max_length` rows.

    Rows past T repeat the last row: a generated token beyond the known targets sees what the
    last one saw.
    """
    if mask.shape[1] >= max_length:
        return mask[:, :max_length]
    extra = np.repeat(mask[:, -1:], max_length - mask.shape[1], axis=1)
    return np.concatenate([mask, extra], axis=1)


def _decoder_prefix(prefix: np.ndarray | None, batch_size: int, config: DecodingConfig, vocab_size: int) -> np.ndarray:
    """The (B, P) prefix, refused when it leaves no room under `max_length` (which counts it)."""
    if prefix is None:
        return np.full((batch_size, 1), config.decoder_start_token_id, np.int32)
    prefix = np.asarray(prefix, np.int32)
    if prefix.ndim != 2 or prefix.shape[0] != batch_size or prefix.shape[1] == 0:
        raise ValueError(f"decoder_prefix must be (batch {batch_size}, P >= 1), got shape {prefix.shape}")
    if prefix.shape[1] >= config.max_length:
        raise ValueError(
            f"decoder prefix of {prefix.shape[1]} tokens leaves no room under max_length {config.max_length} "
            "(max_length counts the prefix); raise max_length or shorten the prefix"
        )
    if np.any((prefix < 0) | (prefix >= vocab_size)):
        raise ValueError(f"decoder_prefix holds ids outside 0..{vocab_size - 1}")
    return prefix


def _forbidden_mask(token_ids: Sequence[int], vocab_size: int) -> np.ndarray:
    ids = np.asarray(list(token_ids), np.int64)
    if np.any((ids < 0) | (ids >= vocab_size)):
        raise ValueError(f"forbidden_token_ids must lie within 0..{vocab_size - 1}, got {sorted(ids.tolist())}")
    mask = np.zeros(vocab_size, bool)
    mask[ids] = True
    return mask


def _allowed_mask(allowed: np.ndarray | None, batch_size: int, vocab_size: int) -> np.ndarray:
    """(B, K, V) bool from None, (K, V) or (B, K, V)."""
    allowed = np.zeros((0, vocab_size), bool) if allowed is None else np.asarray(allowed, bool)
    if allowed.ndim == 2:
        allowed = np.broadcast_to(allowed[None], (batch_size,) + allowed.shape)
    if allowed.ndim != 3 or allowed.shape[0] != batch_size or allowed.shape[2] != vocab_size:
        raise ValueError(f"allowed_tokens must be (K, {vocab_size}) or ({batch_size}, K, {vocab_size}), got {allowed.shape}")
    return allowed


def generate(
    model: Emma,
    params: Mapping[str, Any],
    batch: Mapping[str, Any],
    config: DecodingConfig,
    *,
    decoder_prefix: np.ndarray | None = None,
    forbidden_token_ids: Sequence[int] = (),
    allowed_tokens: np.ndarray | None = None,
    constraint: DisjunctiveConstraint | None = None,
    search: str | None = None,
) -> DecodeOutput:
    """Decode a batch (the batch contract's encoder fields; other keys are ignored).

    decoder_prefix: (B, P) ids every row continues from (the agent's previous actions, starting
        with the start token); default the start token alone. `config.max_length` counts it.
    forbidden_token_ids: ids never generated.
    allowed_tokens: (K, V) or (B, K, V) bool; row k lists the ids allowed as the k-th generated token.
    constraint: the output must contain one of its phrases (`disjunctive_constraint`; HF's
        `force_words_ids=[phrases]`, constrained beam search); needs num_beams >= 2, as HF.
    search: "greedy" or "beam"; by default greedy for one beam, as HF chooses.
    """
    search = search or ("greedy" if config.num_beams == 1 else "beam")
    if search not in ("greedy", "beam") or (search == "greedy" and config.num_beams != 1):
        raise ValueError(f"search must be 'beam', or 'greedy' with num_beams 1; got {search!r} with {config.num_beams} beams")
    if constraint is not None and (search != "beam" or config.num_beams < 2):
        raise ValueError(f"a constraint needs beam search with num_beams >= 2 (HF's constrained beam search); got {config.num_beams}")
    if constraint is not None and constraint.transitions.shape[1] != model.config.vocab_size:
        raise ValueError(f"the constraint covers {constraint.transitions.shape[1]} ids, the model {model.config.vocab_size}")
    positions = model.config.max_decoder_position_embeddings
    if config.max_length > positions:
        raise ValueError(f"max_length {config.max_length} exceeds the model's {positions} decoder positions")
    vocab_size = model.config.vocab_size
    # Host arrays go to the jitted call as they are: its C++ path transfers them faster than
    # one eager `jnp.asarray` dispatch per field.
    inputs = {name: _host_or_device_array(batch[name]) for name in ENCODER_INPUT_FIELDS}
    batch_size = inputs["language_token_ids"].shape[0]
    prefix = _decoder_prefix(decoder_prefix, batch_size, config, vocab_size)
    cross_mask = batch.get("decoder_encoder_attention_mask")
    if inputs["attention_mask"].ndim == 3 and cross_mask is None:
        raise ValueError("a 3-D attention_mask needs a decoder_encoder_attention_mask (B, T, S)")
    if cross_mask is not None:
        cross_mask = _cross_mask_rows(np.asarray(cross_mask), config.max_length)
    dynamic = (params, inputs, prefix, cross_mask, _forbidden_mask(forbidden_token_ids, vocab_size),
               _allowed_mask(allowed_tokens, batch_size, vocab_size), constraint)  # fmt: skip
    static = dict(config=config, prefix_length=int(prefix.shape[1]), search=search)
    directory = programs.store_directory()
    if directory is None:
        return _generate(model, *dynamic, **static)
    settings = repr((model.config, model.runtime, model.vocab_pad_multiple, static))
    program = jax.jit(functools.partial(_generate_program, model, **static))  # traced only when not kept yet
    return _PROGRAMS.call(directory, "generate", settings, program, dynamic)
