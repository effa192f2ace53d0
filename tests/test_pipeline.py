"""TFDS ArrayRecord dataset and the input pipeline: index, fixed shapes, determinism, restart,
per-process shards (by arguments and in a real two-process `jax.distributed` run)."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from emma_jax.data import pipeline as pl
from emma_jax.data import synthetic, tfds_builder
from emma_jax.data.batch import FILLER_TASK_ID, BatchShape
from emma_jax.data.sampler import SamplerState
from emma_jax.data.tasks.pretraining import LengthLimits, task_items
from emma_jax.data.tokenizer import load_tokenizer

NUM_TRAIN = 36
SEED = 11
BUCKETS_4 = (BatchShape(4, 1, 4, 40, 24), BatchShape(4, 2, 16, 40, 24))  # per-process batch 4
LIMITS = LengthLimits(max_text_tokens=40, max_target_tokens=24)
REPO = Path(__file__).resolve().parents[1]


def _train_instances():
    """Half of them small enough for the 4-object bucket, so that both buckets occur."""
    small = synthetic.synthetic_instances(NUM_TRAIN // 2, seed=SEED, max_regions=4, max_frames=2)
    return small + synthetic.synthetic_instances(NUM_TRAIN // 2, seed=SEED + 2, max_regions=8, max_frames=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("tfds")
    sources = {"train": _train_instances, "validation": lambda: synthetic.synthetic_instances(8, seed=SEED + 1)}
    tfds_builder.build(data_dir, sources, num_shards=3)
    builder = tfds_builder.load(data_dir)
    return data_dir, builder.as_data_source()["train"], builder.info.metadata["train"]


@pytest.fixture(scope="module")
def tokenizer(fixtures_dir):
    return load_tokenizer(fixtures_dir / "heriot-watt/emma-base")


@pytest.fixture(scope="module")
def example_fn(tokenizer, dataset):
    return pl.pretraining_example_fn(tokenizer, pl.negative_pool(dataset[1], dataset[2]), limits=LIMITS)


def _pipeline(dataset, example_fn, *, global_batch=4, buckets=BUCKETS_4, process_index=0, process_count=1, **kw):
    _, source, index = dataset
    config = pl.PipelineConfig(global_batch_size=global_batch, buckets=buckets, seed=3, **kw)
    return pl.PretrainingPipeline(source, index, example_fn, config, process_index=process_index, process_count=process_count)


def test_records_keep_source_order_and_index_counts_task_items(dataset):
    data_dir, source, index = dataset
    instances = _train_instances()
    assert len(source) == NUM_TRAIN
    assert len(list(Path(data_dir).glob("emma_pretraining/1.0.0/*train.array_record-*"))) == 3
    records = source.__getitems__(list(range(NUM_TRAIN)))
    assert [r["record_index"] for r in records] == list(range(NUM_TRAIN))  # source order, across 3 shards
    assert [r["instance_id"].decode() for r in records] == [x.instance_id for x in instances]
    expected = {}
    for record, instance in enumerate(instances):
        for task, item in task_items(instance):
            expected.setdefault(task, []).append([record, item])
    for task, rows in index.task_examples.items():
        np.testing.assert_array_equal(rows.reshape(-1, 2), np.array(expected.get(task, []), np.int64).reshape(-1, 2))
    np.testing.assert_array_equal(index.num_frames, [len(x.frames) for x in instances])
    assert index.num_frames.max() == 2  # videos are indexed, though no image task uses them
    assert all(index.task_sizes[t] > 0 for t in ("mlm", "captioning", "vqa"))


def test_building_without_sources_over_a_dataset_or_reading_an_empty_dir_fails_clearly(tmp_path, dataset):
    with pytest.raises(FileNotFoundError, match="no EmmaPretraining dataset"):
        tfds_builder.load(tmp_path)
    with pytest.raises(ValueError, match="split_sources"):
        tfds_builder.build(tmp_path, {})
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        tfds_builder.build(dataset[0], {"train": _train_instances})


def _take(pipeline, n):
    return [next(pipeline) for _ in range(n)]


def _assert_batches_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for key in x:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key)


def test_batches_have_bucket_shapes_and_are_deterministic(dataset, example_fn):
    batches = _take(_pipeline(dataset, example_fn), 6)
    _assert_batches_equal(batches, _take(_pipeline(dataset, example_fn, num_threads=2, prefetch=3), 6))
    object_sizes = set()
    for batch in batches:
        n = batch["object_features"].shape[1]
        object_sizes.add(n)
        shape = next(b for b in BUCKETS_4 if b.num_objects == n)
        assert batch["language_token_ids"].shape == (4, shape.text_length)
        assert batch["labels"].shape == (4, shape.target_length)
        assert batch["attention_mask"].shape == (4, shape.encoder_length)
        frames = batch["attention_mask"][:, : shape.num_frames].sum(1)
        objects = batch["attention_mask"][:, shape.num_frames : shape.num_frames + n].sum(1)
        needs_the_larger = (frames > 1) | (objects > BUCKETS_4[0].num_objects)
        assert objects.max() <= n and (shape is BUCKETS_4[0]) != needs_the_larger.any()  # smallest bucket that fits
    assert object_sizes == {4, 16}  # both buckets occur over 6 steps


def test_worker_processes_make_the_same_batches(dataset, example_fn):
    reference = _take(_pipeline(dataset, example_fn), 4)
    pipe = _pipeline(dataset, example_fn, num_workers=1)
    try:
        batches = _take(pipe, 4)
        _assert_batches_equal(batches, reference)
        assert all(type(v) is np.ndarray for v in batches[0].values())  # copied out of shared memory
    finally:
        pipe.close()


@pytest.mark.parametrize("mixing", ["example", "epoch", "batch"])
def test_restore_continues_the_same_batches(dataset, example_fn, mixing):
    reference = _take(_pipeline(dataset, example_fn, mixing=mixing, num_threads=2), 7)
    first = _pipeline(dataset, example_fn, mixing=mixing)
    _take(first, 3)
    saved = json.loads(json.dumps(first.state.to_dict()))  # as the checkpoint stores it
    first.close()
    resumed = _pipeline(dataset, example_fn, mixing=mixing)
    resumed.restore(SamplerState.from_dict(saved))
    _assert_batches_equal(_take(resumed, 4), reference[3:])
    assert resumed.state.step == 7


def test_process_batches_are_slices_of_the_single_process_batch(dataset, example_fn):
    """Two processes (index/count arguments) read disjoint halves of each global batch; stacked,
    they are exactly the batch one process with the whole global batch reads."""
    buckets_8 = tuple(BatchShape(8, b.num_frames, b.num_objects, b.text_length, b.target_length) for b in BUCKETS_4)
    whole = _take(_pipeline(dataset, example_fn, global_batch=8, buckets=buckets_8), 3)
    halves = [_take(_pipeline(dataset, example_fn, global_batch=8, process_index=p, process_count=2), 3) for p in (0, 1)]
    stacked = [{k: np.concatenate([h0[k], h1[k]]) for k in h0} for h0, h1 in zip(*halves)]
    _assert_batches_equal(stacked, whole)


def test_a_state_saved_by_one_process_resumes_on_two(dataset, example_fn):
    buckets_8 = tuple(BatchShape(8, b.num_frames, b.num_objects, b.text_length, b.target_length) for b in BUCKETS_4)
    single = _pipeline(dataset, example_fn, global_batch=8, buckets=buckets_8)
    _take(single, 2)
    saved = single.state
    expected = _take(single, 2)
    halves = []
    for p in (0, 1):
        pipe = _pipeline(dataset, example_fn, global_batch=8, process_index=p, process_count=2)
        pipe.restore(saved)
        halves.append(_take(pipe, 2))
    _assert_batches_equal([{k: np.concatenate([a[k], b[k]]) for k in a} for a, b in zip(*halves)], expected)


def test_one_epoch_of_one_task_over_two_processes_covers_it_once(dataset, example_fn):
    index = dataset[2]
    rows = index.task_examples["captioning"]
    reads = []  # (step, slot, process, (record, item)) of every slot either process reads
    for p in (0, 1):
        pipe = _pipeline(dataset, example_fn, global_batch=8, tasks=("captioning",), process_index=p, process_count=2)
        state = pipe.sampler.initial_state()
        for _ in range(-(-len(rows) // 8)):
            draw, state = pipe.sampler.draw(state)
            reads += [(r.step, r.slot, p, (r.record, r.item)) for r in pipe.steps.local_requests(draw)]
    reads.sort()
    assert len({(step, slot) for step, slot, _, _ in reads}) == len(reads)  # no slot read twice
    first_epoch = [key for _, _, _, key in reads[: len(rows)]]
    assert sorted(first_epoch) == sorted(map(tuple, rows.tolist()))  # each example exactly once
    assert {p for _, _, p, _ in reads[: len(rows)]} == {0, 1}


def test_ordered_shards_are_disjoint_and_cover_the_split(dataset, example_fn):
    _, source, index = dataset
    tasks = ("captioning", "vqa")
    shares = [pl.ordered_requests(index, tasks, p, 3) for p in range(3)]
    keys = [[(r.task, r.record, r.item) for r in share] for share in shares]
    assert sum(map(len, keys)) == len({k for share in keys for k in share})
    assert {k for share in keys for k in share} == {(t, r, i) for t in tasks for r, i in index.task_examples[t].tolist()}
    runs = [list(pl.ordered_batches(source, index, example_fn, BUCKETS_4, tasks=tasks, process_index=p, process_count=3)) for p in range(3)]
    assert len({len(run) for run in runs}) == 1
    for pairs in zip(*runs):
        assert len({b["object_features"].shape for b, _ in pairs}) == 1  # same bucket on every process
    real_rows = sum(int((b["task_id"] != FILLER_TASK_ID).sum()) for run in runs for b, _ in run)
    assert real_rows == sum(map(len, keys))
    # Each row's references: every caption of the image, every answer of the question; {} for fillers.
    instances = pl.LazyInstances(source)
    for (batch, references), share in zip((pair for run in runs for pair in run), (s[k : k + 4] for s in shares for k in range(0, len(s), 4))):
        assert len(references) == len(batch["task_id"])
        for row, refs in enumerate(references):
            if batch["task_id"][row] == FILLER_TASK_ID:
                assert refs == {}
                continue
            request, instance = share[row], instances[share[row].record]
            if request.task == "captioning":
                assert refs == {"captions": tuple(instance.captions), "image": instance.instance_id}
            else:
                assert refs == {"answers": instance.qa_pairs[request.item].answers}


def test_choose_bucket_takes_the_shortest_that_fits():
    buckets = pl.check_buckets((BatchShape(2, 1, 100, 8, 8), BatchShape(2, 2, 10, 8, 8), BatchShape(2, 1, 36, 8, 8)))
    assert pl.choose_bucket(buckets, 1, 5) == BatchShape(2, 2, 10, 8, 8)
    assert pl.choose_bucket(buckets, 1, 20) == BatchShape(2, 1, 36, 8, 8)
    assert pl.choose_bucket(buckets, 1, 50) == BatchShape(2, 1, 100, 8, 8)
    with pytest.raises(ValueError, match="no bucket holds"):
        pl.choose_bucket(buckets, 3, 1)
    with pytest.raises(ValueError, match="one .per-process. batch size"):
        pl.check_buckets((BatchShape(2, 1, 4, 8, 8), BatchShape(4, 2, 4, 8, 8)))
    with pytest.raises(ValueError, match="same .frames, objects."):
        pl.check_buckets((BatchShape(2, 1, 4, 8, 8), BatchShape(2, 1, 4, 16, 8)))


def test_bad_configurations_fail_early(dataset, example_fn):
    with pytest.raises(ValueError, match="per-process share"):
        _pipeline(dataset, example_fn, global_batch=8)
    with pytest.raises(ValueError, match="no bucket holds"):
        _pipeline(dataset, example_fn, buckets=(BatchShape(4, 1, 4, 40, 24),))
    with pytest.raises(ValueError, match="not in the dataset"):
        _pipeline(dataset, example_fn, tasks=("action_execution",))


_WORKER = """
import json, sys
import numpy as np
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
port, pid, data_dir, tokenizer_dir, out = sys.argv[1:]
jax.distributed.initialize(f"127.0.0.1:{port}", 2, int(pid))
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from emma_jax.data import pipeline as pl, tfds_builder
from emma_jax.data.batch import BatchShape
from emma_jax.data.tasks.pretraining import LengthLimits
from emma_jax.data.tokenizer import load_tokenizer
builder = tfds_builder.load(data_dir)
source, index = builder.as_data_source()["train"], builder.info.metadata["train"]
fn = pl.pretraining_example_fn(load_tokenizer(tokenizer_dir), pl.negative_pool(source, index), limits=LengthLimits(40, 24))
config = pl.PipelineConfig(8, (BatchShape(4, 1, 4, 40, 24), BatchShape(4, 2, 16, 40, 24)), seed=3)
pipe = pl.PretrainingPipeline(source, index, fn, config, process_index=jax.process_index(), process_count=jax.process_count())
mesh = Mesh(np.array(jax.devices()), ("data",))
result = {"requests": [], "global_sums": []}
state = pipe.sampler.initial_state()
for step in range(3):
    draw, state = pipe.sampler.draw(state)
    result["requests"].append([[r.record, r.item, r.slot] for r in pipe.steps.local_requests(draw)])
    batch = next(pipe)
    ids = jax.make_array_from_process_local_data(NamedSharding(mesh, PartitionSpec("data")), batch["language_token_ids"])
    assert ids.shape == (8, 40), ids.shape
    result["global_sums"].append(int(jax.jit(lambda x: x.sum())(ids)))
    np.save(f"{out}.{step}.npy", batch["language_token_ids"])
