"""The original's files: HF folder, Lightning .ckpt per policy, config folders, safe loading, atomicity."""

import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from test_convert_names import load_golden, random_state_dict

from emma_jax.configs import EMMA_SMALL, EMMA_TINY, EmmaConfig
from emma_jax.convert import ConversionError, from_torch_state_dict, load_init_checkpoint, original, to_torch_state_dict, torch_formats
from emma_jax.convert.torch_names import word_embedding_keys
from emma_jax.convert.vocabulary_resize import resize_state_dict
from emma_jax.model.params import flatten


@pytest.fixture(scope="module")
def tiny_state():
    return random_state_dict(EMMA_TINY, seed=3)


@pytest.fixture
def released_tokenizer(fixtures_dir):
    return fixtures_dir / "heriot-watt" / "emma-base"


def assert_same_state(got, want, prefix=""):
    assert list(got) == [prefix + k for k in want]
    for key, value in want.items():
        actual = got[prefix + key]
        actual = actual.numpy() if isinstance(actual, torch.Tensor) else actual
        assert actual.shape == value.shape and actual.dtype == value.dtype, key
        np.testing.assert_array_equal(actual, value, err_msg=key)


def test_golden_through_every_format(golden_dir, tmp_path, released_tokenizer):
    golden, config = load_golden(golden_dir, "emma_small_public")
    want = {k: (v if v.dtype == np.int64 else v.astype(np.float32)) for k, v in golden.items()}
    variables = from_torch_state_dict(golden, config, scan_layers=True, vocab_pad_multiple=64)
    out = original.export_original(variables, config, tmp_path / "out", policies=["pretrain"],
                                   model_name="models/emma-golden", tokenizer=released_tokenizer)
    hf = out / "hf"
    assert_same_state(torch.load(hf / "pytorch_model.bin", weights_only=True), want)
    assert_same_state(torch_formats.load_safetensors(hf / "model.safetensors"), want)
    ckpt = torch.load(out / "pretrain.ckpt", weights_only=True)
    assert_same_state(ckpt["state_dict"], want, prefix="emma.")
    assert ckpt["hyper_parameters"]["model_name"] == "models/emma-golden"
    assert EmmaConfig.from_json(hf / "config.json") == config
    assert (hf / "merges.txt").read_bytes() == (released_tokenizer / "merges.txt").read_bytes()


def test_bin_keeps_ties_as_shared_storage(tmp_path, tiny_state):
    torch_formats.save_torch_bin(tmp_path / "w.bin", tiny_state)
    loaded = torch.load(tmp_path / "w.bin", weights_only=True)
    pointers = {loaded[k].data_ptr() for k in word_embedding_keys(EMMA_TINY)}
    assert len(pointers) == 1 and len(word_embedding_keys(EMMA_TINY)) == 6


@pytest.mark.parametrize("config", [EMMA_TINY, EMMA_SMALL], ids=["tiny", "small"])
def test_round_trip_ours_original_ours_is_bitwise(tmp_path, config):
    variables = from_torch_state_dict(random_state_dict(config, seed=1), config)
    out = original.export_original(variables, config, tmp_path / "out", policies=["pretrain"])
    for source, cfg in ((out / "hf", None), (out / "pretrain.ckpt", out / "heriot-watt" / "emma-base")):
        back, back_config, _ = original.import_original(source, cfg)
        assert back_config == config
        a, b = flatten(variables["params"]), flatten(back["params"])
        assert a.keys() == b.keys()
        for path in a:
            assert a[path].dtype == b[path].dtype and np.array_equal(a[path], b[path]), path


def test_ours_checkpoint_round_trip(tmp_path, tiny_state):
    variables = from_torch_state_dict(tiny_state, EMMA_TINY, scan_layers=True, vocab_pad_multiple=128)
    original.save_params_checkpoint(tmp_path / "ours", variables, EMMA_TINY, source="test")
    loaded, config = original.load_ours(tmp_path / "ours")
    assert config == EMMA_TINY
    assert_same_state(to_torch_state_dict(loaded, config), tiny_state)


