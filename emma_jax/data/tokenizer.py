"""EMMA's tokenizers: one interface, two implementations (released byte-level BPE, sentencepiece).

Both keep the 357 special tokens of `emma_jax.vocabulary` at ids 0..356 and put a downstream
variant's tokens at `vocabulary.VARIANTS[name].token_id(...)`, 10252 + i in the variant's order,
as the original's `add_special_tokens({"additional_special_tokens": [...]})` does after the
released base vocabulary. One rule holds everywhere (training, fine-tuning, evaluation, the agent,
the converter): a token's id is its row in the checkpoint. A sentencepiece model of fewer pieces
than 10252 leaves the ids between reserved (`vocabulary.reserved_token`).

`encode` returns `<s> … </s>` (ids 0 and 2) with `add_special_tokens`; `max_length` truncates on
the right and keeps both ends, as HF's `truncation=True, max_length=...` does.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence, runtime_checkable

import sentencepiece as spm
import tokenizers

from emma_jax import vocabulary

SENTENCEPIECE_FILE = "sentencepiece.model"
HF_TOKENIZER_FILE = "tokenizer.json"
HF_SPECIAL_TOKENS_FILE = "special_tokens_map.json"
HF_CONFIG_FILE = "tokenizer_config.json"
RELEASED_FILES = (HF_TOKENIZER_FILE, "vocab.json", "merges.txt", HF_SPECIAL_TOKENS_FILE, HF_CONFIG_FILE)
MASK_TOKEN = "<mask>"
MAX_TOKENIZER_FILE_BYTES = 256 << 20  # the released tokenizer.json is 2 MB
# Pieces never merged with their neighbours, at ids 357.. of a trained sentencepiece model: the
# released vocabulary splits "." out as its separator token, and action targets are split at it.
ATOMIC_PIECES = (".",)

# Characters Rust's `char::is_whitespace` accepts, which an `lstrip` added token swallows.
_WHITESPACE = "\t\n\x0b\x0c\r \x85\xa0\u1680\u2000-\u200a\u2028\u2029\u202f\u205f\u3000"


@runtime_checkable
class Tokenizer(Protocol):
    """What model, data and agent code may rely on, whichever vocabulary is loaded."""

    @property
    def vocab_size(self) -> int:
        """Number of ids: base vocabulary plus the variant's added tokens."""

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]:
        """Ids of `text`, wrapped in `<s> … </s>` when `add_special_tokens`; at most `max_length`."""

    def decode(self, ids: Sequence[int], *, skip_special_tokens: bool = False) -> str:
        """Text of `ids`; special and added tokens are dropped with `skip_special_tokens`."""

    def token_to_id(self, token: str) -> int:
        """Id of a whole token (piece); KeyError if the vocabulary lacks it."""

    def id_to_token(self, token_id: int) -> str:
        """Token (piece) string of an id; KeyError if out of range."""

    def save(self, directory: str | Path) -> None:
        """Write the files `load_tokenizer(directory, variant)` reads back (base vocabulary)."""


def truncate_and_wrap(body: list[int], *, add_special_tokens: bool, max_length: int | None) -> list[int]:
    """HF single-sequence truncation (right side) then `<s> body </s>`; the two ends always survive."""
    num_added = 2 if add_special_tokens else 0
    if max_length is not None:
        if max_length < num_added:
            raise ValueError(f"max_length={max_length} cannot hold <s> and </s>")
        body = body[: max_length - num_added]
    return [vocabulary.BOS_ID, *body, vocabulary.EOS_ID] if add_special_tokens else body


def clean_up_tokenization(text: str) -> str:
    """The space clean-up HF 4.18 applies after every `decode` (its default)."""
    for spaced, joined in (
        (" .", "."), (" ?", "?"), (" !", "!"), (" ,", ","), (" ' ", "'"),
        (" n't", "n't"), (" 'm", "'m"), (" 's", "'s"), (" 've", "'ve"), (" 're", "'re"),
    ):  # fmt: skip
        text = text.replace(spaced, joined)
    return text


