"""Files of the original PyTorch EMMA: pytorch_model.bin, model.safetensors, Lightning .ckpt, config folders.

Reading never unpickles arbitrary objects unless asked: `.bin` / `.ckpt` go through
`torch.load(weights_only=True)` with an allow-list for the objects Lightning puts into
`hyper_parameters`; safetensors needs no torch. Writing goes to a temporary folder that is
renamed into place only when complete (`atomic_output`), and streams tensor by tensor, so a
conversion holds at most two copies of the weights.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import struct
import tempfile
import warnings
from pathlib import Path
from typing import Any, Iterator, Mapping

import ml_dtypes
import numpy as np

from emma_jax import files, vocabulary
from emma_jax.configs import EmmaConfig, get_preset

LIGHTNING_PREFIX = "emma."
CONFIG_FILE = "config.json"
BIN_FILE = "pytorch_model.bin"
SAFETENSORS_FILE = "model.safetensors"
TORCH_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt")
# The transformers / Lightning versions the original pins (reference header and §8).
TRANSFORMERS_VERSION = "4.18.0"
LIGHTNING_VERSION = "1.5.10"

# Policy classes of the original agent: its vocabulary variant and the config folder suffix that
# the class reads next to `model_name` (reference §8b).
POLICIES: dict[str, tuple[str, str]] = {
    "pretrain": ("base", ""),  # EmmaPolicy
    "action": ("action", "-action"),  # SimBotEmmaPolicy
    "cr": ("cr", "-cr"),  # SimBotCREmmaPolicy
    "combined": ("combined", "-combined"),  # SimBotEmmaCombinedPolicy (the arena API's default)
}
# Generation hyper-parameters the fine-tuning recipes of each class use (reference §8 table).
POLICY_HYPER_PARAMETERS: dict[str, dict[str, Any]] = {
    "pretrain": {},
    "action": {"num_beams": 5, "max_generated_text_length": 25},
    "cr": {"num_beams": 2, "max_generated_text_length": 8},
    "combined": {"num_beams": 5, "max_generated_text_length": 80},
}
# Objects that Lightning checkpoints hold in `hyper_parameters`, and the harmless types that stand
# in for them when unpickling with weights_only=True.
SAFE_GLOBALS: dict[str, type] = {
    "pytorch_lightning.utilities.parsing.AttributeDict": dict,
    "lightning_fabric.utilities.data.AttributeDict": dict,
    "lightning.fabric.utilities.data.AttributeDict": dict,
    "pathlib.PosixPath": Path,
    "pathlib.WindowsPath": Path,
}


class CheckpointFileError(ValueError):
    """A checkpoint file that is truncated, is not the format its name says, or breaks its format's rules."""


def import_torch():
    """torch, or an error that says how to install the optional extra the torch formats need."""
    try:
        import torch
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "reading or writing PyTorch files (.bin, .pt, .ckpt) needs torch: pip install -e \".[torch]\""
        ) from None
    return torch


# --- reading ---------------------------------------------------------------------------------


def load_torch_file(path: str | os.PathLike, *, allow_unsafe_pickle: bool = False) -> Any:
    """`torch.load` on CPU with weights_only=True and the Lightning allow-list.

    With `allow_unsafe_pickle` the file is unpickled fully (it can run arbitrary code), with a warning.
    A file torch cannot read (truncated, or not written by `torch.save`) raises `CheckpointFileError`.
    """
    torch = import_torch()
    path = Path(path)
    if allow_unsafe_pickle:
        warnings.warn(f"{path}: unpickling fully (weights_only=False); this runs code from the file, "
                      "use it only on files you trust", stacklevel=2)
        return torch.load(path, map_location="cpu", weights_only=False)
    stand_ins = [(stand_in, name) for name, stand_in in SAFE_GLOBALS.items()]
    try:
        with torch.serialization.safe_globals(stand_ins):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, OSError, KeyError, EOFError, ...
        if "Weights only load failed" in str(e) and _unpickling_culprit(str(e)):
            raise ValueError(
                f"{path}: holds objects outside the safe allow-list ({_unpickling_culprit(str(e))}); "
                "pass allow_unsafe_pickle=True (--allow_unsafe_pickle) to unpickle it fully, "
                "only if you trust the file"
            ) from None
        raise CheckpointFileError(
            f"{path}: not a readable torch checkpoint: truncated, or not a file torch.save wrote ({_first_line(e)})"
        ) from None