def test_lightning_checkpoints_and_config_folders_per_policy(tmp_path, tiny_state):
    combined = EMMA_TINY.with_vocabulary("combined")
    with pytest.warns(UserWarning, match="7 token row"):
        state, _ = resize_state_dict(tiny_state, EMMA_TINY, "combined")
    variables = from_torch_state_dict(state, combined)
    out = original.export_original(variables, combined, tmp_path / "out", formats=["lightning"],
                                   policies=["action", "cr", "combined"], model_name="storage/emma-x")
    assert not (out / "hf").exists()
    stop = {"action": 10252, "combined": 10258}
    for policy, size in (("action", 10253), ("cr", 10258), ("combined", 10259)):
        ckpt = torch.load(out / f"{policy}.ckpt", weights_only=True)
        assert ckpt["hyper_parameters"]["model_name"] == "storage/emma-x"
        assert ckpt["pytorch-lightning_version"] == "1.5.10" and ckpt["hparams_name"] == "kwargs"
        weights = ckpt["state_dict"]
        assert len(weights) == 171 and weights["emma.lm_head.weight"].shape == (size, 8)
        assert weights["emma.final_logits_bias"].shape == (1, size)
        if policy in stop:  # <stop> keeps its trained row at the class's own id
            np.testing.assert_array_equal(weights["emma.lm_head.weight"][stop[policy]].numpy(),
                                          state["lm_head.weight"][10258])
    folders = {suffix: EmmaConfig.from_json(out / "storage" / f"emma-x{suffix}" / "config.json")
               for suffix in ("", "-action", "-cr", "-combined")}
    assert {s: c.vocab_size for s, c in folders.items()} == {"": 10252, "-action": 10253, "-cr": 10258, "-combined": 10259}
    assert all(c.replace(vocab_size=10252) == EMMA_TINY for c in folders.values())


def test_bad_inputs_are_refused_with_the_key(tmp_path, tiny_state):
    variables = from_torch_state_dict(tiny_state, EMMA_TINY)
    with pytest.raises(ValueError, match=r"unknown export format or policy \['zip'\]"):
        original.export_original(variables, EMMA_TINY, tmp_path / "a", formats=["zip"])
    with pytest.raises(ValueError, match="must be a relative path"):
        original.export_original(variables, EMMA_TINY, tmp_path / "a", model_name="/abs/emma")
    half = {k: (v.astype(np.float16) if v.dtype == np.float32 else v) for k, v in tiny_state.items()}
    with pytest.raises(ValueError, match="final_logits_bias: float16"):
        torch_formats.write_hf_files(tmp_path / "h", half, EMMA_TINY)
    with pytest.raises(ValueError, match="unknown checkpoint format '.h5'"):
        (tmp_path / "w.h5").write_bytes(b"")
        torch_formats.read_state_dict(tmp_path / "w.h5")
    out = original.export_original(variables, EMMA_TINY, tmp_path / "out", policies=["pretrain"])
    with pytest.raises(ConversionError, match="key 'emma.encoder.layers.0.fc1.weight': shape"):
        original.import_original(out / "hf", EMMA_TINY.replace(encoder_ffn_dim=16))
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "x.ckpt").write_bytes((out / "pretrain.ckpt").read_bytes())
    with pytest.raises(ValueError, match=r"no model config: none of .*lone/config.json.*lone/heriot-watt/emma-base/config.json"):
        original.import_original(lone / "x.ckpt")
    with pytest.raises(FileExistsError, match="exists"):
        original.export_original(variables, EMMA_TINY, out)


