"""A tiny unified fine-tune on generated CR/AE/VG data: offline metrics well above chance (slow).

Generated instances follow the original's schema (emma_jax.data.tasks.downstream
`synthetic_simbot_example`); training uses the formatters with negatives and shuffled visual
tokens, the weighted sampler's weights, and the training engineer's step; evaluation decodes
with `decoding.generate` (CR constrained) and scores with `evaluation.downstream`. The numbers
are recorded in docs/downstream.md.
"""

from __future__ import annotations

import collections
import functools
import json

import jax
import numpy as np
import pytest

from emma_jax import agent
from emma_jax.data.batch import BatchShape, collate
from emma_jax.data.sources.simbot import parse_instance
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tokenizer import load_tokenizer
from emma_jax.evaluation import decoding
from emma_jax.evaluation import downstream as ev
from emma_jax.training import components
from emma_jax.training.optimizer import make_optimizer
from emma_jax.training.run_config import default_config, optimizer_config
from emma_jax.training.step import train_step

STEPS, BATCH, LEARNING_RATE, LABEL_SMOOTHING = 2500, 16, 1e-3, 0.0
MODEL = {"d_model": 128, "encoder_ffn_dim": 256, "decoder_ffn_dim": 256, "encoder_layers": 2,
         "decoder_layers": 2, "attention_window": (128, 128), "dropout": 0.0}  # fmt: skip


def formatted(seed: int, count: int, tokenizer, rng: np.random.Generator) -> list[ds.DownstreamExample]:
    """CR for every instruction, AE (one example per action) or VG; negatives from the split's frames."""
    names = ds.synthetic_names()
    rows = [ds.synthetic_simbot_example(i, seed=seed, qa_proba=0.0, max_regions=4) for i in range(count)]
    instances = [(parse_instance(row, f"gen{seed}:{i}"), frames) for i, (row, frames) in enumerate(rows)]
    pool = [frame for _, frames in instances for action_frames in frames for frame in action_frames]
    examples = []
    for instance, frames in instances:
        examples.append(ds.format_contextual_routing(instance, frames[0], tokenizer, names, rng=rng, negative_pool=pool))
        if instance.actions[0].type == "Search":
            examples.append(ds.format_visual_grounding(instance, frames[0], tokenizer, names, rng=rng, negative_pool=pool))
            continue
        for prefix in ds.action_prefixes(instance):
            examples.append(
                ds.format_action_execution(prefix, frames[: len(prefix.actions)], tokenizer, names, rng=rng, shuffle_objects=True)
            )
    return examples


def majority_baseline(predictions: list[ev.DownstreamPrediction]) -> dict[str, float]:
    """Per task, the score of always answering the most frequent target (AE: its last action)."""
    by_task = collections.defaultdict(list)
    for p in predictions:
        by_task[p.task].append(ev.split_actions(p.target)[-1] if p.task == ds.ACTION_TASK else ev.clean(p.target))
    return {task: collections.Counter(t).most_common(1)[0][1] / len(t) for task, t in by_task.items()}


@pytest.mark.slow
def test_tiny_finetune_beats_chance(fixtures_dir):
    tokenizer = load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "combined")
    train = formatted(0, 300, tokenizer, np.random.default_rng(0))
    valid = formatted(1, 60, tokenizer, np.random.default_rng(1))
    everything = [e.encoded for e in train + valid]
    sizes = [max(len(getattr(e, f)) for e in everything) for f in ("scene_features", "object_features", "language_token_ids", "target_token_ids")]
    shape = BatchShape(BATCH, *sizes)

    config = default_config()
    config.model.preset = "emma-tiny-combined"
    config.model.overrides = MODEL
    config.train.num_steps = STEPS
    config.optimizer.peak_learning_rate = LEARNING_RATE
    model, model_cfg = components.build_model(config)
    optimizer = make_optimizer(optimizer_config(config, model_cfg.vocab_size))
    state = jax.jit(components.init_state_fn(model, optimizer.tx))(jax.random.PRNGKey(0))
    step = jax.jit(
        functools.partial(train_step, model=model, optimizer=optimizer, label_smoothing=LABEL_SMOOTHING, grad_accum_steps=1),
        donate_argnums=(0,),
    )
    weights = ds.example_weights([e.group for e in train], temperature=1.3)
    rng = np.random.default_rng(0)
    losses = []
    for _ in range(STEPS):
        chunk = [train[i] for i in rng.choice(len(train), size=BATCH, p=weights / weights.sum())]
        batch = ds.mask_past_action_labels(collate([e.encoded for e in chunk], shape), [e.label_start for e in chunk])
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))

    eval_shape = BatchShape(8, *sizes)
    cfg = decoding.DecodingConfig(max_length=sizes[-1] + 1)
    allowed = decoding.allowed_token_mask(model_cfg.vocab_size, decoding.contextual_routing_first_tokens("combined"))
    predictions = ev.predict(
        valid,
        lambda chunk: collate([e.encoded for e in chunk], eval_shape),
        lambda batch, prefix, allow: decoding.generate(model, state.params, batch, cfg, decoder_prefix=prefix, allowed_tokens=allow).tokens,
        tokenizer.decode,
        routing_allowed=allowed,
        batch_size=8,
    )
    results = ev.evaluate(predictions)
    chance = majority_baseline(predictions)
    agreement = agent_agreement(agent.Policy(model, state.params, "combined"), tokenizer)
    print(json.dumps({"loss_first_last": [losses[0], float(np.mean(losses[-20:]))], "chance": chance, "agent": agreement,
                      **{k: v for k, v in results.items() if k != "by_mission_type"}}, indent=1))  # fmt: skip
    assert np.mean(losses[-20:]) < 0.5 * losses[0]
    assert results[ds.ROUTING_TASK]["accuracy"] > chance[ds.ROUTING_TASK] + 0.2
    assert results[ds.ACTION_TASK]["action_exact_match"] > chance[ds.ACTION_TASK] + 0.2
    assert results[ds.GROUNDING_TASK]["accuracy"] > chance[ds.GROUNDING_TASK] + 0.2
    assert agreement >= 0.75


def agent_agreement(policy: agent.Policy, tokenizer, count: int = 8) -> float:
    """Share of one-action validation instructions where the agent's CR picks `<act>` and names
    the object, and its AE step names the target's action and object (the match class and the
    visual token need the region features, which this tiny model reads only in part)."""
    names, config, hits, seen = ds.synthetic_names(), agent.AgentConfig(), 0, 0
    for index in range(count * 6):
        row, frames = ds.synthetic_simbot_example(index, seed=1, qa_proba=0.0, max_regions=4)
        instance = parse_instance(row, f"agent:{index}")
        if len(instance.actions) != 1 or instance.actions[0].type == "Search" or seen == count:
            continue
        seen += 1
        target = ev.parse_action(ds.format_action_execution(instance, frames, tokenizer, names).target_text)
        frame = frames[0][instance.actions[0].frame_index]
        _, routed, _, name = agent.route(policy, [frame], instance.instruction, "empty", tokenizer, config)
        _, action = agent.act(policy, [frame], instance.instruction, "empty", None, (), tokenizer, config)
        hits += routed.startswith("<act>") and name == target.object and action is not None and (
            (action.action, action.object) == (target.action, target.object)
        )
    return hits / seen
