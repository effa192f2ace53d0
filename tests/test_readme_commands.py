"""The project's own commands, as README.md and the docstrings of configs/ and the launchers
write them, run in a fresh folder (slow): step counts (and the emma-base recipes' batch sizes)
are reduced by config overrides, placeholders (DATA_DIR, TRAIN.db, CKPT, ...) become generated
or fixture files, and every command must exit 0. venv/pip lines, the original's own commands
(cp, the policy repository) and the benchmarks are out of scope."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from emma_jax.data import synthetic
from emma_jax.data.sources.directory import write_directory
from emma_jax.data.sources.simbot import read_instances

REPO = Path(__file__).resolve().parents[1]
DOCUMENTED = ["README.md", *sorted(f"configs/{p.name}" for p in (REPO / "configs").glob("*.py")),
              "launch/build_dataset.py", "launch/train_tokenizer.py", "launch/convert.py"]
LAUNCHERS = ("pretrain", "eval", "convert", "build_dataset", "train_tokenizer", "param_count")
# `python launch/x.py ...` in code blocks (continued by backslashes), or `launch/x.py --flag ...` in backticks.
COMMAND = re.compile(r"(?:\.venv/bin/)?python (launch/(\w+)\.py(?:[^\n`#\\]|\\\n)*)|`(launch/(\w+)\.py --[^`]*)`")
FEW_STEPS = ["--config.train.num_steps=2", "--config.train.log_every=1", "--config.train.eval_every=2",
             "--config.train.checkpoint_every=2", "--config.optimizer.warmup_steps=1"]
SMALL_BATCH = {"configs/pretrain_base.py": 2, "configs/dtc_unified.py": 2}  # emma-base on a CPU
# Runs on the fixture database score two tasks of short texts (its 932 MLM examples would take minutes).
REAL_DATA_SIZES = ["--config.data.tasks=('captioning','vqa')", "--config.data.text_length=64", "--config.data.target_length=16"]


def documented_commands() -> list[tuple[str, str]]:
    """(file, command) for every launcher command the documentation shows, in order, once."""
    found: dict[str, str] = {}
    for name in DOCUMENTED:
        for match in COMMAND.finditer((REPO / name).read_text()):
            text, launcher = (match.group(1), match.group(2)) if match.group(1) else (match.group(3), match.group(4))
            if launcher in LAUNCHERS:
                command = re.sub(r"\s*\\\n\s*", " ", text).strip()
                found.setdefault(re.sub(r"\s*\[[^]]*\]", "", command), name)  # [optional flags] left out
    return [(name, command) for command, name in found.items()]


def test_the_documentation_shows_every_launcher():
    shown = {re.match(r"launch/(\w+)\.py", c).group(1) for _, c in documented_commands()}
    assert shown == set(LAUNCHERS)
    assert any("--direction=from_original" in c for _, c in documented_commands())


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, fixtures_dir) -> dict[str, str]:
    """Placeholder -> path: generated files, the fixtures and the folders earlier commands write."""
    from test_downstream_pipeline import DB_DIR, write_features

    root = tmp_path_factory.mktemp("readme")
    features = root / "features"
    features.mkdir()
    for split in ("train", "valid"):
        write_features(read_instances(fixtures_dir / DB_DIR / f"simbot_instructions_{split}.db"), features)
    arena = root / "arena_definitions.json"
    arena.write_text(json.dumps({"asset_to_label": {}, "special_asset_to_readable_name": {}, "label_to_idx": {}}))
    synonyms, manifest = root / "asset_synonyms_emnlp.json", root / "ObjectManifest.json"
    synonyms.write_text(json.dumps({"Apple": ["Apple", "Fruit"]}))
    manifest.write_text(json.dumps({"apple": {"ObjectID": "Apple", "ObjectProperties": ["PICKUPABLE"]}}))
    write_directory(synthetic.synthetic_instances(8, seed=3), root / "directory")
    text = root / "pretraining_text.txt"
    vocabulary_words = json.loads((fixtures_dir / "heriot-watt" / "emma-base" / "vocab.json").read_text())
    text.write_text("\n".join(w.replace("\u0120", "") for w in vocabulary_words if w.strip("\u0120").isalpha()) + "\n")
    released = fixtures_dir / "heriot-watt" / "emma-base"
    db = fixtures_dir / DB_DIR
    return {
        "=runs/": f"={root}/runs/",
        "--tokenizer=PATH/heriot-watt/emma-base": f"--tokenizer={released}",
        "--config.data.tokenizer=heriot-watt/emma-base": f"--config.data.tokenizer={released}",
        "--config.data.tokenizer=TOKENIZER": f"--config.data.tokenizer={released}",
        "--config.data.dir=DATA_DIR": f"--config.data.dir={root}/built/synthetic",
        "--config.data.dir=DATASET": f"--config.data.dir={root}/built/synthetic",
        "--data_dir=DIR --source=synthetic": f"--data_dir={root}/built/synthetic --source=synthetic",
        "--data_dir=DIR --source=instance_db": f"--data_dir={root}/built/instance_db --source=instance_db",
        "--data_dir=DIR --source=directory": f"--data_dir={root}/built/directory --source=directory",
        "--num_synthetic=512": "--num_synthetic=16",
        "--train=PATH/instances.db": f"--train={fixtures_dir / 'storage' / 'fixtures' / 'instances.db'}",
        "--train=MY_DATA/train.db": f"--train={fixtures_dir / 'storage' / 'fixtures' / 'instances.db'}",
        "--validation=MY_DATA/valid.db": f"--validation={fixtures_dir / 'storage' / 'fixtures' / 'instances.db'}",
        "--features_root=MY_DATA": f"--features_root={fixtures_dir}",
        "--tokenizer=heriot-watt/emma-small": f"--tokenizer={fixtures_dir / 'heriot-watt' / 'emma-small'}",
        "--features_root=PATH": f"--features_root={fixtures_dir}",
        "--train=ROOT": f"--train={root / 'directory'}",
        "--workdir=DIR": f"--workdir={root}/runs/base",
        "--input=pretraining_text.txt": f"--input={text}",
        "--output=/tmp/emma_sp": f"--output={root}/emma_sp",
        "--config=CONFIG": "--config=configs/tiny.py",
        "--init_checkpoint=CKPT": f"--init_checkpoint={root}/runs/tiny",
        "--init_checkpoint=PRETRAINED": f"--init_checkpoint={root}/runs/base",
        "--config.downstream.train_db=TRAIN.db": f"--config.downstream.train_db={db / 'simbot_instructions_train.db'}",
        "--config.downstream.valid_db=VALID.db": f"--config.downstream.valid_db={db / 'simbot_instructions_valid.db'}",
        "--config.downstream.features_dir=FEATURES": f"--config.downstream.features_dir={features}",
        "--config.downstream.arena_definitions=arena_definitions.json": f"--config.downstream.arena_definitions={arena}",
        "--config.downstream.asset_synonyms=asset_synonyms_emnlp.json": f"--config.downstream.asset_synonyms={synonyms}",
        "--config.downstream.object_manifest=ObjectManifest.json": f"--config.downstream.object_manifest={manifest}",
        "--input=RUN_DIR": f"--input={root}/runs/unified",
        "--output=OUT": f"--output={root}/out",
        "--input=FILE.ckpt": f"--input={root}/out/combined.ckpt",
        "--input=FILE_OR_FOLDER": f"--input={root}/out/combined.ckpt",
        "--output=OURS_DIR": f"--output={root}/ours_again",
        "--output=OURS": f"--output={root}/ours",
    }


def concrete(command: str, source: str, inputs: dict[str, str]) -> list[str]:
    """The command with placeholders replaced and, for training, few steps. The converter's own
    docstring writes its OUT beside the README's."""
    if source == "launch/convert.py":
        inputs = {**inputs, "--output=OUT": inputs["--output=OUT"] + "_docstring"}
    for placeholder in sorted(inputs, key=len, reverse=True):
        command = command.replace(placeholder, inputs[placeholder])
    argv = command.split()
    if argv[0] == "launch/pretrain.py":
        config = next(a.split("=", 1)[1] for a in argv if a.startswith("--config="))
        argv += FEW_STEPS + ([f"--config.train.batch_size={SMALL_BATCH[config]}"] if config in SMALL_BATCH else [])
    if "runs/real_data" in command and argv[0] in ("launch/pretrain.py", "launch/eval.py"):
        argv += REAL_DATA_SIZES
    return [sys.executable, *argv]