def test_failure_midway_leaves_no_output(tmp_path, tiny_state, monkeypatch):
    variables = from_torch_state_dict(tiny_state, EMMA_TINY)

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch_formats, "save_safetensors", broken)
    with pytest.raises(OSError, match="disk full"):
        original.export_original(variables, EMMA_TINY, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


LIGHTNING_MODULE = "pytorch_lightning.utilities.parsing"


def _install_fake_lightning(monkeypatch, cls):
    """Make `cls` importable as pytorch_lightning.utilities.parsing.<name> (Lightning is not installed)."""
    cls.__module__, cls.__qualname__ = LIGHTNING_MODULE, cls.__name__
    parts = LIGHTNING_MODULE.split(".")
    for i in range(1, len(parts) + 1):
        monkeypatch.setitem(sys.modules, ".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
    setattr(sys.modules[LIGHTNING_MODULE], cls.__name__, cls)


def _fake_lightning_checkpoint(path, monkeypatch, cls):
    """A .ckpt whose hyper_parameters is an instance of `cls`, a class of a module that is not installed."""
    with monkeypatch.context() as patch:
        _install_fake_lightning(patch, cls)
        hparams = cls()
        hparams["model_name"] = "x"
        torch.save({"state_dict": {"emma.w": torch.ones(2)}, "hyper_parameters": hparams}, path)


def test_lightning_attribute_dict_loads_safely(tmp_path, monkeypatch):
    class AttributeDict(dict):
        pass

    _fake_lightning_checkpoint(tmp_path / "a.ckpt", monkeypatch, AttributeDict)
    state, hparams = torch_formats.read_state_dict(tmp_path / "a.ckpt")
    assert hparams == {"model_name": "x"} and list(state) == ["w"]


def test_other_pickled_objects_need_the_explicit_flag(tmp_path, monkeypatch):
    class Exploit(dict):
        pass

    _fake_lightning_checkpoint(tmp_path / "b.ckpt", monkeypatch, Exploit)
    with pytest.raises(ValueError, match="outside the safe allow-list.*allow_unsafe_pickle"):
        torch_formats.read_state_dict(tmp_path / "b.ckpt")
    _install_fake_lightning(monkeypatch, Exploit)
    with pytest.warns(UserWarning, match="unpickling fully"):
        _, hparams = torch_formats.read_state_dict(tmp_path / "b.ckpt", allow_unsafe_pickle=True)
    assert isinstance(hparams, dict) and hparams["model_name"] == "x"


def test_safetensors_import_needs_no_torch(tmp_path, tiny_state):
    folder = tmp_path / "st"
    folder.mkdir()
    torch_formats.save_safetensors(folder / "model.safetensors", tiny_state)
    torch_formats.write_config_json(folder, EMMA_TINY)
    script = (
        "import sys; sys.modules['torch'] = None\n"
        "from emma_jax.convert import original\n"
        f"v, c, h = original.import_original({str(folder)!r})\n"
        "print(c.d_model, v['params']['final_logits_bias'].shape)\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["8", "(10252,)"]


def test_sentencepiece_tokenizer_travels_with_the_checkpoint(tmp_path, tiny_state):
    from emma_jax.data import tokenizer as tok

    rng = np.random.default_rng(0)
    words = "pick up the red mug from table open fridge door turn left right go to white cabinet".split()
    corpus = tmp_path / "corpus.txt"
    corpus.write_text("\n".join(" ".join(rng.choice(words, size=rng.integers(2, 9))) + "." for _ in range(500)))
    model = tok.train_sentencepiece(corpus, tmp_path / "sp", vocab_size=420)
    variables = from_torch_state_dict(tiny_state, EMMA_TINY)
    out = original.export_original(variables, EMMA_TINY, tmp_path / "out", policies=["pretrain"],
                                   model_name="m/emma", tokenizer=model)
    ours = tok.load_tokenizer(model, "combined")
    for folder in (out / "hf", out / "m" / "emma"):
        exported = tok.ReleasedBpeTokenizer(folder, "combined")
        for text in ("pick up the red mug <stop>.", "open fridge door <act><one_match>", "go to   white cabinet"):
            assert exported.encode(text) == ours.encode(text), (folder, text)


def test_bfloat16_and_half_files_import_as_float32(tmp_path, tiny_state):
    import ml_dtypes

    for dtype in (torch.bfloat16, torch.float16):
        path = tmp_path / f"{dtype}.bin"
        torch.save({k: (torch.from_numpy(v).to(dtype) if v.dtype == np.float32 else torch.from_numpy(v))
                    for k, v in tiny_state.items()}, path)  # fmt: skip
        state, _ = torch_formats.read_state_dict(path)
        assert state["lm_head.weight"].dtype == (ml_dtypes.bfloat16 if dtype == torch.bfloat16 else np.float16)
        params = from_torch_state_dict(state, EMMA_TINY)["params"]
        expected = torch.from_numpy(tiny_state["emma.decoder.layers.0.fc1.bias"]).to(dtype).float().numpy()
        np.testing.assert_array_equal(params["decoder"]["layers_0"]["fc1"]["bias"], expected)


def test_overwrite_replaces_the_whole_output(tmp_path, tiny_state):
    variables = from_torch_state_dict(tiny_state, EMMA_TINY)
    original.export_original(variables, EMMA_TINY, tmp_path / "out", formats=["lightning"], policies=["pretrain"])
    original.export_original(variables, EMMA_TINY, tmp_path / "out", formats=["hf"], overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["hf"]


def test_init_checkpoint_takes_what_the_converter_writes(tmp_path, tiny_state):
    """A Lightning .ckpt names its model (hyper_parameters' model_name): the config folder the
    converter wrote beside it gives the architecture and the class's vocabulary."""
    variables = from_torch_state_dict(tiny_state, EMMA_TINY)
    with pytest.warns(UserWarning, match="7 token row"):  # base weights -> the combined class
        out = original.export_original(variables, EMMA_TINY, tmp_path / "out", policies=["combined", "pretrain"])
    init = load_init_checkpoint(out / "combined.ckpt")
    assert init.config == EMMA_TINY.with_vocabulary("combined") and init.source == str(out / "combined.ckpt")
    np.testing.assert_array_equal(init.params["word_embeddings"]["embedding"][:10252],
                                  variables["params"]["word_embeddings"]["embedding"])
    assert load_init_checkpoint(out / "hf").config == EMMA_TINY  # an HF folder: its config.json
    with pytest.raises(FileNotFoundError, match="init checkpoint .*missing.ckpt does not exist"):
        load_init_checkpoint(tmp_path / "missing.ckpt")
