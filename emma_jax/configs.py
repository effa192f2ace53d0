"""EmmaConfig: the architecture of one EMMA model, and the released sizes as presets.

The numbers of the presets are those of the released `heriot-watt/emma-*/config.json` files
(reference §1). `from_json` reads such a released file and ignores HuggingFace bookkeeping;
`from_dict(..., strict=True)` is for the project's own files and refuses unknown keys.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Mapping

from emma_jax import vocabulary

# Keys of a released config.json that describe HuggingFace bookkeeping or generation, not the
# architecture; they are accepted and dropped by `from_json`.
_HF_ALIASES = {
    "hidden_size": "d_model",
    "num_attention_heads": "encoder_attention_heads",
    "attention_probs_dropout_prob": "attention_dropout",
    "hidden_dropout_prob": "dropout",
}


@dataclasses.dataclass(frozen=True)
class EmmaConfig:
    """Architecture of an EMMA encoder-decoder (field names follow the original's config)."""

    vocab_size: int = vocabulary.BASE_VOCAB_SIZE
    d_model: int = 768
    encoder_layers: int = 6
    decoder_layers: int = 6
    encoder_attention_heads: int = 12
    decoder_attention_heads: int = 12
    encoder_ffn_dim: int = 3072
    decoder_ffn_dim: int = 3072
    max_encoder_position_embeddings: int = 16384
    max_decoder_position_embeddings: int = 1024
    max_frame_embeddings: int = 512
    attention_window: tuple[int, ...] = (128,) * 6
    scene_features_dim: int = 1024
    object_features_dim: int = 2048
    image_coordinates_dim: int = 4
    dropout: float = 0.1
    attention_dropout: float = 0.0
    activation_dropout: float = 0.0
    activation_function: str = "gelu"
    init_std: float = 0.02
    pad_token_id: int = vocabulary.PAD_ID
    bos_token_id: int = vocabulary.BOS_ID
    eos_token_id: int = vocabulary.EOS_ID
    decoder_start_token_id: int = vocabulary.EOS_ID
    layer_norm_eps: float = 1e-5

    def __post_init__(self):
        window = self.attention_window
        if isinstance(window, int):
            window = (window,) * self.encoder_layers
        object.__setattr__(self, "attention_window", tuple(int(w) for w in window))
        self.validate()

    def validate(self) -> None:
        """Refuse inconsistent architectures with a message naming the field."""
        problems = []
        if len(self.attention_window) != self.encoder_layers:
            problems.append(
                f"attention_window has {len(self.attention_window)} entries, expected one per "
                f"encoder layer ({self.encoder_layers})"
            )
        for w in self.attention_window:
            if w <= 0 or w % 2:
                problems.append(f"attention_window entries must be positive and even, got {w}")
        for name in ("encoder", "decoder"):
            heads = getattr(self, f"{name}_attention_heads")
            if self.d_model % heads:
                problems.append(f"d_model {self.d_model} is not divisible by {name}_attention_heads {heads}")
        if self.activation_function != "gelu":
            problems.append(f"activation_function must be 'gelu' (exact erf), got {self.activation_function!r}")
        if self.vocab_size < vocabulary.NUM_SPECIAL_TOKENS:
            problems.append(f"vocab_size {self.vocab_size} is smaller than the {vocabulary.NUM_SPECIAL_TOKENS} special tokens")
        if problems:
            raise ValueError("invalid EmmaConfig: " + "; ".join(problems))

    @property
    def encoder_head_dim(self) -> int:
        return self.d_model // self.encoder_attention_heads

    @property
    def decoder_head_dim(self) -> int:
        return self.d_model // self.decoder_attention_heads

    def replace(self, **changes: Any) -> "EmmaConfig":
        """A copy with `changes`; a uniform attention window follows a change of encoder_layers."""
        uniform = len(set(self.attention_window)) == 1
        if "encoder_layers" in changes and "attention_window" not in changes and uniform:
            changes["attention_window"] = self.attention_window[:1] * changes["encoder_layers"]
        return dataclasses.replace(self, **changes)

    def with_vocabulary(self, variant_name: str) -> "EmmaConfig":
        """The same architecture with the vocabulary of a downstream variant (action, cr, combined)."""
        return self.replace(vocab_size=vocabulary.variant(variant_name).vocab_size)

    # --- dictionaries and files -----------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["attention_window"] = list(self.attention_window)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], *, strict: bool = True) -> "EmmaConfig":
        """Build from a dict; with `strict`, unknown keys are an error that lists them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if strict and unknown:
            raise ValueError(f"unknown EmmaConfig keys {unknown}; known keys are {sorted(names)}")
        return cls(**{k: v for k, v in values.items() if k in names})

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "EmmaConfig":
        """Read a released HuggingFace-style `config.json` (unknown bookkeeping keys ignored)."""
        with open(path) as f:
            try:
                raw = json.load(f)
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: not valid JSON ({e})") from None
        if raw.get("model_type", "emma") != "emma":
            raise ValueError(f"{path}: model_type is {raw['model_type']!r}, expected 'emma'")
        values = dict(raw)
        for alias, name in _HF_ALIASES.items():
            if alias in values and name not in values:
                values[name] = values[alias]
        if values.get("use_encoder_global_positional_embeddings", False):
            raise ValueError(
                f"{path}: use_encoder_global_positional_embeddings=true is not supported "
                "(no released EMMA model uses it)"
            )
        for key in ("encoder_layerdrop", "decoder_layerdrop"):
            if values.get(key, 0.0):
                raise ValueError(f"{path}: {key}={values[key]} is not supported; expected 0.0")
        # Keys the released files omit take the original class defaults (reference §1).
        values.setdefault("max_frame_embeddings", 512)
        return cls.from_dict(values, strict=False)

    def to_released_dict(self) -> dict[str, Any]:
        """The fields of a released config.json, in the original's names, for the converter."""
        out = {
            "_name_or_path": "./",
            "architectures": ["EmmaForConditionalGeneration"],
            "model_type": "emma",
            "is_encoder_decoder": True,
            "num_hidden_layers": self.encoder_layers,
            "classif_dropout": 0.0,
            "classifier_dropout": 0.0,
            "encoder_layerdrop": 0.0,
            "decoder_layerdrop": 0.0,
            "gradient_checkpointing": False,
            "use_cache": True,
            "use_encoder_global_positional_embeddings": False,
            "id2label": {"0": "LABEL_0", "1": "LABEL_1", "2": "LABEL_2"},
            "label2id": {"LABEL_0": 0, "LABEL_1": 1, "LABEL_2": 2},
        }
        fields = self.to_dict()
        fields.pop("layer_norm_eps")  # fixed at 1e-5 in the original, not a config key there
        out.update(fields)
        return dict(sorted(out.items()))


EMMA_BASE = EmmaConfig()
EMMA_SMALL = EmmaConfig(
    d_model=368,
    encoder_layers=3,
    decoder_layers=3,
    encoder_attention_heads=8,
    decoder_attention_heads=8,
    encoder_ffn_dim=512,
    decoder_ffn_dim=512,
    max_decoder_position_embeddings=512,
    max_frame_embeddings=256,
    attention_window=(128,) * 3,
)
EMMA_TINY = EMMA_SMALL.replace(  # the original's heriot-watt/emma-tiny: a test size, too small to learn
    d_model=8,
    encoder_attention_heads=4,
    decoder_attention_heads=4,
    encoder_ffn_dim=8,
    decoder_ffn_dim=32,
    max_decoder_position_embeddings=32,
)
# Ours (no released checkpoint): the quick run's and the DTC demo's model, small enough to train
# in minutes on two CPU cores and large enough to learn the generated data.
EMMA_MINI = EMMA_SMALL.replace(
    d_model=128,
    encoder_layers=2,
    decoder_layers=2,
    encoder_attention_heads=4,
    decoder_attention_heads=4,
    encoder_ffn_dim=256,
    decoder_ffn_dim=256,
    max_decoder_position_embeddings=64,
    attention_window=(128,) * 2,
    dropout=0.0,
    # ~1/sqrt(d_model). BART's 0.02 suits d_model 768; at 128 it left the quick run's captioning at
    # half and VQA at its majority answer after the same steps (docs/training.md, "The quick run").
    init_std=0.088,
)

PRESETS: dict[str, EmmaConfig] = {
    "emma-tiny": EMMA_TINY,
    "emma-mini": EMMA_MINI,
    "emma-small": EMMA_SMALL,
    "emma-base": EMMA_BASE,
}


def get_preset(name: str) -> EmmaConfig:
    """A size by name (emma-tiny, emma-mini, emma-small, emma-base), optionally '-action' etc."""
    for size, config in PRESETS.items():
        if name == size:
            return config
        if name.startswith(size + "-"):
            return config.with_vocabulary(name[len(size) + 1 :])
    raise ValueError(f"unknown EMMA preset {name!r}; expected one of {sorted(PRESETS)} (optionally with -action/-cr/-combined)")