def _first_line(error: Exception) -> str:
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0] if lines else ''}"


def _unpickling_culprit(message: str) -> str | None:
    """The global or class that torch's weights-only unpickler refused, if its message names one."""
    found = re.search(r"GLOBAL (\S+)", message) or re.search(r"got (<class [^>]+>)", message)
    return f"found {found.group(1)}" if found else None


def torch_to_numpy(tensor: Any) -> np.ndarray:
    """A CPU torch tensor as numpy, bfloat16 included (as ml_dtypes.bfloat16), sharing memory."""
    torch = import_torch()

    tensor = tensor.detach().cpu()
    if tensor.dtype == torch.bfloat16:
        return tensor.view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return tensor.numpy()


# safetensors dtype -> bytes per element; the header cap is the safetensors library's own.
_SAFETENSORS_ITEMSIZES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1,
                          "U64": 8, "U32": 4, "U16": 2, "U8": 1, "BOOL": 1}
MAX_SAFETENSORS_HEADER_BYTES = 100_000_000


def safetensors_problem(path: str | os.PathLike) -> str | None:
    """Why a file is not a well-formed safetensors file (header size, JSON, each tensor's dtype,
    shape and byte range, the ranges tiling the data exactly), or None; read before the library is."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        prefix = f.read(8)
        if len(prefix) < 8:
            return f"{size} bytes: too short for a safetensors header"
        header_bytes = struct.unpack("<Q", prefix)[0]
        if header_bytes > min(size - 8, MAX_SAFETENSORS_HEADER_BYTES):
            return f"declares a header of {header_bytes} bytes in a file of {size} (truncated, or not safetensors)"
        try:
            header = json.loads(f.read(header_bytes))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as error:
            return f"header is not JSON ({error})"
    if not isinstance(header, dict):
        return "header is not a JSON object"
    ranges = []
    for key, entry in header.items():
        if key == "__metadata__":
            if not (isinstance(entry, dict) and all(isinstance(v, str) for v in entry.values())):
                return "__metadata__ must map strings to strings"
            continue
        problem = _safetensors_entry_problem(entry, size - 8 - header_bytes)
        if problem:
            return f"tensor {key!r}: {problem}"
        ranges.append(tuple(entry["data_offsets"]))
    end = 0
    for begin, stop in sorted(ranges):
        if begin != end:
            return f"tensor data leaves a gap or overlaps at byte {begin} (expected {end})"
        end = stop
    if 8 + header_bytes + end != size:
        return f"tensors end at data byte {end}, but the file holds {size - 8 - header_bytes} (truncated or padded)"
    return None


def _safetensors_entry_problem(entry: Any, data_bytes: int) -> str | None:
    if not isinstance(entry, dict) or entry.get("dtype") not in _SAFETENSORS_ITEMSIZES:
        return f"expected {{dtype, shape, data_offsets}} with dtype one of {sorted(_SAFETENSORS_ITEMSIZES)}"
    shape, offsets = entry.get("shape"), entry.get("data_offsets")
    if not (isinstance(shape, list) and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        return f"shape {shape!r} is not a list of non-negative integers"
    if not (isinstance(offsets, list) and len(offsets) == 2 and all(type(o) is int for o in offsets)
            and 0 <= offsets[0] <= offsets[1]):
        return f"data_offsets {offsets!r} are not [begin, end] with 0 <= begin <= end"
    itemsize = _SAFETENSORS_ITEMSIZES[entry["dtype"]]
    if math.prod(n for n in shape if n) * itemsize > data_bytes:  # numpy cannot hold it even when empty
        return f"shape {shape} does not fit in the file's {data_bytes} bytes of tensor data"
    nbytes = math.prod(shape) * itemsize
    if offsets[1] - offsets[0] != nbytes:
        return f"shape {shape} of {entry['dtype']} needs {nbytes} bytes, data_offsets give {offsets[1] - offsets[0]}"
    return None


def load_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All tensors of a safetensors file, without torch; a malformed file raises `CheckpointFileError`."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    problem = safetensors_problem(path)
    if problem:
        raise CheckpointFileError(f"{path}: not a valid safetensors file: {problem}")
    try:
        return load_file(str(path))
    except SafetensorError as error:
        raise CheckpointFileError(f"{path}: not a valid safetensors file: {error}") from None


def strip_lightning_prefix(state_dict: Mapping[str, Any], path: str | os.PathLike = "<state dict>") -> dict[str, Any]:
    """A Lightning module's state dict (`emma.` + key) -> the plain model keys."""
    wrong = [k for k in state_dict if not k.startswith(LIGHTNING_PREFIX)]
    if wrong:
        raise ValueError(f"{path}: Lightning state dict keys must start with {LIGHTNING_PREFIX!r}; "
                         f"{len(wrong)} do not, e.g. {wrong[:3]}")
    return {k[len(LIGHTNING_PREFIX) :]: v for k, v in state_dict.items()}