json.dump(result, open(out, "w"))
jax.distributed.shutdown()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_real_two_process_run_reads_disjoint_halves(dataset, example_fn, fixtures_dir, tmp_path):
    data_dir = dataset[0]
    script = tmp_path / "worker.py"
    script.write_text(textwrap.dedent(_WORKER))
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}
    port = _free_port()
    outs = [tmp_path / f"out{p}.json" for p in (0, 1)]
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(port), str(p), str(data_dir), str(fixtures_dir / "heriot-watt/emma-base"), str(outs[p])],
            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )
        for p in (0, 1)
    ]
    for proc in procs:
        output, _ = proc.communicate(timeout=120)
        assert proc.returncode == 0, output[-3000:]
    results = [json.loads(out.read_text()) for out in outs]

    buckets_8 = (BatchShape(8, 1, 4, 40, 24), BatchShape(8, 2, 16, 40, 24))
    whole = _pipeline(dataset, example_fn, global_batch=8, buckets=buckets_8)
    state = whole.sampler.initial_state()
    for step in range(3):
        draw, state = whole.sampler.draw(state)
        expected = [[r.record, r.item, r.slot] for r in whole.steps.local_requests(draw)]
        got = results[0]["requests"][step] + results[1]["requests"][step]
        assert got == expected  # disjoint halves (slots 0-3 and 4-7) whose union is the global batch
        ids = next(whole)["language_token_ids"]
        halves = [np.load(f"{out}.{step}.npy") for out in outs]
        np.testing.assert_array_equal(np.concatenate(halves), ids)
        assert results[0]["global_sums"][step] == results[1]["global_sums"][step] == int(ids.sum())


