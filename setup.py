"""emma_jax: a JAX/Flax reimplementation of EMMA, the Embodied MultiModal Agent."""

from setuptools import find_packages, setup

# Upper bounds at the tested minor versions (jax 0.10.2, flax 0.12.8, orbax 0.12.13, grain
# 0.2.19): these libraries change APIs between minor releases.
INSTALL_REQUIRES = [
    "jax>=0.6,<0.11",
    "flax>=0.10,<0.13",
    "optax>=0.2.4,<0.3",
    "orbax-checkpoint>=0.11,<0.13",
    "numpy>=1.26",
    "absl-py>=2.1",
    "ml-collections>=1.0",
    "sentencepiece>=0.2",
    "tensorflow-datasets>=4.9.8",
    "array-record>=0.7",  # ArrayRecord files written and read by tensorflow-datasets.
    "importlib_resources>=6",  # tensorflow-datasets needs it when TensorFlow is absent.
    "grain>=0.2.10,<0.3",  # deterministic, checkpointable iteration over ArrayRecord sources.
    "tokenizers>=0.19,<1",  # the released byte-level BPE vocabulary, encoded exactly (1.0 dropped get_vocab_size).
    "safetensors>=0.4",  # torch-free reading and writing of model.safetensors.
    "tensorboardX>=2.6",  # TensorBoard event files without TensorFlow.
    "pycocoevalcap>=1.2",  # the standard captioning BLEU-4 and CIDEr scorers.
    "matplotlib>=3.8",  # the loss plot every run writes (loss.png).
    "flatbuffers>=24",  # jax.export's serialization: traced decoding programs kept beside the compilation cache.
]

EXTRAS_REQUIRE = {
    "test": ["pytest>=8", "ruff>=0.6"],  # ruff: tests/test_lint.py checks the code against ruff.toml
    # The converter's .bin / Lightning .ckpt paths; the exact pin avoids a multi-GB download.
    "torch": ["torch==2.13.0"],
    # The viewer for the event files runs write (`tensorboard --logdir=RUN_DIR/tensorboard`).
    "tensorboard": ["tensorboard>=2.16"],
}

setup(
    name="emma_jax",
    version="0.1.0",
    description="EMMA (Embodied MultiModal Agent) in JAX/Flax, with converters to the PyTorch original.",
    packages=find_packages(include=["emma_jax", "emma_jax.*"]),
    package_data={"emma_jax.native": ["*.cc"]},  # compiled on first use (emma_jax/native/__init__.py)
    python_requires=">=3.10",
    install_requires=INSTALL_REQUIRES,
    extras_require=EXTRAS_REQUIRE,
)
