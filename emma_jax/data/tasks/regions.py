"""Frames -> the encoder's visual inputs, and box matching: one home for the pretraining, DTC
and NLVR2 formatters (the original's `prepare_emma_visual_features` and its IoU matching)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from emma_jax import vocabulary
from emma_jax.data.instances import Frame


@dataclasses.dataclass(frozen=True)
class VisualInputs:
    """The encoder's visual inputs of some frames: F scene tokens, then N region tokens."""

    scene_features: np.ndarray  # (F, 1024) float32
    scene_coordinates: np.ndarray  # (F, 4) float32, always [0, 0, 1, 1]
    scene_frame_tokens: np.ndarray  # (F,) int32, <frame_token_k> of frame k
    object_features: np.ndarray  # (N, 2048) float32, frames concatenated
    object_coordinates: np.ndarray  # (N, 4) float32, normalised xyxy
    object_frame_tokens: np.ndarray  # (N,) int32
    visual_token_ids: np.ndarray  # (N,) int32, <vis_token_n>, n restarting at 1 every frame

    def arrays(self) -> dict[str, np.ndarray]:
        """The fields by name, as `EncodedExample` takes them."""
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}


def visual_inputs(frames: Sequence[Frame], *, item: str) -> VisualInputs:
    """Frame k is `<frame_token_k>` and its regions `<vis_token_1..>`; `item` names the example in errors."""
    if not frames:
        raise ValueError(f"{item}: no frames")
    for k, frame in enumerate(frames, 1):
        if frame.num_regions > vocabulary.NUM_VIS_TOKENS:
            raise ValueError(
                f"{item}: frame {k} has {frame.num_regions} regions, more than the {vocabulary.NUM_VIS_TOKENS} visual tokens"
            )
    counts = [frame.num_regions for frame in frames]
    frame_ids = np.array([vocabulary.frame_token_id(k) for k in range(1, len(frames) + 1)], np.int32)
    return VisualInputs(
        scene_features=np.stack([f.scene_features for f in frames]).astype(np.float32),
        scene_coordinates=np.tile(np.array([0, 0, 1, 1], np.float32), (len(frames), 1)),
        scene_frame_tokens=frame_ids,
        object_features=np.concatenate([f.region_features for f in frames]).astype(np.float32),
        object_coordinates=np.concatenate([f.boxes for f in frames]).astype(np.float32),
        object_frame_tokens=np.repeat(frame_ids, counts),
        visual_token_ids=np.concatenate([vocabulary.FIRST_VIS_TOKEN_ID + np.arange(n, dtype=np.int32) for n in counts]),
    )


def pairwise_iou(boxes1: np.ndarray, boxes2: np.ndarray) -> np.ndarray:
    """IoU of every pair of xyxy boxes, (M, 4) x (N, 4) -> (M, N); 0 where they do not overlap."""
    boxes1, boxes2 = np.asarray(boxes1, np.float64).reshape(-1, 4), np.asarray(boxes2, np.float64).reshape(-1, 4)
    top_left = np.maximum(boxes1[:, None, :2], boxes2[None, :, :2])
    bottom_right = np.minimum(boxes1[:, None, 2:], boxes2[None, :, 2:])
    inter = np.prod(np.clip(bottom_right - top_left, 0, None), axis=-1)
    area1 = np.prod(boxes1[:, 2:] - boxes1[:, :2], axis=-1)
    area2 = np.prod(boxes2[:, 2:] - boxes2[:, :2], axis=-1)
    union = area1[:, None] + area2[None, :] - inter
    return np.where(inter > 0, inter / np.where(union > 0, union, 1), 0.0)


def match_boxes(annotated: np.ndarray, detected: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """For each annotated box, the detected box of highest IoU and whether that IoU > threshold (strictly)."""
    annotated = np.asarray(annotated, np.float64).reshape(-1, 4)
    if not len(annotated) or not len(np.asarray(detected).reshape(-1, 4)):
        return np.zeros(len(annotated), np.int64), np.zeros(len(annotated), bool)
    ious = pairwise_iou(annotated, detected)
    best = np.argmax(ious, axis=1)
    return best, ious[np.arange(len(annotated)), best] > threshold