def test_fixture_database_round_trips_through_array_record_into_batches(fixtures_dir, tmp_path, tokenizer):
    from emma_jax.data import sources

    db = fixtures_dir / "storage/fixtures/instances.db"
    report = sources.SkipReport()
    read = lambda: sources.read_instance_db(db, fixtures_dir, report=report)  # noqa: E731
    builder = tfds_builder.build(tmp_path, {"train": read}, num_shards=2)
    source, index = builder.as_data_source()["train"], builder.info.metadata["train"]
    originals = list(sources.read_instance_db(db, fixtures_dir))
    assert len(source) == len(originals) == 62 - report.counts["missing_features"] > 0
    for k in (0, len(originals) - 1):
        back = pl.LazyInstances(source)[k]
        np.testing.assert_array_equal(back.frames[0].region_features, originals[k].frames[0].region_features)
        assert back.captions == originals[k].captions and back.qa_pairs == originals[k].qa_pairs
    assert index.num_regions.max() == 36
    fn = pl.pretraining_example_fn(tokenizer, pl.negative_pool(source, index), limits=LIMITS)
    config = pl.PipelineConfig(4, (BatchShape(4, 1, 36, 40, 24),), tasks=tuple(t for t, n in index.task_sizes.items() if n))
    batch = next(pl.PretrainingPipeline(source, index, fn, config))
    assert batch["object_features"].shape == (4, 36, 2048)
    assert (batch["task_id"] >= 0).all()
