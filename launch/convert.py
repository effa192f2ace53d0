"""Convert between our checkpoints and the original PyTorch EMMA's, both ways.

  # ours (a training run's orbax folder) -> the original agent's files
  python launch/convert.py --direction=to_original --input=RUN_DIR --output=OUT \
      [--formats=hf,lightning] [--policies=combined] [--model_name=heriot-watt/emma-base] \
      [--tokenizer=TOKENIZER_DIR_OR_MODEL]

  # the original's .ckpt / pytorch_model.bin / model.safetensors / HF folder -> ours
  python launch/convert.py --direction=from_original --input=FILE_OR_FOLDER --output=OURS_DIR \
      [--config=emma-base-combined | --config=PATH/config.json] [--allow_unsafe_pickle] \
      [--resize_vocabulary=combined]

See docs/converter.md for the output layout and the hand-over to the agent.
"""

from __future__ import annotations

import sys
import time

from absl import flags

from emma_jax import cli, files
from emma_jax.convert import original
from emma_jax.convert.torch_formats import POLICIES
from emma_jax.model.params import resize_vocabulary

DIRECTIONS = ("to_original", "from_original")

_DIRECTION = flags.DEFINE_enum("direction", None, DIRECTIONS, "Which way to convert.")
_INPUT = flags.DEFINE_string("input", None, "to_original: our orbax folder; from_original: a checkpoint file or HF folder.")
_OUTPUT = flags.DEFINE_string("output", None, "Folder to create (written to a temporary folder, then renamed).")
_STEP = flags.DEFINE_integer("step", None, "to_original: checkpoint step (default: the latest complete one).")
_FORMATS = flags.DEFINE_list("formats", list(original.FORMATS), "to_original: any of hf, lightning.")
_POLICIES = flags.DEFINE_list("policies", ["combined"], f"to_original: Lightning policy classes, of {sorted(POLICIES)}.")
_MODEL_NAME = flags.DEFINE_string("model_name", "heriot-watt/emma-base",
                                  "to_original: the model_name the agent resolves from its working directory.")
_TOKENIZER = flags.DEFINE_string("tokenizer", None, "to_original: released tokenizer folder or our sentencepiece model.")
_OVERWRITE = flags.DEFINE_bool("overwrite", False, "to_original: replace an existing output folder.")
_CONFIG = flags.DEFINE_string("config", None, "from_original: config.json, a folder with one, or a preset name.")
_UNSAFE = flags.DEFINE_bool("allow_unsafe_pickle", False,
                            "from_original: unpickle .ckpt/.bin fully (runs code from the file; trusted files only).")
_RESIZE = flags.DEFINE_enum("resize_vocabulary", None, ["base", "action", "cr", "combined"],
                            "from_original: move the weights to this vocabulary variant (as the original's resize).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed for vocabulary rows that must be initialised.")
flags.mark_flags_as_required(["direction", "input", "output"])


def _progress(line: str) -> None:
    print(f"[convert] {line}", file=sys.stderr, flush=True)


def main(argv) -> None:
    del argv
    cli.quiet_libraries()
    start = time.perf_counter()
    if _DIRECTION.value == "to_original":
        variables, config = original.load_ours(_INPUT.value, _STEP.value)
        out = original.export_original(
            variables, config, _OUTPUT.value, formats=_FORMATS.value, policies=_POLICIES.value,
            model_name=_MODEL_NAME.value, tokenizer=_TOKENIZER.value, overwrite=_OVERWRITE.value,
            seed=_SEED.value, progress=_progress,
        )  # fmt: skip
    else:
        with files.local_copy(_INPUT.value) as local:  # torch and safetensors read local files
            variables, config, _ = original.import_original(
                local, _CONFIG.value, allow_unsafe_pickle=_UNSAFE.value, progress=_progress
            )
        if _RESIZE.value is not None:
            params, config = resize_vocabulary(variables["params"], config, _RESIZE.value, seed=_SEED.value)
            variables = {"params": params}
        out = original.save_params_checkpoint(_OUTPUT.value, variables, config, source=_INPUT.value)
    _progress(f"wrote {out} in {time.perf_counter() - start:.1f}s")


if __name__ == "__main__":
    cli.run(main)
