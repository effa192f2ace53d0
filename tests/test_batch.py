"""The batch contract: padding layout, masks, shifted decoder inputs, filler rows, errors."""

import dataclasses

import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.data.batch import (
    FILLER_TASK_ID,
    IGNORE_LABEL,
    BatchShape,
    collate,
    synthetic_examples,
    task_id,
)

SHAPE = BatchShape(batch_size=3, num_frames=2, num_objects=8, text_length=6, target_length=5)


@pytest.fixture()
def examples():
    return synthetic_examples(2, SHAPE, vocab_size=vocabulary.BASE_VOCAB_SIZE, seed=4)


def test_blocks_are_padded_in_place_and_masks_follow_them(examples):
    batch = collate(examples, SHAPE)
    for i, ex in enumerate(examples):
        f, n, l = len(ex.scene_features), len(ex.object_features), len(ex.language_token_ids)
        expected = np.zeros(SHAPE.encoder_length, np.int32)
        expected[:f] = 1
        expected[SHAPE.num_frames : SHAPE.num_frames + n] = 1
        text_start = SHAPE.num_frames + SHAPE.num_objects
        expected[text_start : text_start + l] = 1
        np.testing.assert_array_equal(batch["attention_mask"][i], expected)
        glob = np.zeros_like(expected)
        glob[text_start : text_start + l] = 1
        np.testing.assert_array_equal(batch["global_attention_mask"][i], glob)
        assert (batch["visual_token_ids"][i, n:] == vocabulary.PAD_ID).all()
        assert (batch["scene_frame_tokens"][i, f:] == vocabulary.PAD_ID).all()
        np.testing.assert_array_equal(batch["object_features"][i, :n], ex.object_features)
        assert (batch["object_features"][i, n:] == 0).all()


def test_decoder_inputs_are_the_labels_shifted_right(examples):
    batch = collate(examples, SHAPE)
    for i, ex in enumerate(examples):
        t = len(ex.target_token_ids)
        np.testing.assert_array_equal(batch["labels"][i, :t], ex.target_token_ids)
        assert (batch["labels"][i, t:] == IGNORE_LABEL).all()
        assert batch["decoder_input_ids"][i, 0] == vocabulary.EOS_ID
        # shift_right(labels) with -100 -> pad, as the original: position t holds </s>.
        np.testing.assert_array_equal(batch["decoder_input_ids"][i, 1 : t + 1], ex.target_token_ids[: SHAPE.target_length - 1])
        assert (batch["decoder_input_ids"][i, t + 1 :] == vocabulary.PAD_ID).all()
        assert batch["decoder_attention_mask"][i].sum() == t
        assert batch["task_id"][i] == task_id(ex.task)


def test_missing_rows_are_fillers_that_carry_nothing(examples):
    batch = collate(examples, SHAPE)
    filler = len(examples)
    assert batch["task_id"][filler] == FILLER_TASK_ID
    assert (batch["labels"][filler] == IGNORE_LABEL).all()
    assert batch["attention_mask"][filler].sum() == 0 and batch["decoder_attention_mask"][filler].sum() == 0
    assert {k: v.shape[0] for k, v in batch.items()} == {k: SHAPE.batch_size for k in batch}


def test_an_example_longer_than_its_bucket_is_refused(examples):
    long_text = dataclasses.replace(examples[1], language_token_ids=np.arange(SHAPE.text_length + 1))
    with pytest.raises(ValueError, match=r"example 1 \(.*\): language_token_ids has 7 entries, more than the bucket's 6"):
        collate([examples[0], long_text], SHAPE)


def test_mixed_temporal_and_plain_examples_are_refused(examples):
    ex = examples[0]
    temporal = dataclasses.replace(
        ex,
        scene_temporal_ids=np.full(len(ex.scene_features), -1),
        object_temporal_ids=np.full(len(ex.object_features), -1),
        target_temporal_ids=np.ones(len(ex.target_token_ids)),
    )
    with pytest.raises(ValueError, match="mixes examples with and without temporal ids"):
        collate([temporal, examples[1]], SHAPE)
    batch = collate([temporal], SHAPE)
    assert batch["attention_mask"].shape == (3, SHAPE.encoder_length, SHAPE.encoder_length)
    assert batch["decoder_encoder_attention_mask"].shape == (3, SHAPE.target_length, SHAPE.encoder_length)
