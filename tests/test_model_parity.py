"""Parity with the ORIGINAL PyTorch EMMA on its golden weights, inputs and outputs."""

import jax
import numpy as np
import pytest
from golden_utils import GOLDEN_CASES, load_golden, model_inputs

from emma_jax.convert import from_torch_state_dict
from emma_jax.model import Emma, Runtime, with_kernel_layout

TOLERANCE = 1e-4  # float32, at valid positions (issue 2)


def golden_forward(golden_dir, name, kernel_layout="in_out", **runtime_fields):
    config, state_dict, arrays = load_golden(golden_dir, name)
    scan = runtime_fields.get("scan_layers", False)
    variables = from_torch_state_dict(state_dict, config, scan_layers=scan)
    model, params = with_kernel_layout(Emma(config, Runtime(**runtime_fields)), variables["params"], kernel_layout)
    outputs = jax.jit(lambda p, x: model.apply({"params": p}, **x, output_hidden_states=True))(params, model_inputs(arrays))
    return outputs, arrays


def max_abs_diff(ours, theirs, valid):
    return float(np.abs(np.asarray(ours) - theirs)[..., valid, :].max())


@pytest.mark.parametrize("name", GOLDEN_CASES)
@pytest.mark.parametrize(
    "scan_layers, attention_impl, kernel_layout",
    [(False, "dense", "in_out"), (True, "dense", "in_out"), (False, "banded", "in_out"), (True, "banded", "in_out"),
     (False, "dense", "out_in")],
)  # fmt: skip
def test_matches_original_at_every_layer(golden_dir, name, scan_layers, attention_impl, kernel_layout):
    outputs, ref = golden_forward(
        golden_dir, name, kernel_layout, scan_layers=scan_layers, attention_impl=attention_impl
    )
    enc_valid, dec_valid = ref["encoder_valid_mask"], ref["decoder_valid_mask"]
    diffs = {"logits": max_abs_diff(outputs.logits, ref["logits"], dec_valid)}
    diffs["encoder_last_hidden_state"] = max_abs_diff(outputs.encoder_last_hidden_state, ref["encoder_last_hidden_state"], enc_valid)
    for i, (ours, theirs) in enumerate(zip(outputs.encoder_hidden_states, ref["encoder_hidden_states"], strict=True)):
        diffs[f"encoder_hidden_states[{i}]"] = max_abs_diff(ours, theirs, enc_valid)
    for i, (ours, theirs) in enumerate(zip(outputs.decoder_hidden_states, ref["decoder_hidden_states"], strict=True)):
        diffs[f"decoder_hidden_states[{i}]"] = max_abs_diff(ours, theirs, dec_valid)
    print(name, attention_impl, kernel_layout, "scan" if scan_layers else "", diffs)
    assert max(diffs.values()) <= TOLERANCE, diffs


def test_multiframe_case_depends_on_the_window(golden_dir):
    """Full attention would move the multi-frame encoder states by ~0.1: the window matters."""
    config, state_dict, arrays = load_golden(golden_dir, "emma_small_multiframe_public")
    wide = config.replace(attention_window=(1024,) * config.encoder_layers)
    variables = from_torch_state_dict(state_dict, config)
    states = Emma(wide).apply(variables, **model_inputs(arrays)).encoder_last_hidden_state
    diff = max_abs_diff(states, arrays["encoder_last_hidden_state"], arrays["encoder_valid_mask"])
    assert diff > 1e-2
