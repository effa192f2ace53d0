"""Tokenizers: the released BPE against the original's outputs, and a tiny trained sentencepiece model."""

import json
import random
import subprocess
import sys

import numpy as np
import pytest
import tokenizers

from emma_jax import vocabulary
from emma_jax.data import tokenizer as tok

RELEASED = ("heriot-watt", "emma-base")
GOLDEN_FIELDS = ("input_ids", "input_ids_no_special", "tokens", "decoded", "decoded_skip_special")
TINY_VOCAB = 600
WORDS = (
    "a the boy girl dog cat playing baseball on sandy beach red apple left right table mug pick up from "
    "fridge open door is what color are cabinets white coffee maker turn of in to and with near under "
    "small large , it's don't café naïve — unicode… 123 4.5 (x) [y] {z} <> _ ; : \" '"
).split()


@pytest.fixture(scope="session")
def released_dir(fixtures_dir):
    return fixtures_dir.joinpath(*RELEASED)


@pytest.fixture(scope="session")
def golden_cases(golden_dir):
    return json.loads((golden_dir / "tokenizer_cases.json").read_text())["variants"]


def _sentences(seed: int, count: int) -> list[str]:
    rng = random.Random(seed)
    lines = []
    for _ in range(count):
        words = [rng.choice(WORDS) for _ in range(rng.randint(1, 12))]
        sep = rng.choice([" ", " ", " ", "  ", "\t"])
        lines.append(sep.join(words).capitalize() + rng.choice([".", "?", "!", "", " ."]))
    return lines


@pytest.fixture(scope="session")
def sp_model(tmp_path_factory):
    directory = tmp_path_factory.mktemp("sp")
    corpus = directory / "corpus.txt"
    corpus.write_text("\n".join(_sentences(seed=0, count=2000)))
    return tok.train_sentencepiece(corpus, directory / "tiny", vocab_size=TINY_VOCAB)


# ---------------------------------------------------------------- released vocabulary


@pytest.mark.parametrize("variant", sorted(vocabulary.VARIANTS))
def test_released_reproduces_every_golden_case(released_dir, golden_cases, variant):
    expected = golden_cases[variant]
    tokenizer = tok.load_tokenizer(released_dir, variant)
    assert isinstance(tokenizer, tok.ReleasedBpeTokenizer)
    assert tokenizer.vocab_size == expected["vocab_size_with_added"]
    assert {t: tokenizer.token_to_id(t) for t in expected["added_tokens"]} == expected["added_token_ids"]
    names = {"bos": "<s>", "pad": "<pad>", "eos": "</s>", "unk": "<unk>", "mask": "<mask>", "sep": "."}
    assert {name: tokenizer.token_to_id(t) for name, t in names.items()} == expected["special_ids"]
    assert len(expected["cases"]) == 24
    for case in expected["cases"]:
        ids = tokenizer.encode(case["text"])
        got = {
            "input_ids": ids,
            "input_ids_no_special": tokenizer.encode(case["text"], add_special_tokens=False),
            "tokens": [tokenizer.id_to_token(i) for i in ids],
            "decoded": tokenizer.decode(ids),
            "decoded_skip_special": tokenizer.decode(ids, skip_special_tokens=True),
        }
        assert got == {field: case[field] for field in GOLDEN_FIELDS}, case["text"]


@pytest.mark.parametrize("variant", sorted(vocabulary.VARIANTS))
def test_released_ids_agree_with_vocabulary_module(released_dir, variant):
    tokenizer = tok.load_tokenizer(released_dir, variant)
    spec = vocabulary.variant(variant)
    assert tokenizer.vocab_size == spec.vocab_size
    assert [tokenizer.token_to_id(t) for t in spec.added_tokens] == [spec.token_id(t) for t in spec.added_tokens]
    assert [tokenizer.token_to_id(t) for t in vocabulary.SPECIAL_TOKENS] == list(range(vocabulary.NUM_SPECIAL_TOKENS))


def test_raw_tokenizers_library_is_not_equivalent(released_dir):
    """The trap the loader handles: without the special-tokens map, " ." is one token."""
    raw = tokenizers.Tokenizer.from_file(str(released_dir / "tokenizer.json"))
    ours = tok.load_tokenizer(released_dir)
    assert ours.encode(" .") == [0, 465, 370, 2]
    assert raw.encode(" .").ids != ours.encode(" .")


