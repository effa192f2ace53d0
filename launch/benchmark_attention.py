"""Encoder forward time, dense vs banded Longformer attention, as the sequence grows.

    python launch/benchmark_attention.py --config=emma-small --frames=2,10,40 --repeats=5

Prints the median seconds per encoder forward of each implementation and their ratio, measured
in the same run on the same inputs, and the largest difference between the two outputs.
"""

import statistics
import time

import jax
import numpy as np
from absl import app, flags
from flax import linen as nn

from emma_jax.configs import get_preset
from emma_jax.data.batch import BatchShape, synthetic_batch
from emma_jax.model import Emma, Runtime
from emma_jax.model_inputs import ENCODER_INPUT_FIELDS

_CONFIG = flags.DEFINE_string("config", "emma-small", "preset name")
_FRAMES = flags.DEFINE_list("frames", ["2", "10", "40"], "frames per example (36 objects each)")
_BATCH = flags.DEFINE_integer("batch_size", 2, "examples per forward")
_TEXT = flags.DEFINE_integer("text_length", 40, "text tokens")
_REPEATS = flags.DEFINE_integer("repeats", 5, "timed calls per setting (after one compiling call)")


def median_seconds(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv):
    del argv
    config = get_preset(_CONFIG.value)
    print(f"{config.d_model=} layers={config.encoder_layers} window={config.attention_window[0]} on {jax.devices()[0].platform}")
    print(f"{'frames':>6} {'S':>6} {'dense s':>9} {'banded s':>9} {'dense/banded':>12} {'max |diff|':>10}")
    variables = None
    for frames in map(int, _FRAMES.value):
        shape = BatchShape(_BATCH.value, frames, 36 * frames, _TEXT.value, 2)
        batch = synthetic_batch(shape, objects_per_frame=36, seed=frames)
        inputs = {k: batch[k] for k in ENCODER_INPUT_FIELDS}
        if variables is None:
            variables = nn.meta.unbox(Emma(config).init(jax.random.PRNGKey(0), **inputs, decoder_input_ids=batch["decoder_input_ids"]))
        outputs, seconds = {}, {}
        for impl in ("dense", "banded"):
            model = Emma(config, Runtime(attention_impl=impl))
            encode = jax.jit(lambda v, x, model=model: model.apply(v, **x, method=Emma.encode)[0])
            outputs[impl] = np.asarray(encode(variables, inputs))
            seconds[impl] = median_seconds(lambda: encode(variables, inputs), _REPEATS.value)
        diff = float(np.abs(outputs["dense"] - outputs["banded"]).max())
        print(
            f"{frames:>6} {shape.encoder_length:>6} {seconds['dense']:>9.4f} {seconds['banded']:>9.4f} "
            f"{seconds['dense'] / seconds['banded']:>12.2f} {diff:>10.2e}"
        )


if __name__ == "__main__":
    app.run(main)
