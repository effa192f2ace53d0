"""Decoding speed: new tokens per second of jitted greedy and beam search, compile time apart.

    python launch/benchmark_decoding.py --models=emma-small,emma-base --repeats=5
    python launch/benchmark_decoding.py --dtypes=float32,bfloat16

Each case decodes `--new_tokens` tokens per row (min_length = max_length, so no row stops
early) from random weights, on inputs of one frame (scene + `--objects` objects) and
`--text_tokens` text tokens. Tokens/s counts the rows' new tokens (batch × new_tokens, beams
not multiplied) over the wall time of one whole `generate` call, encoder included: the median
call, and the fastest (`tokens_per_s_best`, the least disturbed by other load).
`loop_tokens_per_s` isolates the decoding loop: the tokens after the first over the median call
minus the median call that generates one token (encoder, cache prefill and one step). Prints one
JSON line per case and, with --output, writes them all to a JSON file.

Each compute dtype in `--dtypes` decodes with `decoding.prepare`'s pair, as evaluation and the
agent do: kernels in the "out_in" layout and weight matrices in that dtype, made once from the
same float32 parameters. `--plain` times the parameters as stored instead (float32, "in_out"),
which `generate` casts to the compute dtype once per call. In bfloat16, a loop step of at most
`native.MAX_ROWS` rows runs its projections in emma_jax.native's kernel where that is available
(`native_kernel_available` in each line); `EMMA_JAX_NATIVE=0` times XLA's dots instead.

`roofline_tokens_per_s` (batch 1, greedy) bounds any implementation on this machine: every
step must read the decoder weights it uses (all decoder parameters but the cross-attention
key/value projections, which run once, plus the tied output embedding), and the bound is one
step per median time of a jitted matrix-vector product over that many float32 bytes.
`roofline_bfloat16_tokens_per_s` is the same pass over half the bytes, what bfloat16 weights
occupy, and `roofline_int8_tokens_per_s` a quarter of them. Each batch-1 greedy case adds
`of_roofline`, its loop's tokens/s over its weights' bound.

`--weight_formats=float,int8` also times `decoding.prepare(..., weight_format="int8")`: the
matrices each step reads rounded to int8 with a scale per row, the loop's products in
emma_jax.native's int8 kernel (`native_int8_kernel_available`).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import statistics
import time

import jax
import numpy as np
from absl import app, flags
from flax.linen import meta

from emma_jax import host_memory, native, vocabulary
from emma_jax.configs import get_preset
from emma_jax.evaluation import decoding
from emma_jax.model import Emma, Runtime
from emma_jax.model.emma import dummy_inputs, init_variables

FLAGS = flags.FLAGS
flags.DEFINE_list("models", ["emma-small", "emma-base"], "presets to time")
flags.DEFINE_list("cases", ["1x1", "1x5", "16x1"], "batch x beams")
flags.DEFINE_integer("new_tokens", 20, "tokens generated per row")
flags.DEFINE_integer("objects", 36, "objects in the one frame")
flags.DEFINE_integer("text_tokens", 40, "text tokens")
flags.DEFINE_integer("repeats", 5, "timed calls after the compiling one")
flags.DEFINE_list("dtypes", ["float32"], "compute dtypes to time")
flags.DEFINE_list("weight_formats", ["float"], 'weights to time: "float" and/or "int8" (decoding.prepare)')
flags.DEFINE_bool("plain", False, "decode with the stored float32 'in_out' parameters, not decoding.prepare's")
flags.DEFINE_string("output", None, "JSON file for the results")


def random_params(model: Emma, seed: int = 0) -> dict:
    """Random weights of the model's shapes (numpy, no init compilation)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda: meta.unbox(init_variables(model, jax.random.key(0))["params"]))
    return jax.tree.map(lambda s: (rng.standard_normal(s.shape) * model.config.init_std).astype(np.float32), shapes)


def benchmark_inputs(model: Emma, batch_size: int, seed: int = 0) -> dict[str, np.ndarray]:
    """One frame of random features and random text, every position real."""
    rng = np.random.default_rng(seed)
    inputs = dummy_inputs(
        model.config, batch_size=batch_size, num_frames=1, num_objects=FLAGS.objects, text_length=FLAGS.text_tokens
    )
    for name in ("scene_features", "object_features"):
        inputs[name] = rng.uniform(0, 2, inputs[name].shape).astype(np.float32)
    inputs["object_coordinates"] = np.sort(rng.uniform(0, 1, inputs["object_coordinates"].shape), axis=-1).astype(np.float32)
    inputs["visual_token_ids"] = np.broadcast_to(
        vocabulary.FIRST_VIS_TOKEN_ID + np.arange(FLAGS.objects, dtype=np.int32), inputs["visual_token_ids"].shape
    ).copy()
    inputs["language_token_ids"] = rng.integers(
        vocabulary.NUM_SPECIAL_TOKENS, model.config.vocab_size, inputs["language_token_ids"].shape
    ).astype(np.int32)
    return inputs