@pytest.mark.parametrize("max_length", [2, 3, 10, 64])
def test_released_truncation_matches_hf(released_dir, max_length):
    """HF 4.18 `truncation=True, max_length=n` is the tokenizers library's right-side truncation."""
    text = " ".join(_sentences(seed=1, count=20))
    reference = tokenizers.Tokenizer.from_file(str(released_dir / "tokenizer.json"))
    reference.add_special_tokens([tokenizers.AddedToken(".", special=True)])
    reference.enable_truncation(max_length, direction="right")
    tokenizer = tok.load_tokenizer(released_dir)
    ids = tokenizer.encode(text, max_length=max_length)
    assert ids == reference.encode(text).ids
    assert len(ids) == max_length and ids[0] == vocabulary.BOS_ID and ids[-1] == vocabulary.EOS_ID
    assert ids[1:-1] == tokenizer.encode(text, add_special_tokens=False)[: max_length - 2]
    assert tokenizer.encode(text, add_special_tokens=False, max_length=max_length) == reference.encode(
        text, add_special_tokens=False
    ).ids
    assert tokenizer.encode("White", max_length=max_length + 3) == [0, 968, 2]


def test_truncation_rejects_room_for_nothing(released_dir):
    with pytest.raises(ValueError, match="max_length=1"):
        tok.load_tokenizer(released_dir).encode("White", max_length=1)


def test_released_save_copies_the_files(released_dir, tmp_path):
    tok.load_tokenizer(released_dir, "action").save(tmp_path)
    for name in tok.RELEASED_FILES:
        assert (tmp_path / name).read_bytes() == (released_dir / name).read_bytes()
    again = tok.load_tokenizer(tmp_path, "action")
    assert again.encode("pick up <stop>.") == tok.load_tokenizer(released_dir, "action").encode("pick up <stop>.")


# ---------------------------------------------------------------- sentencepiece


def test_sentencepiece_keeps_special_ids(sp_model):
    tokenizer = tok.load_tokenizer(sp_model)
    assert isinstance(tokenizer, tok.SentencePieceTokenizer)
    assert tokenizer.num_pieces == TINY_VOCAB and tokenizer.vocab_size == vocabulary.BASE_VOCAB_SIZE
    for token_id, token in enumerate(vocabulary.SPECIAL_TOKENS):
        assert tokenizer.token_to_id(token) == token_id
        assert tokenizer.id_to_token(token_id) == token
        assert tokenizer.encode(f"a {token}b", add_special_tokens=False)[-2] == token_id
    assert tokenizer.id_to_token(vocabulary.vis_token_id(7)) == "<vis_token_7>"
    assert tokenizer.token_to_id("<frame_token_250>") == vocabulary.frame_token_id(250)


def test_sentencepiece_round_trips_text(sp_model):
    tokenizer = tok.load_tokenizer(sp_model)
    texts = _sentences(seed=2, count=300) + ["  Multiple   spaces,\ttabs and 123 4.5 {z} café naïve…", " .", ""]
    texts += ["<<driver>> where is it? <<commander>> <frame_token_2> <vis_token_7>."]
    for text in texts:
        ids = tokenizer.encode(text)
        assert ids[0] == vocabulary.BOS_ID and ids[-1] == vocabulary.EOS_ID
        assert vocabulary.UNK_ID not in ids, text
        assert tokenizer.decode(ids[1:-1]) == text
        assert tokenizer.decode(ids) == f"<s>{text}</s>"
    pieces = [tokenizer.id_to_token(i) for i in tokenizer.encode("the red apple", add_special_tokens=False)]
    assert len(pieces) < len("the red apple"), "BPE merged nothing"


def test_sentencepiece_full_stop_is_one_piece(sp_model):
    """As in the released vocabulary, "." is never merged (action targets are split at it)."""
    tokenizer = tok.load_tokenizer(sp_model)
    full_stop = tokenizer.token_to_id(".")
    assert full_stop == vocabulary.NUM_SPECIAL_TOKENS
    ids = tokenizer.encode("4.5 mug. ... <vis_token_3>. x .", add_special_tokens=False)
    assert ids.count(full_stop) == 7
    assert all("." not in tokenizer.id_to_token(i) for i in ids if i != full_stop)


def test_sentencepiece_special_tokens_inside_text(sp_model):
    tokenizer = tok.load_tokenizer(sp_model, "combined")
    text = "<s>go <act><one_match> <mask> to<frame_token_3><vis_token_100> <stop>.</s><pad><unk>"
    ids = tokenizer.encode(text, add_special_tokens=False)
    act, one_match = (vocabulary.VARIANTS["combined"].token_id(t) for t in ("<act>", "<one_match>"))
    start = ids.index(act)
    assert ids[start : start + 3] == [act, one_match, vocabulary.MASK_ID], "<mask> swallows the space on its left"
    assert ids[0] == 0 and ids[-3:] == [2, 1, 3]
    assert [105 + 2, 104] == ids[ids.index(107) : ids.index(107) + 2]
    assert tokenizer.decode(ids) == text.replace(" <mask>", "<mask>")
    assert tokenizer.decode(ids, skip_special_tokens=True) == "go  to ."


