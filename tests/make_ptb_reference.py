"""Remake tests/data/ptb_reference.json with the Java PTBTokenizer that pycocoevalcap ships.

    .venv/bin/python tests/make_ptb_reference.py      # needs `java` (any JRE 8+)

Runs `edu.stanford.nlp.process.PTBTokenizer -preserveLines -lowerCase`, as pycocoevalcap's
PTBTokenizer does, over `ptb_cases.HAND_CASES` and the fixture database's texts; stores the
hand cases with their texts and the fixture texts by key.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

import pycocoevalcap.tokenizer.ptbtokenizer as coco_ptb

sys.path.insert(0, str(Path(__file__).parent))
import conftest  # noqa: E402
import ptb_cases  # noqa: E402

OUTPUT = Path(__file__).parent / "data" / "ptb_reference.json"
DB = conftest.FIXTURES_DIR / "storage" / "fixtures" / "instances.db"


def java_tokens(texts: list[str]) -> list[str]:
    jar = Path(coco_ptb.__file__).parent / coco_ptb.STANFORD_CORENLP_3_4_1_JAR
    with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
        f.write("\n".join(texts))
    cmd = ["java", "-cp", str(jar), "edu.stanford.nlp.process.PTBTokenizer", "-preserveLines", "-lowerCase", f.name]
    lines = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.rstrip("\n").split("\n")
    Path(f.name).unlink()
    if len(lines) != len(texts):
        raise RuntimeError(f"PTBTokenizer gave {len(lines)} lines for {len(texts)} texts")
    return [line.strip() for line in lines]


def main() -> None:
    fixture = ptb_cases.fixture_texts(DB)
    hand = list(ptb_cases.HAND_CASES)
    tokens = java_tokens(hand + fixture)
    version = subprocess.run(["java", "-version"], capture_output=True, text=True).stderr.splitlines()[0]
    reference = {
        "made_by": f"tests/make_ptb_reference.py: {coco_ptb.STANFORD_CORENLP_3_4_1_JAR} PTBTokenizer -preserveLines -lowerCase, {version}",
        "hand_cases": dict(zip(hand, tokens[: len(hand)])),
        "fixture_texts": {ptb_cases.text_key(t): out for t, out in zip(fixture, tokens[len(hand):])},
    }
    OUTPUT.parent.mkdir(exist_ok=True)
    OUTPUT.write_text(json.dumps(reference, indent=1, ensure_ascii=False) + "\n")
    print(f"{OUTPUT}: {len(hand)} hand cases, {len(reference['fixture_texts'])} distinct fixture texts")


if __name__ == "__main__":
    main()
