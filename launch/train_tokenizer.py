"""Train EMMA's sentencepiece BPE tokenizer from a text file (one sentence per line).

    python launch/train_tokenizer.py --input=pretraining_text.txt --output=/tmp/emma_sp

writes /tmp/emma_sp.model, whose ids 0..356 are EMMA's special tokens; load it with
`emma_jax.data.tokenizer.load_tokenizer("/tmp/emma_sp.model", variant=...)`.
"""

from absl import flags

from emma_jax import cli, vocabulary
from emma_jax.data import tokenizer

_INPUT = flags.DEFINE_string("input", None, "Text file, one sentence per line.", required=True)
_OUTPUT = flags.DEFINE_string("output", None, "Output prefix: writes <output>.model.", required=True)
_VOCAB_SIZE = flags.DEFINE_integer(
    "vocab_size", vocabulary.BASE_VOCAB_SIZE, "Total pieces, the 357 special tokens included."
)
_BYTE_FALLBACK = flags.DEFINE_bool(
    "byte_fallback", False, "Spell unseen characters as bytes (then not exportable for transformers 4.18)."
)
_INPUT_SENTENCE_SIZE = flags.DEFINE_integer("input_sentence_size", 0, "Sentences sampled for training; 0: all.")
_NUM_THREADS = flags.DEFINE_integer("num_threads", 1, "Trainer threads.")


def main(argv: list[str]) -> None:
    del argv
    model_file = tokenizer.train_sentencepiece(
        _INPUT.value,
        _OUTPUT.value,
        vocab_size=_VOCAB_SIZE.value,
        byte_fallback=_BYTE_FALLBACK.value,
        input_sentence_size=_INPUT_SENTENCE_SIZE.value,
        num_threads=_NUM_THREADS.value,
    )
    print(f"wrote {model_file} ({tokenizer.load_tokenizer(model_file).num_pieces} pieces)")


if __name__ == "__main__":
    cli.run(main)