@pytest.mark.slow
def test_every_documented_command_runs_as_written(inputs, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one CPU device, as a user's machine
    env["PYTHONPATH"] = str(REPO)
    commands = documented_commands()
    # configs/dtc_tiny.py's chain: the DTC demo started from the quick run, in its own workdir.
    demo = next(c for _, c in commands if "configs/dtc_tiny.py" in c and c.startswith("launch/pretrain.py"))
    commands.append(("configs/dtc_tiny.py", demo.replace("runs/dtc_tiny", "runs/dtc_tiny_from_tiny")
                     + " --init_checkpoint=runs/tiny --config.data.tokenizer=runs/tiny/tokenizer/sentencepiece.model"))
    failures = []
    for source, command in sorted(commands, key=lambda sc: _order(sc[1])):
        argv = concrete(command, source, inputs)
        result = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
        if argv[-1] == "--help":  # absl prints the flags and exits 1
            if "--data_dir" not in result.stdout:
                failures.append(f"{source}: {' '.join(argv[1:])} printed no flags\n{result.stdout[-500:]}")
        elif result.returncode != 0:
            failures.append(f"{source}: {' '.join(argv[1:])}\n{result.stderr[-1500:]}")
    assert not failures, "\n\n".join(failures)


def _order(command: str) -> int:
    """Producers before consumers: datasets and runs before what reads them."""
    steps = [("build_dataset", ""), ("train_tokenizer", ""), ("param_count", ""), ("pretrain", "configs/tiny.py"),
             ("pretrain", "pretrain_base"), ("eval", "configs/tiny.py"), ("eval", "pretrain_base"),
             ("pretrain", "dtc_tiny.py --workdir=runs/dtc_tiny "), ("pretrain", "dtc_tiny"), ("eval", "dtc_tiny"),
             ("pretrain", "dtc_unified"), ("convert", "to_original"), ("convert", "from_original")]
    launcher = re.match(r"launch/(\w+)\.py", command).group(1)
    for rank, (name, marker) in enumerate(steps):
        if launcher == name and marker in command + " ":
            return rank
    return len(steps)
