"""Pure Flax modules of EMMA, and its parameter tree (`emma_jax.model.params`)."""

from emma_jax.model.emma import Emma, EmmaOutput, dummy_inputs, init_variables, padded_vocab_size
from emma_jax.model.params import check_params, with_kernel_layout

__all__ = ["Emma", "EmmaOutput", "check_params", "dummy_inputs", "init_variables", "padded_vocab_size", "with_kernel_layout"]