@pytest.mark.parametrize("variant", sorted(vocabulary.VARIANTS))
def test_sentencepiece_variant_tokens_take_their_released_ids(sp_model, variant):
    """Variant tokens sit at 10252 + i (vocabulary.VARIANTS: their checkpoint rows) whatever the
    number of pieces; the ids between the pieces and 10252 are reserved placeholders."""
    tokenizer = tok.load_tokenizer(sp_model, variant)
    spec = vocabulary.variant(variant)
    assert tokenizer.vocab_size == spec.vocab_size
    for token in spec.added_tokens:
        token_id = tokenizer.token_to_id(token)
        assert token_id == spec.token_id(token)
        assert tokenizer.id_to_token(token_id) == token
        assert tokenizer.encode(f"x {token}.")[-3] == token_id
    with pytest.raises(KeyError, match="outside"):
        tokenizer.id_to_token(tokenizer.vocab_size)
    reserved = [TINY_VOCAB, vocabulary.BASE_VOCAB_SIZE - 1]
    assert [tokenizer.id_to_token(i) for i in reserved] == [f"<unused_{i}>" for i in reserved]
    assert tokenizer.decode([vocabulary.BOS_ID, TINY_VOCAB, vocabulary.EOS_ID], skip_special_tokens=True) == f"<unused_{TINY_VOCAB}>"


def test_sentencepiece_unseen_characters(sp_model, tmp_path):
    tokenizer = tok.load_tokenizer(sp_model)
    assert tokenizer.encode("日本", add_special_tokens=False) == [vocabulary.UNK_ID]
    corpus = tmp_path / "corpus.txt"
    corpus.write_text("\n".join(_sentences(seed=3, count=500)))
    model = tok.train_sentencepiece(corpus, tmp_path / "bytes", vocab_size=800, byte_fallback=True)
    with_bytes = tok.load_tokenizer(model)
    assert with_bytes.decode(with_bytes.encode("日本 apple")) == "<s>日本 apple</s>"
    with pytest.raises(ValueError, match="byte fallback"):
        tok.export_hf_tokenizer_files(with_bytes, tmp_path / "hf")


def test_sentencepiece_truncation(sp_model):
    tokenizer = tok.load_tokenizer(sp_model)
    text = " ".join(_sentences(seed=4, count=20))
    body = tokenizer.encode(text, add_special_tokens=False)
    assert tokenizer.encode(text, max_length=64) == [0, *body[:62], 2]
    assert tokenizer.encode(text, add_special_tokens=False, max_length=64) == body[:64]


def test_train_rejects_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        tok.train_sentencepiece(tmp_path / "missing.txt", tmp_path / "m")
    (tmp_path / "c.txt").write_text("hello world\n")
    with pytest.raises(ValueError, match="357 special"):
        tok.train_sentencepiece(tmp_path / "c.txt", tmp_path / "m", vocab_size=300)
    with pytest.raises(ValueError, match="at most 10252, where the downstream tokens begin"):
        tok.train_sentencepiece(tmp_path / "c.txt", tmp_path / "m", vocab_size=10253)


def test_load_rejects_models_without_the_special_ids(tmp_path):
    import sentencepiece as spm

    (tmp_path / "c.txt").write_text("\n".join(_sentences(seed=5, count=200)))
    spm.SentencePieceTrainer.train(input=str(tmp_path / "c.txt"), model_prefix=str(tmp_path / "plain"),
                                   vocab_size=150, model_type="bpe", minloglevel=2)  # fmt: skip
    with pytest.raises(ValueError, match="id 0 must be the piece '<s>'"):
        tok.load_tokenizer(tmp_path / "plain.model")


# ---------------------------------------------------------------- loading, saving, export


def test_load_tokenizer_detects_kinds(released_dir, sp_model, tmp_path):
    assert isinstance(tok.load_tokenizer(released_dir), tok.ReleasedBpeTokenizer)
    tok.load_tokenizer(sp_model).save(tmp_path / "saved")
    saved = tok.load_tokenizer(tmp_path / "saved", "action")
    assert isinstance(saved, tok.SentencePieceTokenizer)
    assert saved.encode("pick the mug <stop>") == tok.load_tokenizer(sp_model, "action").encode("pick the mug <stop>")
    with pytest.raises(FileNotFoundError, match="no tokenizer"):
        tok.load_tokenizer(tmp_path)
    with pytest.raises(ValueError, match="unknown vocabulary variant"):
        tok.load_tokenizer(released_dir, "actions")


