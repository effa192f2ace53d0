"""launch/convert.py end to end on emma-tiny: ours -> original files -> ours, and its flag errors."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_convert_names import random_state_dict

from emma_jax.configs import EMMA_TINY
from emma_jax.convert import from_torch_state_dict, original
from emma_jax.model.params import flatten

SCRIPT = Path(__file__).resolve().parents[1] / "launch" / "convert.py"


def run(*flags):
    return subprocess.run([sys.executable, str(SCRIPT), *flags], capture_output=True, text=True, timeout=300)


def test_cli_both_directions(tmp_path, fixtures_dir):
    variables = from_torch_state_dict(random_state_dict(EMMA_TINY, seed=4), EMMA_TINY)
    original.save_params_checkpoint(tmp_path / "ours", variables, EMMA_TINY)
    result = run("--direction=to_original", f"--input={tmp_path / 'ours'}", f"--output={tmp_path / 'out'}",
                 "--policies=pretrain", "--model_name=models/emma-mine",
                 f"--tokenizer={fixtures_dir / 'heriot-watt' / 'emma-base'}")  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "[convert] converted encoder layer 2 (22 keys)" in result.stderr
    out = tmp_path / "out"
    assert (out / "pretrain.ckpt").is_file() and (out / "models" / "emma-mine" / "tokenizer.json").is_file()
    assert (out / "hf" / "vocab.json").is_file() and (out / "models" / "emma-mine-combined" / "config.json").is_file()

    result = run("--direction=from_original", f"--input={out / 'pretrain.ckpt'}", f"--output={tmp_path / 'back'}",
                 f"--config={out / 'models' / 'emma-mine'}")  # fmt: skip
    assert result.returncode == 0, result.stderr
    back, config = original.load_ours(tmp_path / "back")
    assert config == EMMA_TINY
    a, b = flatten(variables["params"]), flatten(back["params"])
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("flags, message", [
    (["--direction=sideways", "--input=a", "--output=b"], "value should be one of <to_original|from_original>"),
    (["--direction=from_original", "--input=missing.bin", "--output=b", "--config=emma-tiny"], "missing.bin: no such checkpoint file"),
])  # fmt: skip
def test_cli_errors_name_the_problem(tmp_path, flags, message):
    result = run(*flags)
    assert result.returncode != 0 and message in result.stderr
