"""The evaluators a run config lists (`config.evals`): the training loop runs them on the
validation split every `train.eval_every` steps, and launch/eval.py runs the same objects on a
checkpoint. Each is `(step, params) -> Outcome`: flat scalars and, for the decoding kinds, the
report whose metrics, samples and HTML are written under `eval/`.

- `ValidationLoss` ("loss"): the loss per task, without dropout;
- `Generation` ("generation"): decode every pretraining / NLVR2 validation row and score its task
  against the references that travelled with it (emma_jax.evaluation.evaluate);
- `DtcGeneration` ("dtc"): CR accuracy and macro F1 with the forced first tokens, AE prompted with
  the gold past actions, VG; each also per mission type (emma_jax.evaluation.downstream).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
from typing import Any, Callable, Protocol, Sequence

import jax
import ml_collections
import numpy as np

from emma_jax import files
from emma_jax.data.batch import EvalBatches
from emma_jax.data.pipeline import Batch
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tokenizer import Tokenizer
from emma_jax.evaluation import decoding, evaluate
from emma_jax.evaluation import downstream as dtc
from emma_jax.model import Emma
from emma_jax.training import parallel, report
from emma_jax.training.downstream_data import DOWNSTREAM_SOURCES, validation_examples
from emma_jax.training.losses import LossTerms
from emma_jax.training.pretraining_data import run_tokenizer
from emma_jax.training.run_config import EvaluatorSpec, evaluator_specs
from emma_jax.training.step import eval_step

logger = logging.getLogger(__name__)

DECODING_KINDS = ("generation", "dtc")


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What one evaluator measured: flat scalars, and the decoding kinds' report."""

    scalars: dict[str, float]
    report: evaluate.EvalReport | None = None


class Evaluator(Protocol):
    name: str

    def __call__(self, step: int, params: Any) -> Outcome: ...


def loss_line(scalars: dict[str, float]) -> str:
    """`ValidationLoss` scalars in one console line: the mean, then each task's."""
    if "val/loss" not in scalars:
        return "no validation batches"
    tasks = ", ".join(f"{k.removeprefix('val/loss/')} {v:.4f}" for k, v in sorted(scalars.items()) if k.startswith("val/loss/"))
    return f"validation loss {scalars['val/loss']:.4f}" + (f" (per task: {tasks})" if tasks else "")


def write_loss(scalars: dict[str, float], workdir: Any, split: str, step: int) -> str:
    """launch/eval.py's record of a `ValidationLoss`: `eval/<split>_step<N>_loss.json` and the
    scalars in TensorBoard (the loop writes them to metrics.jsonl instead); returns the path."""
    path = files.as_path(workdir) / "eval" / f"{split}_step{step}_loss.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    files.write_atomically(path, json.dumps({"split": split, "step": step, "scalars": scalars}, indent=1))
    writer = files.tensorboard_writer(files.as_path(workdir) / "tensorboard", filename_suffix=".eval")
    for name, value in scalars.items():
        writer.add_scalar(f"eval/{split}/{name}", value, step)
    writer.close()
    return str(path)


@dataclasses.dataclass(frozen=True)
class ValidationLoss:
    """`val/loss` and `val/loss/<task>` over the validation batches. `loss_fn(params, batch)`
    gives the batch's LossTerms (summed over devices); `to_device` places a host batch for it."""

    name: str
    loss_fn: Callable[[Any, Any], LossTerms]
    batches: Sequence[Batch]
    to_device: Callable[[Batch], Any]
    replicated: bool  # loss_fn is pmapped: its terms come back once per device

    def __call__(self, step: int, params: Any) -> Outcome:
        total = None
        for batch in self.batches:
            terms = jax.device_get(self.loss_fn(params, self.to_device(batch)))
            if self.replicated:
                terms = parallel.unreplicate(terms)
            total = terms if total is None else jax.tree.map(np.add, total, terms)
        if total is None:
            return Outcome({})
        scalars = {"val/loss": float(total.loss_sum / max(total.normaliser, 1.0))}
        scalars.update(report.task_losses("val/loss", total.task_loss_sum, total.task_count))
        return Outcome(scalars)


@dataclasses.dataclass(frozen=True)
class Generation:
    """Greedy or beam decoding of the validation batches, every task scored on its references."""

    name: str
    model: Emma
    decoding: decoding.DecodingConfig
    validation: EvalBatches
    decode_text: evaluate.TextDecoder
    split: str
    samples_per_task: int
    to_host: Callable[[Any], Any]
    weight_format: str = "float"  # decoding.prepare's

    def __call__(self, step: int, params: Any) -> Outcome:
        logger.info("step %d: %s: decoding %d validation batches", step, self.name, len(self.validation.batches))
        report = evaluate.evaluate(self.model, self.to_host(params), self.validation.batches, self.decoding, split=self.split,
                                   step=step, decode_text=self.decode_text, references=self.validation.references,
                                   samples_per_task=self.samples_per_task, weight_format=self.weight_format)  # fmt: skip
        return Outcome(report.scalars(), report)


