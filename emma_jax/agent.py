"""One pure step of the DTC agent, what an Alexa Arena client calls once per turn.

`step` routes an instruction with Contextual Routing, then runs Action Execution on every frame
seen so far (`<act><one_match>`) or Visual Grounding on each current frame (`<search>`), and
returns the decision and the decoded action parsed into (action, object, frame index, visual
token index). Decoding is the original agent's API path by default (`AgentConfig`).
Any other CR outcome (`<no_match>`, `<too_many_matches>`, `<missing_inventory>`) asks the
client to clarify. Inputs are built exactly as the training examples (emma_jax.data.tasks.downstream)
and as the original's API input builders: the decoder is prompted with the actions so far.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.convert.torch_formats import POLICY_HYPER_PARAMETERS
from emma_jax.data.batch import BatchShape, EncodedExample, collate
from emma_jax.data.instances import Frame
from emma_jax.data.sources.simbot import ClarificationQA
from emma_jax.data.tasks import downstream as ds
from emma_jax.evaluation import decoding
from emma_jax.evaluation.downstream import ParsedAction, clean, parse_action, routing_decision, split_actions

ROUTE_ACT, ROUTE_SEARCH, ROUTE_CLARIFY = "act", "search", "clarify"


@dataclasses.dataclass(frozen=True)
class Policy:
    """A model and its parameters; the modular agent has two, the unified one the same twice."""

    model: Any  # emma_jax.model.Emma
    params: Mapping[str, Any]
    variant: str  # vocabulary variant of the model: cr, action or combined

    @classmethod
    def prepared(cls, model: Any, params: Mapping[str, Any], variant: str, *, weight_format: str = "float") -> "Policy":
        """A policy holding `decoding.prepare(model, params, weight_format=…)`, the pair that
        decodes fastest ("int8": faster batch-1 greedy decoding, not the same function)."""
        return cls(*decoding.prepare(model, params, weight_format=weight_format), variant)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Decoding as the original agent's API path (reference §7); 1 beam decodes greedily.

    Action execution: beam search, HF's max_length = `action_max_new_tokens` + the prompt's
    length (the API's 80 + prompt). Grounding, and routing by a combined policy: beam search up
    to the policy class's `max_generated_text_length` (action 25, combined 80). Routing by a CR
    policy: its `predict_step`, constrained beam search with its `force_words_ids` (one of the
    eight `<act>|<search>` x match pairs), `cr_num_beams` beams (at least 2), max_length 8,
    min_length 1. Lengths are capped at the model's decoder positions.
    """

    max_text_tokens: int = ds.MAX_TEXT_TOKENS
    num_beams: int = 5
    action_max_new_tokens: int = 80
    cr_num_beams: int = 2


@dataclasses.dataclass(frozen=True)
class AgentStep:
    """The routed decision and, for act/search, the parsed action.

    `action.frame_index` is 1-based: for act, over `history_frames + frames`; for search, over
    the current `frames` (the grounded frame). `object_name` is the CR output's object.
    """

    route: str
    routing_output: str
    match: str
    object_name: str | None
    output: str | None = None
    action: ParsedAction | None = None


def _example(frames: Sequence[Frame], text: str, tokenizer, task: str, max_text_tokens: int) -> EncodedExample:
    visual = ds.visual_arrays(frames, instance_id="agent")
    return EncodedExample(
        **visual,
        language_token_ids=np.asarray(tokenizer.encode(text, max_length=max_text_tokens), np.int32),
        target_token_ids=np.asarray([vocabulary.BOS_ID, vocabulary.EOS_ID], np.int32),
        task=task,
    )


def _batch(examples: Sequence[EncodedExample], max_text_tokens: int) -> dict[str, np.ndarray]:
    shape = BatchShape(
        batch_size=len(examples),
        num_frames=max(len(e.scene_features) for e in examples),
        num_objects=max(len(e.object_features) for e in examples),
        text_length=max_text_tokens,
        target_length=2,
    )
    return collate(examples, shape)


def decoding_config(policy: Policy, max_length: int, num_beams: int, min_length: int = 0) -> decoding.DecodingConfig:
    """Beam search (greedy for 1 beam) up to `max_length`, capped at the model's decoder positions."""
    max_length = min(max_length, policy.model.config.max_decoder_position_embeddings)
    return decoding.DecodingConfig(max_length=max_length, min_length=min(min_length, max_length), num_beams=num_beams)


def class_max_length(variant: str) -> int:
    """The policy class's `max_generated_text_length` (its recipe's generation length)."""
    return POLICY_HYPER_PARAMETERS[variant]["max_generated_text_length"]


def _generate(policy: Policy, batch, config: decoding.DecodingConfig, *, prefix=None, constraint=None) -> np.ndarray:
    out = decoding.generate(policy.model, policy.params, batch, config, decoder_prefix=prefix, constraint=constraint)
    return np.asarray(out.tokens)


def action_prompt_ids(previous_actions: Sequence[str], tokenizer, max_text_tokens: int) -> np.ndarray:
    """The decoder prefix: `[2, <s>, previous actions…]` (the encoding shifted right, `</s>` dropped)."""
    if not previous_actions:
        return np.array([[vocabulary.EOS_ID]], np.int32)
    ids = tokenizer.encode(" ".join(previous_actions), max_length=max_text_tokens)
    return np.array([[vocabulary.EOS_ID] + ids[:-1]], np.int32)


