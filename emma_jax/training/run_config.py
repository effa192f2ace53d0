"""The run configuration: one locked ml_collections tree that every configs/*.py file starts from.

`default_config()` lists every key a run accepts, so a config file or a `--config.a.b=x` override
naming an unknown key fails at once; `validate` checks a finished config (unknown keys in any
sub-tree, values that cannot work together) before anything is built; `check_resumed_config`
refuses to resume a workdir's checkpoints with changes outside `SAFE_TO_CHANGE`.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import logging
from typing import Any, Iterable, Mapping

import ml_collections

from emma_jax.configs import EmmaConfig, get_preset
from emma_jax.data.batch import DOWNSTREAM_TASK_NAMES, PRETRAINING_TASK_NAMES
from emma_jax.data.tasks.downstream import downstream_settings
from emma_jax.errors import RunError
from emma_jax.model.attention import ATTENTION_CHOICES
from emma_jax.model.runtime import WEIGHT_FORMATS
from emma_jax.training.downstream_data import DOWNSTREAM_SOURCES
from emma_jax.training.nlvr2_data import NLVR2_SOURCES, nlvr2_settings
from emma_jax.training.optimizer import DECAY_MASKS, SCHEDULES, OptimizerConfig
from emma_jax.training.parallel import RULE_PRESETS

logger = logging.getLogger(__name__)

PARALLEL_MODES = ("jit", "pmap")
DATA_SOURCES = ("synthetic", "generated", "tfds") + DOWNSTREAM_SOURCES + NLVR2_SOURCES
MIXING = ("example", "epoch", "batch")
DTYPES = ("float32", "bfloat16")
DTC_RECIPES = ("paper", "original")  # configs/dtc_*.py: the paper's settings, or the original's


EVALUATOR_KINDS = ("loss", "generation", "dtc")


@dataclasses.dataclass(frozen=True)
class EvaluatorSpec:
    """One entry of `config.evals`. The decoding settings (all but `name` and `kind`) apply to the
    decoding kinds; 0 in `num_beams` / `max_length` means the source's default (beams: 1, or
    `downstream.num_beams`; decoder length with its start token: the target length + 1)."""

    name: str
    kind: str
    num_beams: int = 0
    max_length: int = 0
    min_length: int = 0
    length_penalty: float = 1.0
    samples_per_task: int = 5  # predictions per task in eval/<label>_step<N>_samples.{txt,html}
    weight_format: str = "float"  # "int8": decode with int8 weights (decoding.prepare), to see what it changes

    def label(self, split: str) -> str:
        """The split name its files and scalars carry: `split`, or `split-name` for an evaluator
        not named after its kind (e.g. a second decoding of the same split)."""
        return split if self.name == self.kind else f"{split}-{self.name}"


_SPEC_SETTINGS = tuple(f.name for f in dataclasses.fields(EvaluatorSpec) if f.name not in ("name", "kind"))


def evaluator(kind: str, **settings) -> dict[str, Any]:
    """A `config.evals` entry: `kind` and, for the decoding kinds, every setting (defaults unless given)."""
    if kind == "loss":
        return {"kind": kind, **settings}
    defaults = {f.name: f.default for f in dataclasses.fields(EvaluatorSpec) if f.name in _SPEC_SETTINGS}
    return {"kind": kind, **defaults, **settings}


def _evaluator_problems(config: ml_collections.ConfigDict) -> list[str]:
    """What is wrong with `config.evals`: kinds, setting names, kinds the data source cannot feed."""
    problems = []
    downstream = config.data.source in DOWNSTREAM_SOURCES
    for name, entry in config.evals.items():
        where = f"evals.{name}"
        if not isinstance(entry, (Mapping, ml_collections.ConfigDict)) or entry.get("kind") not in EVALUATOR_KINDS:
            kind = entry.get("kind") if isinstance(entry, (Mapping, ml_collections.ConfigDict)) else entry
            problems.append(f"{where} must be a dict with kind one of {EVALUATOR_KINDS}, got kind {kind!r}")
            continue
        kind = entry["kind"]
        allowed = () if kind == "loss" else _SPEC_SETTINGS
        for key in sorted(set(entry.keys()) - {"kind", *allowed}):
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            problems.append(f"{where}: unknown setting {key!r} for kind {kind!r}{hint}; settings: {list(allowed)}")
        if kind == "generation" and downstream:
            problems.append(f"{where}: kind 'generation' scores the pretraining and NLVR2 tasks; a DTC run ({config.data.source}) uses kind 'dtc'")
        if kind == "dtc" and not downstream:
            problems.append(f"{where}: kind 'dtc' needs a DTC data.source {DOWNSTREAM_SOURCES}, got {config.data.source!r}")
        for key in ("num_beams", "max_length", "min_length", "samples_per_task"):
            if entry.get(key, 0) < 0:
                problems.append(f"{where}.{key} must be >= 0, got {entry[key]}")
        if entry.get("weight_format", "float") not in WEIGHT_FORMATS:
            problems.append(f"{where}.weight_format must be one of {WEIGHT_FORMATS}, got {entry['weight_format']!r}")
    return problems


def evaluator_specs(config: ml_collections.ConfigDict) -> list[EvaluatorSpec]:
    """`config.evals` as specs (validate checks them first): the loss first, then by kind and name."""
    specs = [EvaluatorSpec(name=name, **dict(entry)) for name, entry in config.evals.items()]
    return sorted(specs, key=lambda s: (EVALUATOR_KINDS.index(s.kind), s.name))


def default_config() -> ml_collections.ConfigDict:
    """Every key of a run with its default (the tiny synthetic run); locked against new keys."""
    c = ml_collections.ConfigDict()
    c.model = dict(
        preset="emma-tiny",  # emma-tiny/-small/-base, optionally -action/-cr/-combined
        overrides={},  # EmmaConfig fields to change, e.g. {"dropout": 0.0}
        dtype="float32",  # compute dtype
        param_dtype="float32",
        scan_layers=False,
        remat=False,  # recompute each layer's activations in the backward pass (less memory, more time)
        attention_impl="auto",  # encoder attention: "dense", "banded" (O(S·window)) or "auto" (by length)
        vocab_pad_multiple=1,  # round the vocabulary up so a sharded vocab axis divides
    )
    c.data = dict(
        # "synthetic": a fixed pool of random token examples (tests); "generated": instances made
        # from the seed, through the seven pretraining tasks; "tfds": a dataset under `dir`;
        # "simbot": the DTC tasks on the `downstream` databases and features; "generated_simbot":
        # DTC instructions made from the seed (emma_jax.training.downstream_data).
        source="synthetic",
        num_examples=64,  # synthetic examples / generated instances for training
        num_validation_examples=16,
        num_frames=2,  # synthetic: frames and objects of the one bucket
        num_objects=8,
        text_length=12,
        target_length=8,
        seed=0,
        dir="",  # tfds: the folder launch/build_dataset.py wrote
        train_split="train",
        validation_split="validation",
        tokenizer="",  # released BPE folder or sentencepiece .model; generated: trained if empty
        tasks=PRETRAINING_TASK_NAMES,
        bucket_frames=(1,),  # one bucket per frame count, objects_per_frame regions each
        objects_per_frame=36,
        cap_ratio=3.0,  # R of the capped temperature sampler (0: uncapped)
        temperature=1.0,
        mixing="example",  # "example", "epoch" (the original's capped mode) or "batch"
        num_workers=0,  # grain worker processes making batches (0: threads of this process)
    )
    c.train = dict(
        batch_size=8,  # global batch
        num_steps=100,
        seed=0,
        label_smoothing=0.0,
        grad_accum_steps=1,
        log_every=10,
        eval_every=50,  # validation loss every N steps (0: never)
        checkpoint_every=50,
        keep_checkpoints=3,
    )
    # What the loop runs every train.eval_every steps and at the end, and launch/eval.py runs on a
    # checkpoint (emma_jax.training.evaluators): name -> {"kind": ..., settings}. Kinds: "loss"
    # (validation loss per task), "generation" (decode the validation split and score every
    # pretraining or NLVR2 task against its references), "dtc" (CR / AE / VG of a DTC run).
    # Decoding kinds take the EvaluatorSpec fields; `evaluator` writes them all, so that each can
    # be overridden on the command line (--config.evals.generation.num_beams=4).
    c.evals = {"loss": evaluator("loss")}
    c.optimizer = dict(
        peak_learning_rate=1e-4,
        schedule_steps=0,  # length of the warm-up + decay schedule; 0: train.num_steps
        warmup_steps=0.05,  # < 1: a fraction of the schedule
        b1=0.9,
        b2=0.999,
        eps=1e-8,
        weight_decay=0.01,
        decay_mask="original",  # or "conventional"
        schedule="linear",  # HF's names: "linear", "constant_with_warmup", "constant"
        clip_norm=1.0,
        freeze_pad_row=False,  # the original trains the pad row (its tied LM head's gradient); True fixes it
    )
    c.downstream = downstream_settings()  # the DTC recipes' settings (configs/dtc_*.py)
    c.nlvr2 = nlvr2_settings()  # data.source nlvr2 / generated_nlvr2 (emma_jax.training.nlvr2_data)
    c.parallel = dict(
        mode="jit",  # jit over a (data, model) mesh, or pmap data parallelism
        data=-1,  # data-parallel size; -1: all devices the model axis leaves
        model=1,
        rules="data_parallel",  # a preset of emma_jax.training.parallel.RULE_PRESETS
    )
    # JAX's persistent compilation cache (emma_jax.compilation_cache): a directory where the
    # launchers keep compiled programs, so a restarted run or evaluation skips recompiling. "": off.
    c.compilation_cache_dir = ""
    c.lock()
    c.model.overrides.unlock()  # any EmmaConfig field; checked by EmmaConfig.from_dict
    c.evals.unlock()  # config files add evaluators; checked by evaluator_specs
    return c


def dtc_config(preset: str, recipe: str, **downstream) -> ml_collections.ConfigDict:
    """The start of a DTC recipe (configs/dtc_*.py): `preset` fine-tuned as the paper does (10K
    steps, batch 256, AdamW 1e-4, weight decay 0.01, 1K warm-up, label smoothing 0.1) on the
    `simbot` source, with these `downstream` settings. `recipe` ("paper" or "original") is checked here; the recipe file applies
    the original's differences."""
    if recipe not in DTC_RECIPES:
        raise ValueError(f"unknown recipe {recipe!r}; expected one of {DTC_RECIPES}")
    c = default_config()
    c.model.preset = preset
    c.data.source = "simbot"  # with downstream.train_db/valid_db/features_dir/arena_definitions, data.tokenizer
    c.train.num_steps, c.train.batch_size, c.train.label_smoothing = 10_000, 256, 0.1
    c.optimizer.peak_learning_rate, c.optimizer.warmup_steps, c.optimizer.weight_decay = 1e-4, 1_000, 0.01
    c.downstream.update(downstream_settings(**downstream))
    return c