class ReleasedBpeTokenizer:
    """A directory of HF tokenizer files (the released EMMA vocabulary), loaded as transformers 4.18's
    LEDTokenizerFast loads it: every entry of `special_tokens_map.json` becomes a special added token
    (so "." becomes a special separator), `<mask>` strips the space on its left, and decode applies
    HF's space clean-up."""

    def __init__(self, directory: str | Path, variant: str = "base"):
        self.directory = Path(directory)
        self.variant = variant
        self._tokenizer = _parse_file(self.directory / HF_TOKENIZER_FILE, tokenizers.Tokenizer.from_file)
        self._base_size = self._tokenizer.get_vocab_size(with_added_tokens=False)
        self._tokenizer.add_special_tokens(_special_tokens_from_map(self.directory / HF_SPECIAL_TOKENS_FILE))
        added = vocabulary.variant(variant).added_tokens
        self._tokenizer.add_special_tokens(list(added))
        for index, token in enumerate(added):
            if self._tokenizer.token_to_id(token) != self._base_size + index:
                raise ValueError(f"{variant!r} token {token!r} did not land at id {self._base_size + index}")

    @property
    def vocab_size(self) -> int:
        return self._tokenizer.get_vocab_size(with_added_tokens=True)

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]:
        body = self._tokenizer.encode(text, add_special_tokens=False).ids
        return truncate_and_wrap(body, add_special_tokens=add_special_tokens, max_length=max_length)

    def decode(self, ids: Sequence[int], *, skip_special_tokens: bool = False) -> str:
        ids = [int(i) for i in ids]
        for i in ids:
            self.id_to_token(i)
        return clean_up_tokenization(self._tokenizer.decode(ids, skip_special_tokens=skip_special_tokens))

    def token_to_id(self, token: str) -> int:
        token_id = self._tokenizer.token_to_id(token)
        if token_id is None:
            raise KeyError(f"token {token!r} is not in the vocabulary of {self.directory}")
        return token_id

    def id_to_token(self, token_id: int) -> str:
        token = self._tokenizer.id_to_token(token_id) if 0 <= token_id < self.vocab_size else None
        if token is None:
            raise KeyError(f"id {token_id} is outside the vocabulary of {self.vocab_size} ids ({self.directory})")
        return token

    def save(self, directory: str | Path) -> None:
        """Copy the original files unchanged: the original loads them with AutoTokenizer."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name in RELEASED_FILES:
            if (self.directory / name).is_file():
                shutil.copyfile(self.directory / name, directory / name)


class TokenizerFileError(ValueError):
    """A tokenizer file that is too large or that its parser refuses; the message names it."""


def _require(path: Path) -> Path:
    """`path`, if it is a file of at most `MAX_TOKENIZER_FILE_BYTES`."""
    if not path.is_file():
        raise FileNotFoundError(f"tokenizer file {path} not found")
    if path.stat().st_size > MAX_TOKENIZER_FILE_BYTES:
        raise TokenizerFileError(f"{path}: {path.stat().st_size} bytes, over the cap of "
                                 f"{MAX_TOKENIZER_FILE_BYTES} for a tokenizer file")
    return path


def _parse_file(path: Path, parse: Callable[[str], Any]) -> Any:
    """`parse(path)` for a tokenizer file, its parser's refusal re-raised naming the file."""
    try:
        return parse(str(_require(path)))
    except Exception as error:  # the parsers (protobuf, serde) raise RuntimeError, OSError or Exception
        if isinstance(error, (FileNotFoundError, TokenizerFileError)):
            raise
        raise TokenizerFileError(f"{path}: not a readable tokenizer file ({error})") from None