def read_state_dict(path: str | os.PathLike, *, allow_unsafe_pickle: bool = False) -> tuple[dict[str, np.ndarray], dict[str, Any] | None]:
    """The plain state dict (numpy) of a .bin / .ckpt / .safetensors file or HF folder, and the
    Lightning `hyper_parameters` (None for other formats)."""
    path = Path(path)
    if path.is_dir():
        for name in (SAFETENSORS_FILE, BIN_FILE):
            if (path / name).is_file():
                return read_state_dict(path / name, allow_unsafe_pickle=allow_unsafe_pickle)
        raise FileNotFoundError(f"{path}: folder holds neither {SAFETENSORS_FILE} nor {BIN_FILE}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    if path.suffix == ".safetensors":
        return load_safetensors(path), None
    if path.suffix not in TORCH_SUFFIXES:
        raise ValueError(f"{path}: unknown checkpoint format {path.suffix!r}; expected .safetensors, "
                         f"{', '.join(TORCH_SUFFIXES)} or an HF folder")
    content = load_torch_file(path, allow_unsafe_pickle=allow_unsafe_pickle)
    hyper_parameters = None
    if path.suffix == ".ckpt" or (isinstance(content, Mapping) and "state_dict" in content):
        if "state_dict" not in content:
            raise ValueError(f"{path}: a Lightning checkpoint needs a top-level 'state_dict'; "
                             f"found keys {sorted(content)[:10]}")
        hyper_parameters = dict(content.get("hyper_parameters") or {})
        content = strip_lightning_prefix(content["state_dict"], path)
    return _tensors_to_numpy(content, path), hyper_parameters


def _tensors_to_numpy(content: Any, path: Path) -> dict[str, np.ndarray]:
    torch = import_torch()

    if not isinstance(content, Mapping):
        raise ValueError(f"{path}: expected a state dict (a mapping of names to tensors), got {type(content).__name__}")
    not_tensors = [f"{k} ({type(v).__name__})" for k, v in content.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise ValueError(f"{path}: state dict values must be tensors; not tensors: {not_tensors[:5]}")
    return {k: torch_to_numpy(v) for k, v in content.items()}


def read_config(path: str | os.PathLike) -> EmmaConfig:
    """An EmmaConfig from a released config.json, a folder holding one, or a preset name."""
    p = Path(path)
    if p.is_dir():
        p = p / CONFIG_FILE
    if p.is_file():
        return EmmaConfig.from_json(p)
    if str(path).startswith("emma-"):
        return get_preset(str(path))
    raise FileNotFoundError(f"{path}: neither a config.json, a folder with one, nor a preset name (emma-tiny, ...)")


# --- writing ---------------------------------------------------------------------------------


@contextlib.contextmanager
def atomic_output(target: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """A temporary folder beside `target`, renamed to it only if the block completes. For a bucket
    (`gs://...`), a local temporary folder copied there when the block completes."""
    if files.is_url(target):
        remote = files.as_path(target)
        if remote.exists() and not overwrite:
            raise FileExistsError(f"{remote}: exists; pass overwrite=True (--overwrite) to replace it")
        with tempfile.TemporaryDirectory() as local:
            yield Path(local)
            if remote.exists():
                remote.rmtree()
            files.copy_tree(local, remote)
        return
    target = Path(target)
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target}: exists; pass overwrite=True (--overwrite) to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        yield tmp
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            target.rename(old)
            tmp.rename(target)
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        else:
            tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _torch_tensors(state_dict: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """numpy -> torch without copying; keys holding the same array share one tensor (one storage)."""
    torch = import_torch()

    shared: dict[int, Any] = {}
    out = {}
    for key, value in state_dict.items():
        if id(value) not in shared:
            shared[id(value)] = torch.from_numpy(np.ascontiguousarray(value))
        out[key] = shared[id(value)]
    return out


def save_torch_bin(path: str | os.PathLike, state_dict: Mapping[str, np.ndarray]) -> None:
    """`pytorch_model.bin`: torch.save of the state dict (tied keys stored once, as torch does)."""
    torch = import_torch()

    torch.save(_torch_tensors(state_dict), path)


_SAFETENSORS_DTYPES = {
    np.dtype(np.float32): "F32",
    np.dtype(np.float16): "F16",
    np.dtype(ml_dtypes.bfloat16): "BF16",
    np.dtype(np.int64): "I64",
    np.dtype(np.int32): "I32",
}


def save_safetensors(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], metadata: Mapping[str, str] | None = None) -> None:
    """A safetensors file written tensor by tensor (no second copy of the weights in memory).

    Tied keys are written as separate tensors: safetensors cannot share storage.
    """
    header: dict[str, Any] = {"__metadata__": dict(metadata or {"format": "pt"})}
    offset = 0
    for key, value in arrays.items():
        if value.dtype not in _SAFETENSORS_DTYPES:
            raise ValueError(f"{key}: dtype {value.dtype} cannot be written to safetensors; "
                             f"expected one of {sorted(map(str, _SAFETENSORS_DTYPES))}")
        header[key] = {"dtype": _SAFETENSORS_DTYPES[value.dtype], "shape": list(value.shape),
                       "data_offsets": [offset, offset + value.nbytes]}
        offset += value.nbytes
    encoded = json.dumps(header, separators=(",", ":")).encode()
    encoded += b" " * (-len(encoded) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for value in arrays.values():
            f.write(np.ascontiguousarray(value).reshape(-1).view(np.uint8).data)  # bfloat16 has no buffer format


def released_config_dict(config: EmmaConfig) -> dict[str, Any]:
    """config.json as `save_pretrained` of the pinned transformers writes it."""
    values = config.to_released_dict()
    values.update(transformers_version=TRANSFORMERS_VERSION, torch_dtype="float32")
    return dict(sorted(values.items()))


def write_config_json(folder: Path, config: EmmaConfig) -> None:
    (folder / CONFIG_FILE).write_text(json.dumps(released_config_dict(config), indent=2) + "\n")


def check_agent_dtypes(state_dict: Mapping[str, np.ndarray]) -> None:
    """The agent's modules are float32 with int64 buffers; refuse anything else, naming the keys."""
    bad = [f"{k}: {v.dtype}" for k, v in state_dict.items()
           if v.dtype not in (np.dtype(np.float32), np.dtype(np.int64))]
    if bad:
        raise ValueError(f"the original agent takes float32 weights and int64 buffers; got {bad[:5]}"
                         f"{' ...' if len(bad) > 5 else ''}")


def write_tokenizer(source: str | os.PathLike, folder: Path) -> None:
    """Tokenizer files the original's `AutoTokenizer` loads and that encode as ours (base vocabulary;
    the agent adds a variant's tokens itself): the released files are copied, a sentencepiece model
    is exported as an equivalent `tokenizer.json` (see `emma_jax.data.tokenizer`)."""
    from emma_jax.data.tokenizer import export_hf_tokenizer_files, load_tokenizer

    export_hf_tokenizer_files(load_tokenizer(source, "base"), folder)


def write_hf_files(folder: Path, state_dict: Mapping[str, np.ndarray], config: EmmaConfig, *, safetensors: bool = True) -> None:
    """Into `folder`: what `EmmaForConditionalGeneration.from_pretrained` loads (config.json and weights)."""
    check_agent_dtypes(state_dict)
    folder.mkdir(parents=True, exist_ok=True)
    write_config_json(folder, config)
    save_torch_bin(folder / BIN_FILE, state_dict)
    if safetensors:
        save_safetensors(folder / SAFETENSORS_FILE, state_dict)


def policy_config(config: EmmaConfig, policy: str) -> EmmaConfig:
    """The config the agent's `policy` class builds: the same architecture, that class's vocabulary."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy class {policy!r}; expected one of {sorted(POLICIES)}")
    return config.with_vocabulary(POLICIES[policy][0])


def lightning_checkpoint(
    state_dict: Mapping[str, np.ndarray],
    config: EmmaConfig,
    *,
    policy: str,
    model_name: str,
    hyper_parameters: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The dict `Policy.load_from_checkpoint` takes: `emma.`-prefixed weights and `hyper_parameters`."""
    want = policy_config(config, policy).vocab_size
    if config.vocab_size != want:
        raise ValueError(f"the {policy!r} policy class has vocabulary {want}, the weights have "
                         f"{config.vocab_size}; resize the vocabulary first")
    check_agent_dtypes(state_dict)
    hparams = {"model_name": model_name, **POLICY_HYPER_PARAMETERS[policy], **(hyper_parameters or {})}
    return {
        "state_dict": {LIGHTNING_PREFIX + k: v for k, v in _torch_tensors(state_dict).items()},
        "hyper_parameters": hparams,
        "hparams_name": "kwargs",
        "epoch": 0,
        "global_step": 0,
        "pytorch-lightning_version": LIGHTNING_VERSION,
    }


def write_config_folders(root: Path, config: EmmaConfig, *, tokenizer: str | os.PathLike | None = None) -> None:
    """The folders the agent resolves from `model_name` X (here `root`): `X` (with the tokenizer),
    `X-action`, `X-cr`, `X-combined`, each a config.json with that class's vocabulary."""
    for policy, (_, suffix) in POLICIES.items():
        folder = root.with_name(root.name + suffix)
        folder.mkdir(parents=True, exist_ok=True)
        write_config_json(folder, policy_config(config, policy))
        if policy == "pretrain" and tokenizer is not None:
            write_tokenizer(tokenizer, folder)


def variant_of(config: EmmaConfig) -> str:
    """The vocabulary variant a config's vocab_size belongs to (base, action, cr, combined)."""
    for name, variant in vocabulary.VARIANTS.items():
        if variant.vocab_size == config.vocab_size:
            return name
    sizes = {name: v.vocab_size for name, v in vocabulary.VARIANTS.items()}
    raise ValueError(f"vocab_size {config.vocab_size} is none of the original's vocabularies {sizes}")