@dataclasses.dataclass(frozen=True)
class DtcGeneration:
    """CR / AE / VG of a DTC run's validation instructions (unaugmented)."""

    name: str
    model: Emma
    decoding: decoding.DecodingConfig
    examples: Sequence[ds.DownstreamExample]
    collate_chunk: Callable[[Sequence[ds.DownstreamExample]], dict]
    decode_text: evaluate.TextDecoder
    routing_allowed: np.ndarray
    batch_size: int
    split: str
    samples_per_task: int
    to_host: Callable[[Any], Any]
    weight_format: str = "float"  # decoding.prepare's

    def __call__(self, step: int, params: Any) -> Outcome:
        logger.info("step %d: %s: decoding %d validation instructions", step, self.name, len(self.examples))
        model, prepared = decoding.prepare(self.model, self.to_host(params), weight_format=self.weight_format)

        def generate(batch, prefix, allowed):
            return decoding.generate(model, prepared, batch, self.decoding, decoder_prefix=prefix, allowed_tokens=allowed).tokens

        predictions = dtc.predict(self.examples, self.collate_chunk, generate, self.decode_text,
                                  routing_allowed=self.routing_allowed, batch_size=self.batch_size)  # fmt: skip
        report = dtc.eval_report(predictions, self.examples, split=self.split, step=step, samples_per_task=self.samples_per_task)
        return Outcome(report.scalars(), report)


@dataclasses.dataclass(frozen=True)
class Placement:
    """How an evaluator reaches the parameters it is given: the loop's are on the mesh (or
    replicated by pmap), launch/eval.py's are a checkpoint's host arrays."""

    loss_fn: Callable[[Any, Any], LossTerms]
    to_device: Callable[[Batch], Any]
    replicated: bool

    def to_host(self, params: Any) -> Any:
        return jax.device_get(parallel.unreplicate(params) if self.replicated else params)


def checkpoint_placement(model: Emma, label_smoothing: float) -> Placement:
    """A Placement for a checkpoint's host parameters (launch/eval.py)."""
    loss_fn = jax.jit(functools.partial(eval_step, model=model, label_smoothing=label_smoothing))
    return Placement(loss_fn, to_device=lambda batch: batch, replicated=False)


def source_decoding_spec(config: ml_collections.ConfigDict) -> EvaluatorSpec:
    """The decoding evaluator a data source is scored with when the config lists none."""
    kind = "dtc" if config.data.source in DOWNSTREAM_SOURCES else "generation"
    return EvaluatorSpec(name=kind, kind=kind)


def decoding_config(config: ml_collections.ConfigDict, spec: EvaluatorSpec) -> decoding.DecodingConfig:
    """A decoding spec's settings, its zeros replaced by the source's defaults."""
    if spec.kind == "dtc":
        beams, length = config.downstream.num_beams, config.downstream.max_target_tokens + 1
    else:
        beams, length = 1, config.data.target_length + 1
    return decoding.DecodingConfig(max_length=spec.max_length or length, min_length=spec.min_length,
                                   num_beams=spec.num_beams or beams, length_penalty=spec.length_penalty)  # fmt: skip


def make_evaluators(
    config: ml_collections.ConfigDict,
    specs: Sequence[EvaluatorSpec],
    *,
    model: Emma,
    placement: Placement,
    validation: EvalBatches,
    workdir: Any,
    split: str = "validation",
    tokenizer: Tokenizer | None = None,
) -> list[Evaluator]:
    """The evaluators of `specs` on a run's validation inputs. `model` decodes; `placement` says
    where the parameters they are called with live; `tokenizer` shows generation's ids as text
    (default: the run's; a DTC run always uses its own)."""
    out: list[Evaluator] = []
    for spec in specs:
        label = spec.label(split)
        if spec.kind == "loss":
            out.append(ValidationLoss(spec.name, placement.loss_fn, validation.batches, placement.to_device, placement.replicated))
        elif spec.kind == "generation":
            tokenizer = tokenizer or run_tokenizer(config, workdir)
            decode_text = evaluate.ids_to_text if tokenizer is None else evaluate.tokenizer_text_decoder(tokenizer)
            out.append(Generation(spec.name, model, decoding_config(config, spec), validation, decode_text, label,
                                  spec.samples_per_task, placement.to_host, spec.weight_format))  # fmt: skip
        else:
            examples, dtc_tokenizer, collate_chunk = validation_examples(config, model.config, workdir)
            first_tokens = decoding.contextual_routing_first_tokens(token_id=dtc_tokenizer.token_to_id)
            allowed = decoding.allowed_token_mask(model.config.vocab_size, first_tokens)
            out.append(DtcGeneration(spec.name, model, decoding_config(config, spec), examples, collate_chunk,
                                     evaluate.tokenizer_text_decoder(dtc_tokenizer), allowed, config.train.batch_size, label,
                                     spec.samples_per_task, placement.to_host, spec.weight_format))  # fmt: skip
    return out


def training_evaluators(
    config: ml_collections.ConfigDict, model: Emma, placement: Placement, validation: EvalBatches, workdir: Any
) -> list[Evaluator]:
    """The loop's evaluators: `config.evals`, less the decoding kinds in a multi-process run
    (they decode on one host; score those runs' checkpoints with launch/eval.py)."""
    specs = evaluator_specs(config)
    if jax.process_count() > 1 and any(s.kind in DECODING_KINDS for s in specs):
        logger.warning("decoding evaluators run in single-process runs only; score this run's checkpoints with launch/eval.py")
        specs = [s for s in specs if s.kind not in DECODING_KINDS]
    return make_evaluators(config, specs, model=model, placement=placement, validation=validation, workdir=workdir)
