"""The agent step on a random tiny model: the original's API-path decoding (CR policy with its
constraint, beam search elsewhere, compared token for token with HF 4.18 transcribed in the tests),
prompts, and what it returns."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from flax.linen import meta
from test_convert_names import random_state_dict
from test_decoding import CR_PHRASES, full_logits_fn, reference_beam, reference_constrained_beam, start_prefix

from emma_jax import agent, vocabulary
from emma_jax.configs import EMMA_TINY, get_preset
from emma_jax.convert import from_torch_state_dict
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tokenizer import load_tokenizer
from emma_jax.evaluation.downstream import clean, routing_decision, split_actions
from emma_jax.model import Emma, init_variables


@pytest.fixture(scope="module")
def tokenizer(fixtures_dir):
    return load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "combined")


@pytest.fixture(scope="module")
def policy():
    model = Emma(get_preset("emma-tiny-combined"))
    params = meta.unbox(init_variables(model, jax.random.PRNGKey(0))["params"])
    policy = agent.Policy.prepared(model, params, "combined")
    assert policy.model.runtime.kernel_layout == "out_in"
    return policy


def frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [ds.synthetic_simbot_frame([0, 1, 2], rng) for _ in range(n)]


def test_defaults_are_the_original_api_paths():
    config = agent.AgentConfig()
    assert (config.num_beams, config.action_max_new_tokens, config.cr_num_beams) == (5, 80, 2)
    assert {v: agent.class_max_length(v) for v in ("action", "cr", "combined")} == {"action": 25, "cr": 8, "combined": 80}


@pytest.fixture(scope="module")
def cr_policy():
    """A CR policy whose weights came through the converter (an original state dict)."""
    config = EMMA_TINY.replace(d_model=16, encoder_ffn_dim=32, decoder_ffn_dim=32, init_std=0.5).with_vocabulary("cr")
    params = from_torch_state_dict(random_state_dict(config, seed=4), config)["params"]
    return Emma(config), params


def test_cr_policy_routes_with_its_constraint_as_hf_does(cr_policy, fixtures_dir):
    model, params = cr_policy
    tokenizer = load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "cr")
    policy = agent.Policy.prepared(model, params, "cr")
    config = agent.AgentConfig()
    scene = frames(2, seed=5)
    for instruction in ("pick up the red apple", "go to the fridge", "turn on the light"):
        route, output, match, _ = agent.route(policy, scene, instruction, "empty", tokenizer, config)
        text = ds.routing_source_text(instruction, "empty")
        batch = agent._batch([agent._example(scene, text, tokenizer, ds.ROUTING_TASK, config.max_text_tokens)],
                             config.max_text_tokens)  # fmt: skip
        expected = reference_constrained_beam(full_logits_fn(model, params, batch, 8), start_prefix(1), 8, 2, CR_PHRASES,
                                              min_length=1)  # fmt: skip
        assert output == clean(tokenizer.decode(expected[0].tolist()))
        pairs = [f"{kind}{cls}" for kind in ("<act>", "<search>") for cls in vocabulary.CR_TOKENS[2:]]
        assert any(pair in output.replace(" ", "") for pair in pairs), output  # where it is, is the model's choice
        assert (route, match) == (agent.route_of(output), routing_decision(output)[1])


def test_action_execution_is_beam_search_over_80_new_tokens(cr_policy, fixtures_dir):
    model, params = cr_policy
    model, params = Emma(model.config.with_vocabulary("action")), None
    config = model.config
    params = from_torch_state_dict(random_state_dict(config, seed=6), config)["params"]
    tokenizer = load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "action")
    policy = agent.Policy.prepared(model, params, "action")
    scene, previous = frames(2, seed=7), ["look around."]
    output, _ = agent.act(policy, scene, "pick up the apple", "empty", None, previous, tokenizer, agent.AgentConfig())
    text = ds.action_source_text("pick up the apple", "empty", None, instance_id="agent")
    batch = agent._batch([agent._example(scene, text, tokenizer, ds.ACTION_TASK, 64)], 64)
    prefix = agent.action_prompt_ids(previous, tokenizer, 64)
    max_length = min(prefix.shape[1] + 80, config.max_decoder_position_embeddings)
    expected, _ = reference_beam(full_logits_fn(model, params, batch, max_length), prefix, max_length, 5)
    actions = split_actions(tokenizer.decode(expected[0, prefix.shape[1] :].tolist()))
    assert output == (actions[0] if actions else "")


def test_action_prompt_is_the_shifted_previous_actions(tokenizer):
    assert agent.action_prompt_ids([], tokenizer, 64).tolist() == [[2]]
    ids = agent.action_prompt_ids(["look around.", "goto desk <frame_token_1>."], tokenizer, 64)
    expected = tokenizer.encode("look around. goto desk <frame_token_1>.")
    assert ids.tolist() == [[2] + expected[:-1]]


@pytest.mark.parametrize("route_to", [agent.ROUTE_ACT, agent.ROUTE_SEARCH, agent.ROUTE_CLARIFY])
def test_step_follows_the_route(policy, tokenizer, monkeypatch, route_to):
    outputs = {agent.ROUTE_ACT: "<act><one_match> apple", agent.ROUTE_SEARCH: "<search><one_match> apple",
               agent.ROUTE_CLARIFY: "<act><no_match> apple"}  # fmt: skip
    monkeypatch.setattr(agent, "route", lambda *a, **k: (route_to, outputs[route_to], "<one_match>", "apple"))
    result = agent.step(
        frames=frames(2), history_frames=frames(1, seed=1), instruction="pick up the apple",
        router=policy, actor=policy, tokenizer=tokenizer, previous_actions=["look around."],
    )  # fmt: skip
    assert result.route == route_to and result.object_name == "apple"
    if route_to == agent.ROUTE_CLARIFY:
        assert result.output is None and result.action is None
    else:
        assert isinstance(result.output, str)  # a random model: any text, parsed when well formed
    with pytest.raises(ValueError, match="at least one current frame"):
        agent.step(frames=[], instruction="x", router=policy, actor=policy, tokenizer=tokenizer)