def _special_tokens_from_map(path: Path) -> list[tokenizers.AddedToken]:
    """Every token of a `special_tokens_map.json`, with its flags; `<mask>` lstrips as LED forces."""
    entries = _parse_file(path, lambda name: json.loads(Path(name).read_text(encoding="utf-8")))
    if not isinstance(entries, dict):
        raise TokenizerFileError(f"{path}: expected a JSON object of special tokens")
    values = [value for key, value in entries.items() if key != "additional_special_tokens"]
    values += entries.get("additional_special_tokens", [])
    added = []
    for value in values:
        flags = {"content": value} if isinstance(value, str) else dict(value)
        if not isinstance(flags.get("content"), str):
            raise ValueError(f"{path}: special token entry {value!r} has no string 'content'")
        content = flags.pop("content")
        if content == MASK_TOKEN:
            flags["lstrip"] = True
        known = {k: bool(flags[k]) for k in ("single_word", "lstrip", "rstrip", "normalized") if k in flags}
        added.append(tokenizers.AddedToken(content, special=True, **known))
    return added


class SentencePieceTokenizer:
    """A sentencepiece BPE model from `train_sentencepiece`: special tokens at ids 0..356 as whole
    pieces, then its pieces, then (a model of fewer than BASE_VOCAB_SIZE pieces) reserved ids up to
    it, so that a variant's tokens take their released ids, 10252 + i, the checkpoint rows the
    converter, the agent and every recipe use. Special and added tokens are split out of the text
    before the model sees it (`<mask>` swallowing the whitespace on its left, as in the released
    vocabulary), so each is one id wherever it appears."""

    def __init__(self, model_file: str | Path, variant: str = "base"):
        self.model_file = Path(model_file)
        self.variant = variant
        self._sp = _parse_file(self.model_file, lambda name: spm.SentencePieceProcessor(model_file=name))
        _check_special_pieces(self._sp, self.model_file)
        self._pieces = self._sp.get_piece_size()
        if self._pieces > vocabulary.BASE_VOCAB_SIZE:
            raise TokenizerFileError(
                f"{self.model_file}: {self._pieces} pieces; EMMA's base vocabulary has {vocabulary.BASE_VOCAB_SIZE} ids, "
                "after which the downstream tokens sit: train at most that many (launch/train_tokenizer.py)"
            )
        spec = vocabulary.variant(variant)
        self._added = {token: spec.token_id(token) for token in spec.added_tokens}
        self._special_ids = {vocabulary.SPECIAL_TOKENS[i]: i for i in range(vocabulary.NUM_SPECIAL_TOKENS)}
        self._split_ids = {**self._special_ids, **self._added}
        self._id_to_split = {i: token for token, i in self._split_ids.items()}
        self._pattern = added_token_pattern(list(self._split_ids))

    @property
    def vocab_size(self) -> int:
        """Ids the vocabulary spans (reserved ones included): the variant's `vocab_size`."""
        return vocabulary.BASE_VOCAB_SIZE + len(self._added)

    @property
    def num_pieces(self) -> int:
        """Pieces of the sentencepiece model: ids 0..num_pieces-1 (the ids up to 10252 are reserved)."""
        return self._pieces

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]:
        body: list[int] = []
        for index, piece in enumerate(split_on_added_tokens(text, self._pattern)):
            if index % 2:
                body.append(self._split_ids[piece])
            elif piece:
                body.extend(self._sp.encode(piece, out_type=int))
        return truncate_and_wrap(body, add_special_tokens=add_special_tokens, max_length=max_length)

    def decode(self, ids: Sequence[int], *, skip_special_tokens: bool = False) -> str:
        parts: list[str] = []
        run: list[int] = []
        for token_id in (int(i) for i in ids):
            token = self.id_to_token(token_id)
            if token_id < self._pieces and token_id not in self._id_to_split:
                run.append(token_id)
                continue
            parts.append(self._sp.decode(run))
            run = []
            if not (skip_special_tokens and token_id in self._id_to_split):
                parts.append(token)  # a reserved id reads as its placeholder, as the exported files do
        parts.append(self._sp.decode(run))
        return "".join(parts)

    def token_to_id(self, token: str) -> int:
        if token in self._added:
            return self._added[token]
        token_id = self._sp.piece_to_id(token)
        if token_id == vocabulary.UNK_ID and token != vocabulary.SPECIAL_TOKENS[vocabulary.UNK_ID]:
            raise KeyError(f"token {token!r} is not a piece of {self.model_file}")
        return token_id

    def id_to_token(self, token_id: int) -> str:
        if not 0 <= token_id < self.vocab_size:
            raise KeyError(f"id {token_id} is outside the vocabulary of {self.vocab_size} ids ({self.model_file})")
        if token_id in self._id_to_split:
            return self._id_to_split[token_id]
        return self._sp.id_to_piece(token_id) if token_id < self._pieces else vocabulary.reserved_token(token_id)

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / SENTENCEPIECE_FILE).write_bytes(self._sp.serialized_model_proto())

    def pieces(self) -> list[tuple[str, float, str]]:
        """(piece, score, kind) for every id of the model; kind is normal, special, unknown or byte."""

        def kind(i: int) -> str:
            if self._sp.is_unknown(i):
                return "unknown"
            if self._sp.is_byte(i):
                return "byte"
            return "special" if i < vocabulary.NUM_SPECIAL_TOKENS else "normal"

        return [(self._sp.id_to_piece(i), self._sp.get_score(i), kind(i)) for i in range(self._pieces)]


