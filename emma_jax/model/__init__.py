"""Pure Flax modules of EMMA."""

from emma_jax.model.emma import Emma, EmmaOutput, dummy_inputs, gather_cache_rows, init_variables, padded_vocab_size

__all__ = ["Emma", "EmmaOutput", "dummy_inputs", "gather_cache_rows", "init_variables", "padded_vocab_size"]
