"""Texts the PTB tokenizer port is checked on: the fixture instance database's captions, region
descriptions, questions and answers (read from ../shared), and hand-written cases."""

from __future__ import annotations

import hashlib
from pathlib import Path

from emma_jax.data.sources import instance_db, sqlite_rows

# Caption-like texts exercising the rules the port implements (punctuation, quotes, brackets,
# clitics, split words, numbers, abbreviations, symbols, unicode quotes and ellipses).
HAND_CASES = (
    "A man (in a red shirt) [left] {right} sits.",
    "The colour of the honour is grey and the centre.",
    "He cannot go, gonna wanna gotta.",
    "It costs $5.50 or 50% of 1,000 dollars.",
    "Mr. Smith and Dr. Who in the U.S. today.",
    "A t-shirt -- with a well-known logo... and more",
    "\"Quoted\" and 'single quoted' and `back'.",
    "and/or 1/2 a man & woman AT&T &amp; x",
    "I'm you're we've they'll she'd isn't CAN'T won't",
    "\u201ccurly\u201d \u2018single\u2019 \u2026 dots",
    "a photo of a cat. ",
    "The U.S.",
    "e.g. i.e. etc.",
    "2:30 pm at 10:00; yes!? no?!",
    "A sign that says 'STOP'",
    "#hashtag @user email@x.com http://x.com",
    "A-frame 3D TV 4x4 100m",
    "kids' toys the boys' room",
    "don\u2019t it\u2019s the dog\u2019s",
    "A clock that reads 12 o'clock.",
    "Two men... Three",
    "..hello. .",
    "A sign: \"No Parking!\"",
    "(a) (b)",
    "words!!! really??",
    "'90s and '80s music",
    "A blue,white and red sign",
    "3-4 people 10-15 minutes",
    "lemme gimme 'tis 'twas",
    "St. George street",
    "A man with a T-shirt.",
    "a,b and a.b and hello.World and No. 5 and 2. and 5'10\" tall",
    "x=y a*b ~tilde ^caret |pipe \\back _under",
    "rock'n'roll o'clock ma'am",
)


def fixture_texts(db_path: Path) -> list[str]:
    """Every caption, region description, question and answer of an instance database, in row order."""
    texts = []
    for data_id, _, data in sqlite_rows.iter_rows(db_path):
        raw = instance_db.decode_row_data(data, item=f"{db_path.name} row {data_id}")
        texts += [c["text"] for c in raw.get("captions") or ()]
        texts += [r["caption"] for r in raw.get("regions") or ()]
        for qa in raw.get("qa_pairs") or ():
            texts += [qa["question"], *(qa["answer"] if isinstance(qa["answer"], list) else [qa["answer"]])]
    return [t.replace("\n", " ") for t in texts]


def text_key(text: str) -> str:
    """The reference file's key of a fixture text (the texts themselves stay in ../shared)."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]