def added_token_pattern(tokens: Sequence[str]) -> re.Pattern:
    """A pattern matching any of `tokens` (longest first, the token in the one non-empty group);
    a match of `<mask>` also takes the whitespace on its left."""
    alternatives = []
    for token in sorted(tokens, key=len, reverse=True):
        prefix = f"[{_WHITESPACE}]*" if token == MASK_TOKEN else ""
        alternatives.append(f"{prefix}({re.escape(token)})")
    return re.compile("|".join(alternatives))


def split_on_added_tokens(text: str, pattern: re.Pattern) -> list[str]:
    """Text between matches alternating with the matched tokens: [text, token, text, ..., text]."""
    pieces, start = [], 0
    for match in pattern.finditer(text):
        pieces.append(text[start : match.start()])
        pieces.append(next(group for group in match.groups() if group is not None))
        start = match.end()
    pieces.append(text[start:])
    return pieces


def _check_special_pieces(sp: spm.SentencePieceProcessor, path: Path) -> None:
    for token_id, token in enumerate(vocabulary.SPECIAL_TOKENS):
        if token_id >= sp.get_piece_size() or sp.id_to_piece(token_id) != token:
            raise ValueError(f"{path}: id {token_id} must be the piece {token!r} (train it with train_sentencepiece)")