def _median_call_s(model: Emma, params, inputs, config: decoding.DecodingConfig) -> tuple[float, float, float]:
    """(first call incl. compilation, median, fastest) seconds of `generate` over `--repeats` calls."""
    start = time.perf_counter()
    out = decoding.generate(model, params, inputs, config)
    out.tokens.block_until_ready()
    first = time.perf_counter() - start
    if int((np.asarray(out.tokens) == config.pad_token_id).sum()):
        raise RuntimeError("a row stopped early; the benchmark needs every row to generate all tokens")
    times = []
    for _ in range(FLAGS.repeats):
        start = time.perf_counter()
        decoding.generate(model, params, inputs, config).tokens.block_until_ready()
        times.append(time.perf_counter() - start)
    return first, statistics.median(times), min(times)


def time_case(model: Emma, params, batch_size: int, beams: int) -> dict:
    """Whole-call figures, and the decoding loop alone (the call minus a one-new-token call)."""
    length = FLAGS.new_tokens + 1  # the start token counts towards max_length
    inputs = benchmark_inputs(model, batch_size)
    full = decoding.DecodingConfig(max_length=length, min_length=length, num_beams=beams)
    first, median, best = _median_call_s(model, params, inputs, full)
    _, encode_median, _ = _median_call_s(model, params, inputs, dataclasses.replace(full, max_length=2, min_length=2))
    new = batch_size * FLAGS.new_tokens
    return {
        "batch_size": batch_size,
        "num_beams": beams,
        "new_tokens": FLAGS.new_tokens,
        "first_call_s": round(first, 3),
        "median_call_s": round(median, 4),
        "tokens_per_s": round(new / median, 1),
        "tokens_per_s_best": round(new / best, 1),
        "encoder_and_first_token_s": round(encode_median, 4),
        "loop_tokens_per_s": round(batch_size * (FLAGS.new_tokens - 1) / max(median - encode_median, 1e-9), 1),
    }


def step_weight_bytes(params: dict) -> int:
    """Bytes of the weights one decoding step reads (float32 params as stored)."""
    def used(path) -> bool:
        name = jax.tree_util.keystr(path)
        cached = "encoder_attn" in name and ("k_proj" in name or "v_proj" in name)
        return ("decoder" in name and not cached and "embed_positions" not in name) or "word_embeddings" in name

    return sum(x.nbytes for path, x in jax.tree_util.tree_leaves_with_path(params) if used(path))


def roofline_tokens_per_s(weight_bytes: int) -> float:
    """Batch-1 steps per second if a step cost one pass over `weight_bytes` (a timed GEMV)."""
    width = 1024
    matrix = jax.device_put(np.ones((weight_bytes // 4 // width, width), np.float32))
    vector = jax.device_put(np.ones((width,), np.float32))
    gemv = jax.jit(lambda m, v: m @ v)
    gemv(matrix, vector).block_until_ready()
    times = []
    for _ in range(max(FLAGS.repeats, 5)):
        start = time.perf_counter()
        gemv(matrix, vector).block_until_ready()
        times.append(time.perf_counter() - start)
    return 1.0 / statistics.median(times)


def main(argv):
    del argv
    if FLAGS.plain and FLAGS.weight_formats != ["float"]:
        raise app.UsageError("--plain times the stored float parameters; it takes no --weight_formats")
    results = []
    for name in FLAGS.models:
        params = jax.device_put(random_params(Emma(get_preset(name))))
        weight_bytes = step_weight_bytes(params)
        bounds = {"float32": roofline_tokens_per_s(weight_bytes), "bfloat16": roofline_tokens_per_s(weight_bytes // 2),
                  "int8": roofline_tokens_per_s(weight_bytes // 4)}  # fmt: skip
        roofline = {"model": name, "step_weight_mb": round(weight_bytes / 1e6, 1),
                    "roofline_tokens_per_s": round(bounds["float32"], 1),
                    "roofline_bfloat16_tokens_per_s": round(bounds["bfloat16"], 1),
                    "roofline_int8_tokens_per_s": round(bounds["int8"], 1)}  # fmt: skip
        print(json.dumps(roofline), flush=True)
        results.append(roofline)
        for dtype, weight_format in itertools.product(FLAGS.dtypes, FLAGS.weight_formats):
            model = Emma(get_preset(name), Runtime(dtype))
            if FLAGS.plain:
                dtype_params = params
            else:
                model, dtype_params = decoding.prepare(model, params, weight_format=weight_format)
            for case in FLAGS.cases:
                batch_size, beams = (int(v) for v in case.split("x"))
                result = {"model": name, "dtype": dtype, "weight_format": model.runtime.weight_format,
                          "prepared": not FLAGS.plain, **time_case(model, dtype_params, batch_size, beams)}  # fmt: skip
                bound = bounds["int8" if model.runtime.weight_format == "int8" else dtype]
                if case == "1x1":
                    result["of_roofline"] = round(result["loop_tokens_per_s"] / bound, 3)
                result["native_kernel_available"] = native.bf16_matvec_available()
                result["native_int8_kernel_available"] = native.int8_matvec_available()
                result["load_average_1m"] = round(os.getloadavg()[0], 2)
                print(json.dumps(result), flush=True)
                results.append(result)
    if FLAGS.output:
        with open(FLAGS.output, "w") as f:
            json.dump({"device": str(jax.devices()[0]), "cpu_count": os.cpu_count(), "results": results}, f, indent=1)


if __name__ == "__main__":
    host_memory.restart_with_malloc_tunables()
    app.run(main)
