"""Loading the ORIGINAL PyTorch model's golden weights, inputs and outputs (../shared/golden)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from emma_jax.configs import EmmaConfig
from emma_jax.model_inputs import ENCODER_INPUT_FIELDS

GOLDEN_CASES = ("emma_small_public", "emma_small_multiframe_public")


def load_golden(golden_dir: Path, name: str) -> tuple[EmmaConfig, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(config, the full original state dict with every tied alias restored, all arrays)."""
    arrays = dict(np.load(golden_dir / f"{name}.npz"))
    sidecar = json.loads((golden_dir / f"{name}.json").read_text())
    config = EmmaConfig.from_dict(sidecar["config"], strict=False)
    aliases = json.loads(str(arrays.pop("__tied_aliases__")))
    weight_keys = [k for k in sidecar["arrays"] if k.startswith("emma.") or k in ("final_logits_bias", "lm_head.weight")]
    state_dict = {k: arrays[k] for k in weight_keys if k in arrays}
    state_dict.update({alias: arrays[target] for alias, target in aliases.items()})
    return config, state_dict, arrays


def model_inputs(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: arrays[k] for k in ENCODER_INPUT_FIELDS + ("decoder_input_ids", "decoder_attention_mask")}
