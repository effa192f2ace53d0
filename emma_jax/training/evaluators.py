"""What the loop runs on the validation split every `train.eval_every` steps: the loss per task
and, with `eval.generation`, decoding scored by every task's metrics (as launch/eval.py)."""

from __future__ import annotations

import logging
from typing import Any, Callable

import jax
import ml_collections
import numpy as np

from emma_jax.data.batch import TASK_NAMES, EvalBatches
from emma_jax.data.pipeline import Batch
from emma_jax.evaluation import decoding, evaluate
from emma_jax.training import parallel
from emma_jax.training.components import Setup, host_state
from emma_jax.training.pretraining_data import run_tokenizer
from emma_jax.training.state import TrainState

logger = logging.getLogger(__name__)


def task_losses(prefix: str, loss_sum: np.ndarray, count: np.ndarray) -> dict[str, float]:
    """{prefix/task: mean loss} for the tasks present."""
    return {f"{prefix}/{TASK_NAMES[i]}": float(loss_sum[i] / count[i]) for i in range(len(TASK_NAMES)) if count[i] > 0}


def evaluate_loss(setup: Setup, params: Any, batches: list[Batch]) -> dict[str, float]:
    """Validation loss (and per task) over `batches`, without dropout."""
    total = None
    for batch in batches:
        terms = jax.device_get(setup.eval_fn(params, setup.to_device(batch)))
        if setup.pmap:
            terms = parallel.unreplicate(terms)
        total = terms if total is None else jax.tree.map(np.add, total, terms)
    out = {"val/loss": float(total.loss_sum / max(total.normaliser, 1.0))}
    out.update(task_losses("val/loss", total.task_loss_sum, total.task_count))
    return out


def generation_evaluator(
    config: ml_collections.ConfigDict, setup: Setup, validation: EvalBatches, workdir: Any
) -> Callable[[int, TrainState], dict[str, float]] | None:
    """`(step, state) -> scalars`: decode the validation batches, score every task and write
    `eval/validation_step<N>.*`, when `eval.generation` is on (None otherwise). Single-process
    runs only: a multi-process run warns and leaves it to launch/eval.py."""
    if not config.eval.generation:
        return None
    if jax.process_count() > 1:
        logger.warning("eval.generation runs in single-process runs only; score this run's checkpoints with launch/eval.py")
        return None
    tokenizer = run_tokenizer(config, workdir)
    decode_text = evaluate.ids_to_text if tokenizer is None else evaluate.tokenizer_text_decoder(tokenizer)
    decoding_config = decoding.DecodingConfig(max_length=config.data.target_length + 1, num_beams=config.eval.num_beams)

    def run(step: int, state: TrainState) -> dict[str, float]:
        params = jax.device_get(host_state(setup, state).params)
        result = evaluate.evaluate(setup.model, params, validation.batches, decoding_config, step=step, decode_text=decode_text,
                                   references=validation.references, samples_per_task=config.eval.samples_per_task)
        evaluate.write_report_files(result, workdir)
        return result.scalars()

    return run

