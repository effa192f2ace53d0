"""The names of the model's inputs: the keyword arguments of `Emma.encode` and of the decoder.

One list, read by the model's input checks (`model.validation`), the batch contract
(`data.batch`), decoding and the train state, so that neither the model nor the data package
imports the other for it.
"""

ENCODER_INPUT_FIELDS: tuple[str, ...] = (
    "scene_features",
    "scene_coordinates",
    "scene_frame_tokens",
    "object_features",
    "object_coordinates",
    "object_frame_tokens",
    "visual_token_ids",
    "language_token_ids",
    "attention_mask",
    "global_attention_mask",
)
DECODER_INPUT_FIELDS: tuple[str, ...] = ("decoder_input_ids", "decoder_attention_mask", "decoder_encoder_attention_mask")
MODEL_INPUT_FIELDS: tuple[str, ...] = ENCODER_INPUT_FIELDS + DECODER_INPUT_FIELDS
