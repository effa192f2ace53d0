"""A DTC run's defaults (`downstream` config tree) and the weighted sampler's weights."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from emma_jax.data.tasks.downstream.common import ACTION_TASK, GROUNDING_TASK, ROUTING_TASK
from emma_jax.data.tasks.downstream.prompts import MAX_TEXT_TOKENS


def example_weights(groups: Sequence[str], temperature: float) -> np.ndarray:
    """The original's `compute_weights`: each example of group g weighs c_g^(-1/T) / sum_h c_h^(-1/T).

    Drawing with these weights (with replacement) gives group g an expected share proportional
    to c_g^(1 - 1/T) (reference §5).
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    names, index, counts = np.unique(np.asarray(groups), return_inverse=True, return_counts=True)
    per_group = counts.astype(np.float64) ** (-1.0 / temperature)
    return (per_group / per_group.sum())[index]


def downstream_settings(**overrides) -> dict:
    """Every key of a recipe's `downstream` config tree with its default (configs/dtc_*.py).

    tasks: which formatters feed the run; *_db: SimBot instruction databases; features_dir:
    the `{mission_id}_action{id}.pt` files; arena_definitions: the object-name tables;
    asset_synonyms, object_manifest: the arena's synonyms and object manifest (emma_datasets'
    asset_synonyms_emnlp.json and ObjectManifest.json), which turn on the original's paraphrases
    and CDF instructions in training;
    weight_temperature: the weighted sampler's T (reference §5: groups are AE last-action
    types and CR intents); max_frames: AE sees the frames of the last max_frames actions;
    init_checkpoint: pretrained or converted parameters, the vocabulary
    resized to the preset's variant.
    """
    settings = dict(
        tasks=(ROUTING_TASK, ACTION_TASK, GROUNDING_TASK),
        train_db="",
        valid_db="",
        features_dir="",
        arena_definitions="",
        asset_synonyms="",
        object_manifest="",
        init_checkpoint="",
        max_frames=15,
        bucket_frames=(1, 2, 4, 8),  # batch shapes by frame count (max_frames is always one)
        max_text_tokens=MAX_TEXT_TOKENS,
        max_target_tokens=MAX_TEXT_TOKENS,
        shuffle_objects=False,
        negative_proba=0.5,
        missing_inventory_proba=(0.35, 0.2),  # after a positive / a negative CR example (the original's)
        temporal_masks=False,
        weighted_sampling=True,
        weight_temperature=1.3,
        num_beams=5,
        max_generated_length=25,
    )
    unknown = set(overrides) - set(settings)
    if unknown:
        raise KeyError(f"unknown downstream settings {sorted(unknown)}; expected {sorted(settings)}")
    return {**settings, **overrides}

