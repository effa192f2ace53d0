"""The COCO caption evaluation's tokenization in Python: Stanford PTBTokenizer (CoreNLP 3.4.1, as
pycocoevalcap runs it: `-preserveLines -lowerCase`), then pycocoevalcap's punctuation filter.

A port of the rules that caption-like English meets, checked token for token against the Java
tokenizer's output on the fixture instance database's captions, region descriptions and QA texts
and on hand-written cases (tests/test_ptb_tokenizer.py; `tests/make_ptb_reference.py` remakes the
reference with Java). Like the original it lowercases after tokenizing, so brackets come out as
`-lrb-` ... and survive pycocoevalcap's filter, which lists them uppercase.

Not ported (the Java tokenizer's output differs here): `<`/`>` inside words, clock times glued to
units ("9.30am"), hyphens after clitics ("man's-shirt"), a period added after a line-final
abbreviation that PTB also reads as a sentence end ("ltd."), an abbreviation glued to a number
("no.5"), and "y'all".
"""

from __future__ import annotations

import re

# pycocoevalcap.tokenizer.ptbtokenizer.PUNCTUATIONS: tokens dropped after tokenizing.
COCO_PUNCTUATION = frozenset(["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--", "...", ";"])

_UNICODE = {"\u201c": '"', "\u201d": '"', "\u2018": "'", "\u2019": "'", "\u2026": "...", "\u00a0": " "}
_BRACKETS = {"(": "-LRB-", ")": "-RRB-", "[": "-LSB-", "]": "-RSB-", "{": "-LCB-", "}": "-RCB-"}
# Words PTB splits in two (lowercased): cannot -> can not, gonna -> gon na, ...
_SPLIT_WORDS = {"cannot": ("can", "not"), "gonna": ("gon", "na"), "gotta": ("got", "ta"), "wanna": ("wan", "na"),
                "lemme": ("lem", "me"), "gimme": ("gim", "me"), "'tis": ("'t", "is"), "'twas": ("'t", "was")}
# Abbreviations that keep their period (PTB's list is longer; these are the ones captions use).
_ABBREVIATIONS = frozenset(
    "mr mrs ms dr st jr sr prof gen rep sen gov lt col sgt capt mt ft no vs etc fig jan feb mar apr jun jul aug "
    "sep sept oct nov dec inc co corp ltd bros ave blvd rd".split()
)
_ACRONYM = re.compile(r"^(?:[A-Za-z]\.){2,}$|^[A-Z]\.$")  # u.s., e.g., J.
_CLITIC = re.compile(r"^(.+?)(n't|'s|'re|'ve|'ll|'d|'m)$", re.IGNORECASE)
_NUMBER = re.compile(r"^\d[\d,.:]*\d$|^\d$")
_TRAILING = re.compile(r"(\.\.\.|[?!]+|[.,;:%\"')\]}]|--)$")
_CLITIC_CHUNKS = frozenset(["'s", "'re", "'ve", "'ll", "'d", "'m", "'n'"])
_INNER = re.compile(r"(--|[+=*|\\^~_]|(?<=\D),|,(?=\D)|\.\.\.|(?<=\d)'(?=\d))")


def _leading_piece(chunk: str) -> str | None:
    """The punctuation PTB splits off the front of `chunk`, if any (never the whole chunk)."""
    for piece in ("...", "--"):
        if chunk.startswith(piece) and len(chunk) > len(piece):
            return piece
    if len(chunk) < 2:
        return None
    if chunk[0] in "\"([{$`" or (chunk[0] == "." and not chunk[1].isdigit() and chunk != "..."):
        return chunk[0]
    opening_quote = chunk[0] == "'" and chunk[1].isalpha()
    if opening_quote and chunk.lower() not in _CLITIC_CHUNKS and chunk.lower() not in _SPLIT_WORDS:
        return "'"
    return None


def _leading(chunk: str) -> tuple[list[str], str]:
    head = []
    while (piece := _leading_piece(chunk)) is not None:
        head.append(piece)
        chunk = chunk[len(piece):]
    return head, chunk


def _keeps_period(core: str) -> bool:
    """Whether `core` (ending in ".") is an abbreviation whose period belongs to it."""
    return core[:-1].lower() in _ABBREVIATIONS or bool(_ACRONYM.match(core))


def _trailing(chunk: str) -> tuple[str, list[str]]:
    tail: list[str] = []
    while chunk and (m := _TRAILING.search(chunk)) and m.start() > 0:
        piece = m.group(0)
        if piece == "." and _keeps_period(chunk):
            break
        if piece == "'" and _CLITIC.match(chunk) is None and chunk[:-1].lower().endswith("'n"):
            break  # rock'n'roll: the 'n' keeps its closing apostrophe
        tail.insert(0, piece)
        chunk = chunk[: m.start()]
    return chunk, tail


def _word(core: str) -> list[str]:
    """A chunk without its leading and trailing punctuation: clitics and inner symbols split off."""
    if not core:
        return []
    if core.lower() in _SPLIT_WORDS:
        return list(_SPLIT_WORDS[core.lower()])
    pieces = [p for p in _INNER.split(core) if p]
    if len(pieces) > 1:
        return [t for p in pieces for t in _word(p)]
    if "'n'" in core.lower() and not _NUMBER.match(core):
        head, _, rest = core.partition("'n'")
        return _word(head) + ["'n'"] + _word(rest)
    if (m := _CLITIC.match(core)) and not core.lower().startswith("'"):
        stem, clitic = m.groups()
        return _word(stem) + [clitic]
    return [core]


def _chunk_tokens(chunk: str) -> list[str]:
    """The tokens of one whitespace-separated chunk: leading and trailing punctuation, then the word."""
    head, chunk = _leading(chunk)
    core, tail = _trailing(chunk)
    tokens = head + _word(core) + tail
    return [_rename(t, i, tokens) for i, t in enumerate(tokens)]


def _rename(token: str, position: int, tokens: list[str]) -> str:
    """PTB's escapes: brackets by name, double quotes as `` (opening) or '' (closing), an
    opening single quote as `."""
    if token in _BRACKETS:
        return _BRACKETS[token]
    if token == '"':
        return "``" if position == 0 and len(tokens) > 1 else "''"
    if token == "'" and position == 0 and len(tokens) > 1:
        return "`"
    return token


def ptb_tokenize(text: str) -> list[str]:
    """PTBTokenizer's tokens of one line, lowercased."""
    for char, replacement in _UNICODE.items():
        text = text.replace(char, replacement)
    text = text.replace("&amp;", "&")
    return [t.lower() for chunk in text.split() for t in _chunk_tokens(chunk)]


def coco_caption_tokens(text: str) -> str:
    """A caption as the COCO evaluation scores it: PTB tokens, punctuation dropped, space-joined."""
    return " ".join(t for t in ptb_tokenize(text) if t not in COCO_PUNCTUATION)