# What a resumed run may change without --allow_config_change: where it runs (the mesh, a device
# count), the input workers, how long it runs, how often it logs, evaluates and checkpoints (a
# schedule that follows train.num_steps stretches with it) and what it evaluates. Prefixes of
# dotted keys; every other key changes shapes or what a step computes.
SAFE_TO_CHANGE = (
    "parallel",
    "model.attention_impl",  # the same attention, computed another way
    "model.remat",  # the same gradients, recomputed
    "data.num_workers",
    "train.num_steps",
    "train.log_every",
    "train.eval_every",
    "train.checkpoint_every",
    "train.keep_checkpoints",
    "evals",
    "optimizer.schedule_steps",
    "downstream.init_checkpoint",  # read by a fresh run only
    "compilation_cache_dir",
)


def flat_config(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{dotted key: value} of a config as JSON holds it (tuples are lists)."""
    flat = {}
    for key, value in tree.items():
        if isinstance(value, Mapping) and value:
            flat.update(flat_config(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def config_changes(saved: Mapping[str, Any], config: ml_collections.ConfigDict) -> dict[str, tuple[Any, Any]]:
    """{key: (saved value, value now)} for every key whose value differs. A key the saved config
    lacks (saved by an older version) counts as its default; one it has beyond the keys of now
    counts only inside a free-form dict (`model.overrides`)."""
    now = flat_config(json.loads(config.to_json()))
    before = {**flat_config(json.loads(default_config().to_json())), **flat_config(saved)}
    dropped = [k for k in before if k not in now and k.rpartition(".")[0] in now]
    return {k: (before.get(k), now.get(k)) for k in [*now, *dropped] if before.get(k) != now.get(k)}


def _covered(key: str, prefixes: Iterable[str]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


def unsafe_changes(changes: Mapping[str, tuple[Any, Any]], allowed: Iterable[str] = ()) -> dict[str, tuple[Any, Any]]:
    """The changes neither SAFE_TO_CHANGE nor `allowed` (dotted keys or their prefixes) cover."""
    allowed = tuple(allowed)
    return {k: v for k, v in changes.items() if not _covered(k, SAFE_TO_CHANGE + allowed)}


def _unknown_keys(config: Any, reference: Any, prefix: str = "") -> list[str]:
    unknown = []
    for key in config.keys():
        name = f"{prefix}{key}"
        if key not in reference:
            unknown.append(name)
        elif isinstance(reference[key], ml_collections.ConfigDict) and key not in ("overrides", "evals"):
            unknown += _unknown_keys(config[key], reference[key], name + ".")
    return unknown


def model_config(config: ml_collections.ConfigDict) -> EmmaConfig:
    """The EmmaConfig of a run: the preset with `model.overrides` applied (unknown fields refused)."""
    base = get_preset(config.model.preset)
    return EmmaConfig.from_dict({**base.to_dict(), **dict(config.model.overrides)}, strict=True)


def optimizer_config(config: ml_collections.ConfigDict, vocab_size: int) -> OptimizerConfig:
    o = config.optimizer
    return OptimizerConfig(
        peak_learning_rate=o.peak_learning_rate,
        total_steps=o.schedule_steps or config.train.num_steps,
        warmup_steps=o.warmup_steps,
        b1=o.b1,
        b2=o.b2,
        eps=o.eps,
        weight_decay=o.weight_decay,
        decay_mask=o.decay_mask,
        schedule=o.schedule,
        clip_norm=o.clip_norm,
        freeze_pad_row=o.freeze_pad_row,
        vocab_size=vocab_size,
    )


def _length_problems(config: ml_collections.ConfigDict, model: EmmaConfig) -> list[str]:
    """Text and target lengths the model's position tables cannot hold."""
    if config.data.source in DOWNSTREAM_SOURCES:
        text, target = "downstream.max_text_tokens", "downstream.max_target_tokens"
        lengths = {text: config.downstream.max_text_tokens, target: config.downstream.max_target_tokens}
    else:
        text, target = "data.text_length", "data.target_length"
        lengths = {text: config.data.text_length, target: config.data.target_length}
    limits = {text: model.max_encoder_position_embeddings, target: model.max_decoder_position_embeddings}
    return [
        f"{key} {lengths[key]} exceeds the model's {limits[key]} {'encoder' if key == text else 'decoder'} positions "
        f"({config.model.preset})"
        for key in (text, target)
        if lengths[key] is not None and lengths[key] > limits[key]
    ]


def validate(config: ml_collections.ConfigDict) -> None:
    """Raise ValueError naming every problem: unknown keys, bad choices, impossible sizes."""
    problems = [f"unknown config key {k!r}" for k in _unknown_keys(config, default_config())]
    if problems:
        raise ValueError("; ".join(problems))
    choices = {
        "optimizer.decay_mask": (config.optimizer.decay_mask, DECAY_MASKS),
        "optimizer.schedule": (config.optimizer.schedule, SCHEDULES),
        "parallel.mode": (config.parallel.mode, PARALLEL_MODES),
        "data.source": (config.data.source, DATA_SOURCES),
        "data.mixing": (config.data.mixing, MIXING),
        "model.dtype": (config.model.dtype, DTYPES),
        "model.param_dtype": (config.model.param_dtype, DTYPES),
        "model.attention_impl": (config.model.attention_impl, ATTENTION_CHOICES),
    }
    for name, (value, allowed) in choices.items():
        if value not in allowed:
            problems.append(f"{name} must be one of {allowed}, got {value!r}")
    if isinstance(config.parallel.rules, str) and config.parallel.rules not in RULE_PRESETS:
        problems.append(f"parallel.rules must be one of {sorted(RULE_PRESETS)} or a list of pairs, got {config.parallel.rules!r}")
    for name in ("batch_size", "num_steps", "grad_accum_steps", "log_every", "checkpoint_every", "keep_checkpoints"):
        if config.train[name] <= 0:
            problems.append(f"train.{name} must be positive, got {config.train[name]}")
    if config.data.source in DOWNSTREAM_SOURCES:
        unknown = sorted(set(config.downstream.tasks) - set(DOWNSTREAM_TASK_NAMES))
        if unknown or not config.downstream.tasks:
            problems.append(f"downstream.tasks must be some of {DOWNSTREAM_TASK_NAMES}, got {list(config.downstream.tasks)}")
        if config.downstream.max_frames < 1:
            problems.append(f"downstream.max_frames must be positive, got {config.downstream.max_frames}")
    problems += _evaluator_problems(config)
    if config.parallel.mode == "pmap" and config.parallel.model != 1:
        problems.append("parallel.mode='pmap' is data parallel only: parallel.model must be 1")
    try:
        model = model_config(config)
        optimizer_config(config, vocab_size=1)
    except ValueError as error:
        problems.append(str(error))
    else:
        problems += _length_problems(config, model)
    if problems:
        raise ValueError("invalid run config: " + "; ".join(problems))


class ConfigMismatchError(RunError):
    """A workdir's checkpoints were saved with another config than the one requested."""


def check_resumed_config(
    config: ml_collections.ConfigDict, directory: Any, allowed: tuple[str, ...], step: int, saved: dict
) -> None:
    """Refuse to resume `step` when `config` changes keys outside SAFE_TO_CHANGE and `allowed`."""
    changes = config_changes(saved.get("run", {}), config)
    refused = unsafe_changes(changes, allowed)
    if refused:
        listed = ", ".join(f"{k} {old!r} -> {new!r}" for k, (old, new) in refused.items())
        raise ConfigMismatchError(
            f"{directory} holds checkpoints (latest step {step}) of a run with another config: {listed}. "
            f"Nothing was changed. Use another --workdir, or resume with the new values: "
            f"--allow_config_change={','.join(refused)}"
        )
    for key, (old, new) in changes.items():
        logger.info("resuming with %s %r (was %r)", key, new, old)

