"""Checks of model inputs, run on concrete arrays before the jitted call.

Traced code cannot see values, so a wrong width or an id outside its range would silently
produce a wrong result (JAX clamps out-of-range gathers). `validate_inputs` raises one
`ValueError` that names every argument at fault, what was expected and what was given.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from emma_jax import vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.model_inputs import ENCODER_INPUT_FIELDS


def _check_shape(problems: list[str], name: str, array: np.ndarray, expected: tuple) -> None:
    if array.shape != expected:
        problems.append(f"{name}: expected shape {expected}, got {array.shape}")


def _check_ids(problems: list[str], name: str, ids: np.ndarray, allowed: np.ndarray, description: str) -> None:
    bad = ~allowed
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        problems.append(f"{name}: expected {description}, got {int(ids[where])} at index {where} ({int(bad.sum())} bad entries)")


def _in_range(ids: np.ndarray, first: int, count: int) -> np.ndarray:
    return (ids >= first) & (ids < first + count)


def validate_inputs(config: EmmaConfig, inputs: Mapping[str, Any]) -> None:
    """Raise ValueError listing every problem with `inputs` (the model's keyword arguments)."""
    arrays = {k: np.asarray(v) for k, v in inputs.items() if v is not None}
    missing = [k for k in ENCODER_INPUT_FIELDS if k not in arrays]
    if missing:
        raise ValueError(f"missing model inputs: {missing}")
    problems: list[str] = []
    scene, objects, text = arrays["scene_features"], arrays["object_features"], arrays["language_token_ids"]
    if scene.ndim != 3 or objects.ndim != 3 or text.ndim != 2:
        raise ValueError(
            "expected scene_features (B, F, D_scene), object_features (B, N, D_object) and "
            f"language_token_ids (B, L); got shapes {scene.shape}, {objects.shape}, {text.shape}"
        )
    b, f, n, l = scene.shape[0], scene.shape[1], objects.shape[1], text.shape[1]
    s = f + n + l
    _check_shape(problems, "scene_features", scene, (b, f, config.scene_features_dim))
    _check_shape(problems, "object_features", objects, (b, n, config.object_features_dim))
    _check_shape(problems, "scene_coordinates", arrays["scene_coordinates"], (b, f, config.image_coordinates_dim))
    _check_shape(problems, "object_coordinates", arrays["object_coordinates"], (b, n, config.image_coordinates_dim))
    for name, length in (("scene_frame_tokens", f), ("object_frame_tokens", n), ("visual_token_ids", n)):
        _check_shape(problems, name, arrays[name], (b, length))
    mask = arrays["attention_mask"]
    if mask.shape not in ((b, s), (b, s, s)):
        problems.append(
            f"attention_mask: expected (B, S) = {(b, s)} or (B, S, S) = {(b, s, s)} with "
            f"S = {f} scene + {n} object + {l} text tokens, got {mask.shape}"
        )
    global_mask = arrays["global_attention_mask"]
    _check_shape(problems, "global_attention_mask", global_mask, (b, s))
    if global_mask.shape == (b, s) and np.any(global_mask[:, : f + n]):
        rows = np.flatnonzero(np.any(global_mask[:, : f + n], axis=1)).tolist()
        problems.append(
            f"global_attention_mask: only text tokens (the last {l} positions) may be global, "
            f"rows {rows[:5]} mark scene or object positions"
        )
    if text.shape[1] > config.max_encoder_position_embeddings:
        problems.append(f"language_token_ids: at most {config.max_encoder_position_embeddings} tokens, got {l}")

    pad = vocabulary.PAD_ID
    last_frame_id = vocabulary.FIRST_FRAME_TOKEN_ID + vocabulary.NUM_FRAME_TOKENS - 1
    frame_desc = f"frame sentinel ids {vocabulary.FIRST_FRAME_TOKEN_ID}..{last_frame_id} or pad {pad}"
    for name in ("scene_frame_tokens", "object_frame_tokens"):
        ids = arrays[name]
        allowed = _in_range(ids, vocabulary.FIRST_FRAME_TOKEN_ID, vocabulary.NUM_FRAME_TOKENS) | (ids == pad)
        _check_ids(problems, name, ids, allowed, frame_desc)
    ids = arrays["visual_token_ids"]
    allowed = _in_range(ids, vocabulary.FIRST_VIS_TOKEN_ID, vocabulary.NUM_VIS_TOKENS) | (ids == pad)
    vis_desc = f"visual sentinel ids {vocabulary.FIRST_VIS_TOKEN_ID}..{vocabulary.FIRST_VIS_TOKEN_ID + vocabulary.NUM_VIS_TOKENS - 1} or pad {pad}"
    _check_ids(problems, "visual_token_ids", ids, allowed, vis_desc)
    _check_ids(problems, "language_token_ids", text, (text >= 0) & (text < config.vocab_size), f"token ids in 0..{config.vocab_size - 1}")

    if "decoder_input_ids" in arrays:
        _validate_decoder(problems, config, arrays, b, s, mask.ndim == 3)
    if problems:
        raise ValueError("invalid EMMA inputs:\n  " + "\n  ".join(problems))


def _validate_decoder(problems: list[str], config: EmmaConfig, arrays: dict, b: int, s: int, mask_3d: bool) -> None:
    ids = arrays["decoder_input_ids"]
    if ids.ndim != 2 or ids.shape[0] != b:
        problems.append(f"decoder_input_ids: expected shape (B={b}, T), got {ids.shape}")
        return
    t = ids.shape[1]
    if t > config.max_decoder_position_embeddings:
        problems.append(f"decoder_input_ids: at most max_decoder_position_embeddings={config.max_decoder_position_embeddings} tokens, got {t}")
    _check_ids(problems, "decoder_input_ids", ids, (ids >= 0) & (ids < config.vocab_size), f"token ids in 0..{config.vocab_size - 1}")
    if "decoder_attention_mask" in arrays:
        _check_shape(problems, "decoder_attention_mask", arrays["decoder_attention_mask"], (b, t))
    cross = arrays.get("decoder_encoder_attention_mask")
    if cross is not None and cross.shape not in ((b, s), (b, t, s)):
        problems.append(f"decoder_encoder_attention_mask: expected (B, S) = {(b, s)} or (B, T, S) = {(b, t, s)}, got {cross.shape}")
    if mask_3d and cross is None:
        problems.append(f"decoder_encoder_attention_mask: required with a 3-D attention_mask, expected shape {(b, t, s)}")
