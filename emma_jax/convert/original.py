"""The two conversions of `launch/convert.py`: the original's files -> our parameters, and back.

Export layout (one folder, written atomically):
    OUT/hf/                      config.json, pytorch_model.bin, model.safetensors, tokenizer files
    OUT/<policy>.ckpt            a Lightning checkpoint per policy class (pretrain/action/cr/combined)
    OUT/<model_name>[-action|-cr|-combined]/   the config folders the agent resolves from model_name
Import writes our parameters as a params-only orbax checkpoint (`save_params_checkpoint`) that
`emma_jax.training.checkpoints.load_params` reads, so fine-tuning starts from it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from etils import epath

from emma_jax import files, vocabulary
from emma_jax.configs import EmmaConfig
from emma_jax.convert import torch_formats
from emma_jax.convert.torch_names import WORD_EMBEDDING_KEY, from_torch_state_dict, to_torch_state_dict
from emma_jax.convert.vocabulary_resize import resize_state_dict
from emma_jax.model.params import strip_vocabulary_padding, unstack_layers
from emma_jax.training.checkpoints import load_params
from emma_jax.training.components import InitParams

Progress = Callable[[str], None]
FORMATS = ("hf", "lightning")
HF_FOLDER = "hf"


def _quiet(_: str) -> None:
    """Progress sink that drops lines."""


def import_original(
    path: str | os.PathLike,
    config: EmmaConfig | str | os.PathLike | None = None,
    *,
    allow_unsafe_pickle: bool = False,
    scan_layers: bool = False,
    vocab_pad_multiple: int = 1,
    progress: Progress = _quiet,
) -> tuple[dict[str, Any], EmmaConfig, dict[str, Any] | None]:
    """An original checkpoint (.ckpt, .bin, .safetensors or HF folder) -> (variables, config, hyper_parameters).

    `config` is an EmmaConfig, a config.json / folder / preset name. By default: the config.json
    beside the weights, else (a Lightning .ckpt) the config folder its `hyper_parameters` name,
    `model_name` plus the suffix of the vocabulary its weights have, beside the file or under the
    working directory, as the original agent resolves it.
    """
    path = Path(path)
    progress(f"reading {path}")
    state_dict, hyper_parameters = torch_formats.read_state_dict(path, allow_unsafe_pickle=allow_unsafe_pickle)
    config = _resolve_config(path, config, hyper_parameters, state_dict)
    variables = from_torch_state_dict(
        state_dict, config, scan_layers=scan_layers, vocab_pad_multiple=vocab_pad_multiple, progress=progress
    )
    return variables, config, hyper_parameters


def _resolve_config(path: Path, config: EmmaConfig | str | os.PathLike | None,
                    hyper_parameters: Mapping[str, Any] | None, state_dict: Mapping[str, Any]) -> EmmaConfig:
    if isinstance(config, EmmaConfig):
        return config
    if config is not None:
        return torch_formats.read_config(config)
    folder = path if path.is_dir() else path.parent
    candidates = [folder]
    model_name = (hyper_parameters or {}).get("model_name")
    if isinstance(model_name, str) and model_name:
        suffix = _variant_suffix(state_dict[WORD_EMBEDDING_KEY].shape[0])
        candidates += [folder / f"{model_name}{suffix}", Path(f"{model_name}{suffix}")]
    for candidate in candidates:
        if (candidate / torch_formats.CONFIG_FILE).is_file():
            return torch_formats.read_config(candidate)
    raise ValueError(f"{path}: no model config: none of {[str(c / torch_formats.CONFIG_FILE) for c in candidates]} "
                     "exists; pass the model config (a config.json, a folder holding one, or a preset such as "
                     "emma-base-combined)")


def _variant_suffix(vocab_rows: int) -> str:
    """The config folder suffix of the policy class whose vocabulary has `vocab_rows` ids."""
    variant = vocabulary.variant_for_size(vocab_rows)
    return next(suffix for name, suffix in torch_formats.POLICIES.values() if name == variant)


def load_init_checkpoint(
    path: str | os.PathLike, config: EmmaConfig | str | os.PathLike | None = None, *, allow_unsafe_pickle: bool = False
) -> InitParams:
    """What a fine-tune starts from: a run or params folder of ours (latest step), or an original
    checkpoint (`import_original`; `config` as there). Unscanned, exactly vocab_size rows."""
    path = files.as_path(path)
    if not path.exists():
        raise FileNotFoundError(f"init checkpoint {path} does not exist")
    original = path.is_file() or any((path / name).is_file() for name in (torch_formats.SAFETENSORS_FILE, torch_formats.BIN_FILE))
    if original:
        with files.local_copy(path) as local:
            variables, model_config, _ = import_original(local, config, allow_unsafe_pickle=allow_unsafe_pickle)
        params = variables["params"]
    else:
        params, model_config = load_params(path)
    return InitParams(params, model_config, str(path))


def export_original(
    variables: Mapping[str, Any],
    config: EmmaConfig,
    output: str | os.PathLike,
    *,
    formats: Sequence[str] = FORMATS,
    policies: Sequence[str] = ("combined",),
    model_name: str = "heriot-watt/emma-base",
    tokenizer: str | os.PathLike | None = None,
    hyper_parameters: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    seed: int = 0,
    progress: Progress = _quiet,
) -> epath.Path:
    """Our variables -> the original's folder and/or Lightning checkpoints, written atomically into `output`."""
    unknown = sorted(set(formats) - set(FORMATS)) + sorted(set(policies) - set(torch_formats.POLICIES))
    if unknown:
        raise ValueError(f"unknown export format or policy {unknown}; formats are {list(FORMATS)}, "
                         f"policies {sorted(torch_formats.POLICIES)}")
    if Path(model_name).is_absolute() or ".." in Path(model_name).parts:
        raise ValueError(f"model_name {model_name!r} must be a relative path: the agent resolves it from its "
                         "working directory, and the config folders are written under the output folder")
    state_dict = to_torch_state_dict(variables, config, progress=progress)
    with torch_formats.atomic_output(output, overwrite=overwrite) as tmp:
        if "hf" in formats:
            progress(f"writing {HF_FOLDER}/ ({torch_formats.BIN_FILE}, {torch_formats.SAFETENSORS_FILE})")
            torch_formats.write_hf_files(tmp / HF_FOLDER, state_dict, config)
            if tokenizer is not None:
                torch_formats.write_tokenizer(tokenizer, tmp / HF_FOLDER)
        if "lightning" in formats:
            for policy in policies:
                progress(f"writing {policy}.ckpt")
                target = torch_formats.POLICIES[policy][0]
                resized, policy_config = resize_state_dict(state_dict, config, target, seed=seed)
                checkpoint = torch_formats.lightning_checkpoint(
                    resized, policy_config, policy=policy, model_name=model_name, hyper_parameters=hyper_parameters
                )
                _save_torch(checkpoint, tmp / f"{policy}.ckpt")
            progress(f"writing config folders {model_name}[-action|-cr|-combined]")
            torch_formats.write_config_folders(tmp / model_name, config, tokenizer=tokenizer)
    return files.as_path(output)