def train_sentencepiece(
    input_file: str | Path,
    output_prefix: str | Path,
    *,
    vocab_size: int = vocabulary.BASE_VOCAB_SIZE,
    byte_fallback: bool = False,
    input_sentence_size: int = 0,
    num_threads: int = 1,
) -> Path:
    """Train a sentencepiece BPE model of `vocab_size` pieces in total (357 special ones at ids
    0..356, then `ATOMIC_PIECES`) on a text file, one sentence per line; return the path of
    `<output_prefix>.model`.

    Text is kept as written (no normalisation, spaces not collapsed, no dummy prefix space, like the
    released vocabulary's add_prefix_space=False) so that decode(encode(text)) == text for any text
    whose characters occur in the input. `byte_fallback` spells unseen characters as bytes instead
    of `<unk>`, but the result cannot be exported for transformers 4.18 (`export_hf_tokenizer_files`).
    """
    input_file = _require(Path(input_file))
    if not vocabulary.NUM_SPECIAL_TOKENS < vocab_size <= vocabulary.BASE_VOCAB_SIZE:
        raise ValueError(f"vocab_size={vocab_size} must exceed the {vocabulary.NUM_SPECIAL_TOKENS} special tokens and be "
                         f"at most {vocabulary.BASE_VOCAB_SIZE}, where the downstream tokens begin")
    specials = vocabulary.SPECIAL_TOKENS
    spm.SentencePieceTrainer.train(
        input=str(input_file),
        model_prefix=str(output_prefix),
        model_type="bpe",
        vocab_size=vocab_size,
        bos_id=vocabulary.BOS_ID, bos_piece=specials[vocabulary.BOS_ID],
        pad_id=vocabulary.PAD_ID, pad_piece=specials[vocabulary.PAD_ID],
        eos_id=vocabulary.EOS_ID, eos_piece=specials[vocabulary.EOS_ID],
        unk_id=vocabulary.UNK_ID, unk_piece=specials[vocabulary.UNK_ID],
        user_defined_symbols=[*specials[vocabulary.MASK_ID :], *ATOMIC_PIECES],
        character_coverage=1.0,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        add_dummy_prefix=False,
        byte_fallback=byte_fallback,
        input_sentence_size=input_sentence_size,
        shuffle_input_sentence=True,
        num_threads=num_threads,
        minloglevel=2,
    )  # fmt: skip
    model_file = Path(f"{output_prefix}.model")
    _check_special_pieces(spm.SentencePieceProcessor(model_file=str(model_file)), model_file)
    return model_file


def load_tokenizer(path: str | Path, variant: str = "base") -> Tokenizer:
    """The tokenizer a path holds: a sentencepiece `.model` file, a directory with `sentencepiece.model`
    (what `SentencePieceTokenizer.save` writes) or a directory of HF files with `tokenizer.json`
    (the released vocabulary), extended by the downstream `variant`."""
    path = Path(path)
    vocabulary.variant(variant)
    if path.is_file() and path.suffix == ".model":
        return SentencePieceTokenizer(path, variant)
    if (path / SENTENCEPIECE_FILE).is_file():
        return SentencePieceTokenizer(path / SENTENCEPIECE_FILE, variant)
    if (path / HF_TOKENIZER_FILE).is_file():
        return ReleasedBpeTokenizer(path, variant)
    raise FileNotFoundError(
        f"no tokenizer at {path}: expected a .model file, "
        f"or a directory with {SENTENCEPIECE_FILE} or {HF_TOKENIZER_FILE}"
    )


def export_hf_tokenizer_files(tokenizer: Tokenizer, directory: str | Path) -> None:
    """Write HF tokenizer files that transformers 4.18 (`AutoTokenizer` -> LEDTokenizerFast) loads
    and encodes identically to `tokenizer` (base vocabulary; the original adds variant tokens itself).

    The released vocabulary is copied. A sentencepiece model becomes a `tokenizer.json` using only
    what tokenizers 0.12 (the version 4.18 requires) knows: a BPE model (its pieces, and its merges
    recovered from piece order), Metaspace pre-tokenizer/decoder without prefix space, RobertaProcessing
    and the 357 special added tokens. A model of fewer than 10252 pieces gets unreachable placeholder
    pieces at the reserved ids, so the original's `add_special_tokens` puts a variant's tokens at
    10252 + i, their rows in the checkpoint. Decoding differs only by HF's `clean_up_tokenization`.
    """
    if isinstance(tokenizer, ReleasedBpeTokenizer):
        tokenizer.save(directory)
        return
    if not isinstance(tokenizer, SentencePieceTokenizer):
        raise TypeError(f"cannot export a {type(tokenizer).__name__}")
    pieces = tokenizer.pieces()
    if any(kind == "byte" for _, _, kind in pieces):
        raise ValueError(
            f"{tokenizer.model_file} uses byte fallback, which the BPE model of tokenizers 0.12 "
            "(transformers 4.18) lacks; retrain without byte_fallback to export it"
        )
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files = {
        HF_TOKENIZER_FILE: hf_tokenizer_json(pieces),
        HF_SPECIAL_TOKENS_FILE: _hf_special_tokens_map(),
        HF_CONFIG_FILE: {**_hf_special_tokens_map(), "tokenizer_class": "LEDTokenizer", "model_max_length": 16384,
                         "add_prefix_space": False, "trim_offsets": True, "errors": "replace"},
    }  # fmt: skip
    for name, content in files.items():
        (directory / name).write_text(json.dumps(content, ensure_ascii=False, indent=1))


