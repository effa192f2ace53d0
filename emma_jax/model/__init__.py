"""Pure Flax modules of EMMA, and its parameter tree (`emma_jax.model.params`)."""

from emma_jax.model.emma import Emma, EmmaOutput, dummy_inputs, init_variables, padded_vocab_size
from emma_jax.model.params import check_params, with_kernel_layout
from emma_jax.model.runtime import Runtime

__all__ = ["Emma", "EmmaOutput", "Runtime", "check_params", "dummy_inputs", "init_variables", "padded_vocab_size", "with_kernel_layout"]
