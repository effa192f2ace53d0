"""Token ids that EMMA's vocabulary fixes, whichever tokenizer produced the rest.

The released byte-level BPE vocabulary and our sentencepiece vocabularies both place the 357
special tokens at these ids, and the downstream variants append their tokens at the same ids
(reference §6), so model, data and agent code can rely on this module alone.
"""

from __future__ import annotations

import dataclasses

BOS_ID = 0
PAD_ID = 1
EOS_ID = 2
UNK_ID = 3
MASK_ID = 4

FIRST_VIS_TOKEN_ID = 5
NUM_VIS_TOKENS = 100
FIRST_FRAME_TOKEN_ID = 105
NUM_FRAME_TOKENS = 250
COMMANDER_ID = 355
DRIVER_ID = 356
NUM_SPECIAL_TOKENS = 357

BASE_VOCAB_SIZE = 10252

CR_TOKENS = (
    "<act>",
    "<search>",
    "<one_match>",
    "<no_match>",
    "<too_many_matches>",
    "<missing_inventory>",
)
STOP_TOKEN = "<stop>"


def reserved_token(token_id: int) -> str:
    """The placeholder at an id that a base vocabulary smaller than BASE_VOCAB_SIZE leaves unused:
    such a vocabulary keeps the released ids of the variants' tokens (10252, ...), so a token's id
    is its row in every checkpoint."""
    return f"<unused_{token_id}>"


def vis_token(n: int) -> str:
    """The string of the n-th visual sentinel, n = 1..100."""
    return f"<vis_token_{n}>"


def frame_token(k: int) -> str:
    """The string of the k-th frame sentinel, k = 1..250."""
    return f"<frame_token_{k}>"


def vis_token_id(n: int) -> int:
    """Id of `<vis_token_n>` (n counts from 1 and restarts every frame)."""
    if not 1 <= n <= NUM_VIS_TOKENS:
        raise ValueError(f"visual token index must be in 1..{NUM_VIS_TOKENS}, got {n}")
    return FIRST_VIS_TOKEN_ID + n - 1


def frame_token_id(k: int) -> int:
    """Id of `<frame_token_k>` (k counts from 1)."""
    if not 1 <= k <= NUM_FRAME_TOKENS:
        raise ValueError(f"frame token index must be in 1..{NUM_FRAME_TOKENS}, got {k}")
    return FIRST_FRAME_TOKEN_ID + k - 1


SPECIAL_TOKENS: tuple[str, ...] = (
    ("<s>", "<pad>", "</s>", "<unk>", "<mask>")
    + tuple(vis_token(n) for n in range(1, NUM_VIS_TOKENS + 1))
    + tuple(frame_token(k) for k in range(1, NUM_FRAME_TOKENS + 1))
    + ("<<commander>>", "<<driver>>")
)
assert len(SPECIAL_TOKENS) == NUM_SPECIAL_TOKENS


@dataclasses.dataclass(frozen=True)
class VocabularyVariant:
    """A downstream vocabulary: the base vocabulary plus tokens appended in this order."""

    name: str
    added_tokens: tuple[str, ...]

    @property
    def vocab_size(self) -> int:
        return BASE_VOCAB_SIZE + len(self.added_tokens)

    def token_id(self, token: str) -> int:
        """Id of an added token in this variant."""
        try:
            return BASE_VOCAB_SIZE + self.added_tokens.index(token)
        except ValueError:
            raise KeyError(f"token {token!r} is not added by the {self.name!r} vocabulary") from None


VARIANTS: dict[str, VocabularyVariant] = {
    "base": VocabularyVariant("base", ()),
    "action": VocabularyVariant("action", (STOP_TOKEN,)),
    "cr": VocabularyVariant("cr", CR_TOKENS),
    "combined": VocabularyVariant("combined", CR_TOKENS + (STOP_TOKEN,)),
}


def variant(name: str) -> VocabularyVariant:
    """Look up a vocabulary variant by name: base, action, cr or combined."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown vocabulary variant {name!r}; expected one of {sorted(VARIANTS)}") from None


def variant_for_size(vocab_size: int) -> str:
    """The name of the variant with `vocab_size` ids (10252 base, 10253 action, ...)."""
    for name, v in VARIANTS.items():
        if v.vocab_size == vocab_size:
            return name
    raise ValueError(f"no vocabulary variant has {vocab_size} ids; the variants have {[v.vocab_size for v in VARIANTS.values()]}")