@pytest.mark.parametrize("variant", ["base", "combined"])
def test_exported_sentencepiece_encodes_identically_as_hf_loads_it(sp_model, tmp_path, variant):
    """The exported files, loaded as LEDTokenizerFast 4.18 loads tokenizer files (ReleasedBpeTokenizer),
    give the same ids as the sentencepiece model, and decode as it does up to HF's clean-up."""
    sp = tok.load_tokenizer(sp_model, variant)
    tok.export_hf_tokenizer_files(sp, tmp_path)
    config = json.loads((tmp_path / "tokenizer_config.json").read_text())
    assert config["tokenizer_class"] == "LEDTokenizer"
    model = json.loads((tmp_path / "tokenizer.json").read_text())["model"]
    tokenizers_0_12_keys = {"type", "dropout", "unk_token", "continuing_subword_prefix", "end_of_word_suffix",
                            "fuse_unk", "vocab", "merges"}  # fmt: skip
    assert set(model) <= tokenizers_0_12_keys
    hf = tok.ReleasedBpeTokenizer(tmp_path, variant)
    assert hf.vocab_size == sp.vocab_size
    texts = _sentences(seed=6, count=400) + ["xq 日本 <mask> a  <mask>", "<s> <unk> x</s>", "", " ", "aaaaaaa"]
    added = vocabulary.variant(variant).added_tokens
    texts += [f"pick <frame_token_9> <vis_token_{n}>. {t}{t} x" for n, t in enumerate(added, 1)]
    for text in texts:
        ids = sp.encode(text)
        assert hf.encode(text) == ids, text
        assert hf.decode(ids) == tok.clean_up_tokenization(sp.decode(ids)), text
        assert hf.decode(ids, skip_special_tokens=True) == tok.clean_up_tokenization(
            sp.decode(ids, skip_special_tokens=True)
        ), text


def test_bpe_merges_rank_every_split_by_piece_id():
    pieces = [("<s>", 0.0, "special"), ("ab", -1.0, "normal"), ("abc", -2.0, "normal"), ("bc", -3.0, "normal"),
              ("a", -4.0, "normal"), ("b", -5.0, "normal"), ("c", -6.0, "normal")]  # fmt: skip
    assert tok.bpe_merges(pieces) == [("a", "b"), ("ab", "c"), ("a", "bc"), ("b", "c")]


def test_train_tokenizer_command(tmp_path):
    (tmp_path / "c.txt").write_text("\n".join(_sentences(seed=7, count=300)))
    command = [sys.executable, "launch/train_tokenizer.py", f"--input={tmp_path / 'c.txt'}",
               f"--output={tmp_path / 'cli'}", "--vocab_size=450"]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True, cwd=tok.Path(__file__).resolve().parents[1])
    assert tok.load_tokenizer(tmp_path / "cli.model").num_pieces == 450


def test_clean_up_tokenization_is_hf_rule_set():
    assert tok.clean_up_tokenization("a . b , c ? d ! it 's do n't I 'm we 're they 've ' x") == (
        "a. b, c? d! it's don't I'm we're they've'x"
    )


def test_converter_hand_over_keeps_every_token_at_its_checkpoint_row(sp_model, tmp_path):
    """A combined-vocabulary model with a 600-piece sentencepiece tokenizer, exported for the agent:
    the exported tokenizer files, loaded as the original loads them and extended by the combined
    policy's tokens, give every token the id of its row in combined.ckpt, and decode round-trips."""
    torch = pytest.importorskip("torch")
    from test_convert_names import random_state_dict

    from emma_jax.configs import EMMA_TINY
    from emma_jax.convert import from_torch_state_dict, original

    config = EMMA_TINY.with_vocabulary("combined")
    variables = from_torch_state_dict(random_state_dict(config, seed=3), config)
    out = original.export_original(variables, config, tmp_path / "out", policies=["combined"], model_name="emma-x",
                                   tokenizer=sp_model)
    exported = tok.ReleasedBpeTokenizer(out / "hf", "combined")  # LEDTokenizerFast + add_special_tokens
    ours = tok.load_tokenizer(sp_model, "combined")
    checkpoint = torch.load(out / "combined.ckpt", weights_only=False)
    rows = checkpoint["state_dict"]["emma.lm_head.weight"].numpy()
    table = np.asarray(variables["params"]["word_embeddings"]["embedding"])
    assert rows.shape[0] == exported.vocab_size == ours.vocab_size == 10259
    assert json.loads((out / "emma-x-combined" / "config.json").read_text())["vocab_size"] == 10259
    for token in vocabulary.variant("combined").added_tokens:
        token_id = exported.token_to_id(token)
        assert token_id == ours.token_to_id(token) == vocabulary.VARIANTS["combined"].token_id(token)
        np.testing.assert_array_equal(rows[token_id], table[token_id])
    text = "<act><one_match> pick up the mug <frame_token_2> <vis_token_4> <stop>."
    ids = exported.encode(text)
    assert ids == ours.encode(text)
    assert exported.decode(ids, skip_special_tokens=False) == tok.clean_up_tokenization(f"<s>{text}</s>")