def bpe_merges(pieces: Sequence[tuple[str, float, str]]) -> list[tuple[str, str]]:
    """Merges that make HF's BPE reproduce sentencepiece BPE: sentencepiece joins the adjacent pair
    whose union is the best-scored piece, so every split of a normal piece into two known pieces is a
    merge, ranked by the piece's id (ties: by the ids of the two halves)."""
    ids = {piece: i for i, (piece, _, _) in enumerate(pieces)}
    merges = []
    for piece, _, kind in pieces:
        if kind != "normal":
            continue
        halves = [(piece[:k], piece[k:]) for k in range(1, len(piece)) if piece[:k] in ids and piece[k:] in ids]
        merges += sorted(halves, key=lambda pair: (ids[pair[0]], ids[pair[1]]))
    return merges


def hf_tokenizer_json(pieces: Sequence[tuple[str, float, str]]) -> dict:
    """The `tokenizer.json` content for a sentencepiece BPE model's pieces (see export_hf_tokenizer_files)."""
    unk = vocabulary.SPECIAL_TOKENS[vocabulary.UNK_ID]
    bos, eos = vocabulary.SPECIAL_TOKENS[vocabulary.BOS_ID], vocabulary.SPECIAL_TOKENS[vocabulary.EOS_ID]
    # tokenizers 0.12 reads add_prefix_space; newer versions insist that prepend_scheme agrees.
    metaspace = {"type": "Metaspace", "replacement": "\u2581", "add_prefix_space": False, "prepend_scheme": "never",
                 "split": True}  # fmt: skip
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [
            {"id": i, "content": token, "single_word": False, "lstrip": token == MASK_TOKEN, "rstrip": False,
             "normalized": False, "special": True}
            for i, token in enumerate(vocabulary.SPECIAL_TOKENS)
        ],  # fmt: skip
        "normalizer": None,
        "pre_tokenizer": metaspace,
        "post_processor": {"type": "RobertaProcessing", "sep": [eos, vocabulary.EOS_ID],
                           "cls": [bos, vocabulary.BOS_ID], "trim_offsets": True, "add_prefix_space": False},
        "decoder": metaspace,
        "model": {
            "type": "BPE", "dropout": None, "unk_token": unk, "continuing_subword_prefix": None,
            "end_of_word_suffix": None, "fuse_unk": True,
            "vocab": {**{piece: i for i, (piece, _, _) in enumerate(pieces)},
                      **{vocabulary.reserved_token(i): i for i in range(len(pieces), vocabulary.BASE_VOCAB_SIZE)}},
            "merges": [f"{left} {right}" for left, right in bpe_merges(pieces)],
        },
    }  # fmt: skip


def _hf_special_tokens_map() -> dict:
    names = {"bos_token": vocabulary.BOS_ID, "eos_token": vocabulary.EOS_ID, "unk_token": vocabulary.UNK_ID,
             "sep_token": vocabulary.EOS_ID, "pad_token": vocabulary.PAD_ID, "cls_token": vocabulary.BOS_ID,
             "mask_token": vocabulary.MASK_ID}  # fmt: skip
    entries: dict = {name: vocabulary.SPECIAL_TOKENS[i] for name, i in names.items()}
    entries["additional_special_tokens"] = list(vocabulary.SPECIAL_TOKENS[vocabulary.FIRST_VIS_TOKEN_ID :])
    return entries