def route(
    policy: Policy, frames: Sequence[Frame], instruction: str, inventory: str, tokenizer, config: AgentConfig
) -> tuple[str, str, str, str | None]:
    """CR on the current frames: (route, decoded output, match class, object name)."""
    text = ds.routing_source_text(instruction, inventory)
    batch = _batch([_example(frames, text, tokenizer, ds.ROUTING_TASK, config.max_text_tokens)], config.max_text_tokens)
    if policy.variant == "cr":  # SimBotCREmmaPolicy.predict_step
        beams = max(2, config.cr_num_beams)
        constraint = decoding.contextual_routing_constraint(policy.model.config.vocab_size, policy.variant)
        tokens = _generate(policy, batch, decoding_config(policy, class_max_length("cr"), beams, 1), constraint=constraint)
    else:  # inference_step: the API never sets use_force_word_ids
        tokens = _generate(policy, batch, decoding_config(policy, class_max_length(policy.variant), config.num_beams))
    output = clean(tokenizer.decode(tokens[0].tolist()))
    name = output.split(" ", 1)[1].strip() if " " in output else None
    return route_of(output), output, routing_decision(output)[1], name


def route_of(output: str) -> str:
    """The route a CR output asks for: search, act on one match, or clarify anything else."""
    kind, match = routing_decision(output)
    if kind == "<search>":
        return ROUTE_SEARCH
    if kind == "<act>" and match == ds.ONE_MATCH:
        return ROUTE_ACT
    return ROUTE_CLARIFY


def act(
    policy: Policy,
    frames: Sequence[Frame],
    instruction: str,
    inventory: str,
    clarification: ClarificationQA | None,
    previous_actions: Sequence[str],
    tokenizer,
    config: AgentConfig,
) -> tuple[str, ParsedAction | None]:
    """AE over every frame so far; returns the next action's text and its parse."""
    text = ds.action_source_text(instruction, inventory, clarification, instance_id="agent")
    batch = _batch([_example(frames, text, tokenizer, ds.ACTION_TASK, config.max_text_tokens)], config.max_text_tokens)
    prefix = action_prompt_ids(previous_actions, tokenizer, config.max_text_tokens)
    max_length = prefix.shape[1] + config.action_max_new_tokens
    tokens = _generate(policy, batch, decoding_config(policy, max_length, config.num_beams), prefix=prefix)
    actions = split_actions(tokenizer.decode(tokens[0, prefix.shape[1] :].tolist()))
    output = actions[0] if actions else ""
    return output, parse_action(output) if output else None


def ground(
    policy: Policy, frames: Sequence[Frame], instruction: str, inventory: str, tokenizer, config: AgentConfig
) -> tuple[str, ParsedAction | None]:
    """VG on each current frame alone; the first frame with a visual token wins."""
    text = ds.grounding_source_text(instruction, inventory)
    examples = [_example([f], text, tokenizer, ds.GROUNDING_TASK, config.max_text_tokens) for f in frames]
    max_length = class_max_length(policy.variant)
    tokens = _generate(policy, _batch(examples, config.max_text_tokens), decoding_config(policy, max_length, config.num_beams))
    outputs = [clean(tokenizer.decode(row.tolist())) for row in tokens]
    for index, output in enumerate(outputs, 1):
        parsed = parse_action(f"search {output}") if "<vis_token_" in output else None
        if parsed is not None:
            return output, dataclasses.replace(parsed, frame_index=index)
    return outputs[0], None


def step(
    *,
    frames: Sequence[Frame],
    instruction: str,
    router: Policy,
    actor: Policy,
    tokenizer,
    history_frames: Sequence[Frame] = (),
    clarification: ClarificationQA | None = None,
    previous_actions: Sequence[str] = (),
    inventory: str = ds.EMPTY_INVENTORY,
    config: AgentConfig = AgentConfig(),
) -> AgentStep:
    """Route the instruction, then act or ground; pure (no state kept between calls)."""
    if not frames:
        raise ValueError("agent step needs at least one current frame")
    decision, output, match, name = route(router, frames, instruction, inventory, tokenizer, config)
    if decision == ROUTE_ACT:
        text, action = act(
            actor, list(history_frames) + list(frames), instruction, inventory, clarification, previous_actions, tokenizer, config
        )
        return AgentStep(decision, output, match, name, text, action)
    if decision == ROUTE_SEARCH:
        text, action = ground(actor, frames, instruction, inventory, tokenizer, config)
        if action is not None:
            action = dataclasses.replace(action, object=name)
        return AgentStep(decision, output, match, name, text, action)
    return AgentStep(decision, output, match, name)


__all__ = [
    "AgentConfig",
    "AgentStep",
    "Policy",
    "ROUTE_ACT",
    "ROUTE_CLARIFY",
    "ROUTE_SEARCH",
    "act",
    "action_prompt_ids",
    "ground",
    "route",
    "route_of",
    "step",
]
