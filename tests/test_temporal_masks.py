"""3-D temporal masks (reference §3.7) on a trajectory: history frames, text, future frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from emma_jax import configs, vocabulary
from emma_jax.data.batch import BatchShape, EncodedExample, collate
from emma_jax.model import Emma
from emma_jax.model.attention import encoder_masks

CONFIG = configs.EMMA_TINY.replace(encoder_layers=2, decoder_layers=2)
OBJECTS_PER_FRAME = 3
FRAME_TEMPORAL_IDS = (-1, -1, 1, 2)  # two history frames, then future frames 1 and 2
TARGET_TEMPORAL_IDS = (1, 1, 1, 2, 2, 2)
SHAPE = BatchShape(batch_size=1, num_frames=4, num_objects=4 * OBJECTS_PER_FRAME, text_length=5, target_length=6)


def trajectory_batch(rng: np.random.Generator) -> dict[str, np.ndarray]:
    frames = len(FRAME_TEMPORAL_IDS)
    frame_ids = np.array([vocabulary.frame_token_id(k + 1) for k in range(frames)])
    example = EncodedExample(
        scene_features=rng.uniform(size=(frames, CONFIG.scene_features_dim)).astype(np.float32),
        scene_coordinates=np.tile([0, 0, 1, 1], (frames, 1)).astype(np.float32),
        scene_frame_tokens=frame_ids,
        object_features=rng.uniform(size=(frames * OBJECTS_PER_FRAME, CONFIG.object_features_dim)).astype(np.float32),
        object_coordinates=rng.uniform(size=(frames * OBJECTS_PER_FRAME, 4)).astype(np.float32),
        object_frame_tokens=np.repeat(frame_ids, OBJECTS_PER_FRAME),
        visual_token_ids=np.tile(vocabulary.FIRST_VIS_TOKEN_ID + np.arange(OBJECTS_PER_FRAME), frames),
        language_token_ids=np.array([0, 500, 600, 700, 2]),
        target_token_ids=np.array([0, 800, 900, 1000, 1100, 2]),
        task="action_execution",
        scene_temporal_ids=np.array(FRAME_TEMPORAL_IDS),
        object_temporal_ids=np.repeat(FRAME_TEMPORAL_IDS, OBJECTS_PER_FRAME),
        target_temporal_ids=np.array(TARGET_TEMPORAL_IDS),
    )
    return collate([example], SHAPE)


def token_temporal_ids() -> np.ndarray:
    """Temporal id of every encoder position: scene block, object block, text block."""
    return np.concatenate([FRAME_TEMPORAL_IDS, np.repeat(FRAME_TEMPORAL_IDS, OBJECTS_PER_FRAME), [-1] * SHAPE.text_length])


def frame_positions(tid: int) -> np.ndarray:
    ids = token_temporal_ids()
    ids[-SHAPE.text_length :] = 0  # text is not a frame
    return np.flatnonzero(ids == tid)


@pytest.fixture(scope="module")
def model_and_variables():
    batch = trajectory_batch(np.random.default_rng(0))
    model = Emma(CONFIG)
    variables = model.init(jax.random.PRNGKey(1), **{k: v for k, v in batch.items() if k not in ("labels", "task_id")})
    return model, variables


def run(model, variables, batch):
    inputs = {k: v for k, v in batch.items() if k not in ("labels", "task_id")}
    out = model.apply(variables, **inputs)
    return np.asarray(out.encoder_last_hidden_state[0]), np.asarray(out.logits[0])


def perturb_frame(batch, tid):
    """Change the scene and region features of the frame(s) with temporal id `tid`."""
    changed = {k: v.copy() for k, v in batch.items()}
    frames = [i for i, t in enumerate(FRAME_TEMPORAL_IDS) if t == tid]
    changed["scene_features"][0, frames] += 3.0
    objects = [i for i, t in enumerate(np.repeat(FRAME_TEMPORAL_IDS, OBJECTS_PER_FRAME)) if t == tid]
    changed["object_features"][0, objects] += 3.0
    return changed


def test_text_queries_see_text_and_history_but_no_future_frame():
    batch = trajectory_batch(np.random.default_rng(0))
    masks = encoder_masks(jnp.asarray(batch["attention_mask"]), jnp.asarray(batch["global_attention_mask"]))
    text_rows = np.flatnonzero(batch["global_attention_mask"][0])
    assert len(text_rows) == SHAPE.text_length
    visible = np.asarray(masks.global_query_keys[0])
    expected = token_temporal_ids() == -1  # history frames and text
    np.testing.assert_array_equal(visible, expected)


def test_a_future_frame_never_influences_an_earlier_one(model_and_variables):
    model, variables = model_and_variables
    batch = trajectory_batch(np.random.default_rng(0))
    states, logits = run(model, variables, batch)
    states2, logits2 = run(model, variables, perturb_frame(batch, 2))
    earlier = np.concatenate([frame_positions(-1), frame_positions(1), np.arange(SHAPE.encoder_length - SHAPE.text_length, SHAPE.encoder_length)])
    np.testing.assert_array_equal(states2[earlier], states[earlier])
    assert np.abs(states2[frame_positions(2)] - states[frame_positions(2)]).max() > 1e-3
    # Target steps of future frame 1 cannot see frame 2 in cross-attention either.
    first = np.flatnonzero(np.array(TARGET_TEMPORAL_IDS) == 1)
    np.testing.assert_array_equal(logits2[first], logits[first])
    assert np.abs(logits2[len(first) :] - logits[len(first) :]).max() > 1e-5


def test_history_reaches_text_and_future_frames(model_and_variables):
    model, variables = model_and_variables
    batch = trajectory_batch(np.random.default_rng(0))
    states, _ = run(model, variables, batch)
    states2, _ = run(model, variables, perturb_frame(batch, -1))
    text = np.arange(SHAPE.encoder_length - SHAPE.text_length, SHAPE.encoder_length)
    for positions in (text, frame_positions(1), frame_positions(2)):
        assert np.abs(states2[positions] - states[positions]).max() > 1e-4


def test_future_frame_one_reaches_frame_two_only(model_and_variables):
    model, variables = model_and_variables
    batch = trajectory_batch(np.random.default_rng(0))
    states, _ = run(model, variables, batch)
    states2, _ = run(model, variables, perturb_frame(batch, 1))
    assert np.abs(states2[frame_positions(2)] - states[frame_positions(2)]).max() > 1e-4
    text = np.arange(SHAPE.encoder_length - SHAPE.text_length, SHAPE.encoder_length)
    np.testing.assert_array_equal(states2[np.concatenate([frame_positions(-1), text])], states[np.concatenate([frame_positions(-1), text])])