def _save_torch(obj: Any, path: Path) -> None:
    torch_formats.import_torch().save(obj, path)


# --- our side: params-only orbax checkpoints -----------------------------------------------------


def save_params_checkpoint(directory: str | os.PathLike, variables: Mapping[str, Any], config: EmmaConfig, *, source: str = "") -> epath.Path:
    """Our parameters as step 0 of an orbax checkpoint with the `params` and `config` items that
    `emma_jax.training.checkpoints.load_params` reads (unscanned, exactly vocab_size rows)."""
    import orbax.checkpoint as ocp

    directory = files.as_path(directory)
    if directory.exists():
        raise FileExistsError(f"{directory}: exists; choose a new folder for the converted parameters")
    params = strip_vocabulary_padding(unstack_layers(dict(variables["params"])), config.vocab_size)
    params = _to_numpy(params)
    options = ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False)
    with ocp.CheckpointManager(directory, options=options, item_names=("params", "config")) as manager:
        manager.save(0, args=ocp.args.Composite(
            params=ocp.args.PyTreeSave(params),
            config=ocp.args.JsonSave({"model": config.to_dict(), "converted_from": source}),
        ))
        manager.wait_until_finished()
    return directory


def _to_numpy(tree: Any) -> Any:
    if isinstance(tree, Mapping):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def load_ours(directory: str | os.PathLike, step: int | None = None) -> tuple[dict[str, Any], EmmaConfig]:
    """Our variables and config from a training run's (or `save_params_checkpoint`'s) orbax folder."""
    params, config = load_params(directory, step)
    return {"params": params}, config
