"""The run config file the launcher tests train: a one-layer emma-tiny on a small synthetic pool."""

import textwrap


def tiny_run_config(*, train: dict, optimizer: dict, parallel: dict | None = None, model: dict | None = None) -> str:
    """The text of a configs/*.py-style file with these `train`, `optimizer`, `parallel` updates
    and `model` fields on top of the shared tiny run."""
    updates = "".join(f"    c.model.{key} = {value!r}\n" for key, value in (model or {}).items())
    for section, values in (("train", train), ("optimizer", optimizer), ("parallel", parallel or {})):
        if values:
            updates += f"    c.{section}.update(**{values!r})\n"
    return textwrap.dedent(
        """
        from emma_jax.training.run_config import default_config

        def get_config():
            c = default_config()
            c.model.overrides = {"encoder_layers": 1, "decoder_layers": 1, "attention_window": [128]}
            c.model.scan_layers = True
            c.data.update(num_examples=16, num_frames=1, num_objects=3, text_length=5, target_length=4)
        """
    ) + updates + "    return c\n"
