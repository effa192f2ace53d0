"""Print the trainable parameter counts of the EMMA sizes (the released ones and emma-mini).

    python launch/param_count.py                    # emma-tiny, emma-mini, emma-small, emma-base
    python launch/param_count.py --configs=path/to/config.json
"""

from absl import flags

from emma_jax import cli
from emma_jax.configs import PRESETS, EmmaConfig
from emma_jax.model.summary import parameter_count

_CONFIGS = flags.DEFINE_list("configs", list(PRESETS), "preset names or released config.json paths")


def main(argv):
    del argv
    for name in _CONFIGS.value:
        config = PRESETS[name] if name in PRESETS else EmmaConfig.from_json(name)
        count = parameter_count(config)
        print(f"{name:>12}: {count:>13,} trainable parameters ({count / 1e6:.1f}M)")


if __name__ == "__main__":
    cli.run(main)
