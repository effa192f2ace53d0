"""DTC fine-tuning input: SimBot frame files, example slots, sampled and ordered batches, the loop.

Real data where it exists: the original's instruction databases in the fixtures, with feature
files written here in the original's `{"frames": [{"image", "features"}]}` layout (the fixtures
hold none); generated instructions in the original's schema beside them.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.data import downstream_pipeline as dp
from emma_jax.data.batch import FILLER_TASK_ID, IGNORE_LABEL
from emma_jax.data.instances import InvalidInstanceError
from emma_jax.data.sources.errors import MissingFeaturesError
from emma_jax.data.sources.simbot import ObjectNames, parse_instance, read_action_frames, read_instances
from emma_jax.data.tasks import downstream as ds
from emma_jax.data.tokenizer import load_tokenizer

torch = pytest.importorskip("torch")
DB_DIR = Path("storage") / "fixtures" / "db"


def feature_dict(rng: np.random.Generator, num_regions: int) -> dict:
    corners = np.sort(rng.uniform(0, 300, (num_regions, 2, 2)), axis=1)
    return {
        "bbox_features": torch.from_numpy(rng.uniform(0, 5, (num_regions, 2048)).astype(np.float32)),
        "bbox_coords": torch.from_numpy(np.concatenate([corners[:, 0], corners[:, 1]], -1).astype(np.float32)),
        "bbox_probas": torch.from_numpy(rng.dirichlet(np.ones(1595), num_regions).astype(np.float32)),
        "cnn_features": torch.from_numpy(rng.uniform(0, 2, 1024).astype(np.float32)),
        "width": 300,
        "height": 300,
    }


def write_action_file(path: Path, num_frames: int, rng: np.random.Generator, num_regions: int = 8) -> list[dict]:
    frames = [{"image": f"frame_{k}.png", "features": feature_dict(rng, num_regions)} for k in range(num_frames)]
    torch.save({"frames": frames}, path)
    return frames


def write_features(instances, directory: Path, skip: int | None = None) -> None:
    """One feature file per action, as many frames as its colour images; instance `skip` gets none."""
    rng = np.random.default_rng(0)
    for i, x in enumerate(instances):
        for a in x.actions:
            if i != skip:
                write_action_file(directory / f"{x.mission_id}_action{a.id}.pt", len(a.color_images), rng)


@pytest.fixture(scope="module")
def bpe(fixtures_dir):
    return load_tokenizer(fixtures_dir / "heriot-watt" / "emma-base", "combined")


@pytest.fixture(scope="module")
def generated() -> dp.DownstreamSplit:
    rows = [ds.synthetic_simbot_example(i, seed=3) for i in range(30)]
    instances = [parse_instance(row, f"gen:{i}") for i, (row, _) in enumerate(rows)]
    return dp.memory_split(instances, [frames for _, frames in rows], ds.synthetic_names())


ALL_TASKS = (ds.ROUTING_TASK, ds.ACTION_TASK, ds.GROUNDING_TASK)
SETTINGS = dp.FormatSettings(max_text_tokens=64, max_target_tokens=32, shuffle_objects=True)


def buckets(batch_size: int, max_frames: int = 2) -> tuple:
    return dp.frame_buckets((1,), max_frames, batch_size, objects_per_frame=36, text_length=64, target_length=32)


# --- feature files --------------------------------------------------------------------------


def test_action_frames_read_back_as_torch_wrote_them(tmp_path):
    written = write_action_file(tmp_path / "m_action0.pt", 2, np.random.default_rng(1), num_regions=5)
    frames = read_action_frames(tmp_path / "m_action0.pt", item="x", expected=2)
    assert len(frames) == 2
    for frame, raw in zip(frames, written):
        features = raw["features"]
        np.testing.assert_array_equal(frame.region_features, features["bbox_features"].numpy())
        np.testing.assert_array_equal(frame.scene_features, features["cnn_features"].numpy())
        np.testing.assert_allclose(frame.boxes, features["bbox_coords"].numpy() / 300, rtol=1e-6)
        np.testing.assert_array_equal(frame.region_classes, features["bbox_probas"].numpy().argmax(-1))


def test_bad_action_files_name_the_file_and_what_was_expected(tmp_path):
    path = tmp_path / "m_action3.pt"
    write_action_file(path, 1, np.random.default_rng(0))
    with pytest.raises(InvalidInstanceError, match=r"instance 7 action 3: .*m_action3.pt has 1 frames, the action has 4"):
        read_action_frames(path, item="instance 7 action 3", expected=4)
    torch.save({"bbox_features": torch.zeros(1, 2048)}, tmp_path / "image.pt")
    with pytest.raises(InvalidInstanceError, match="image.pt has no 'frames' list"):
        read_action_frames(tmp_path / "image.pt", item="y")
    torch.save({"frames": [{"image": "a.png", "features": {"width": 300}}]}, tmp_path / "partial.pt")
    with pytest.raises(InvalidInstanceError, match=r"partial.pt frame 0\): the feature dict lacks \['bbox_features'"):
        read_action_frames(tmp_path / "partial.pt", item="z")
    with pytest.raises(MissingFeaturesError, match="absent.pt does not exist"):
        read_action_frames(tmp_path / "absent.pt", item="w")


# --- items ----------------------------------------------------------------------------------


def test_items_cover_each_task_with_label_groups(generated):
    items = dp.split_items(generated.instances, generated.names, ALL_TASKS, max_frames=15)
    by_task = collections.Counter(item.task for item in items)
    searches = sum(x.actions[0].type == "Search" for x in generated.instances)
    assert by_task[ds.ROUTING_TASK] == len(generated.instances)
    assert by_task[ds.GROUNDING_TASK] == searches
    assert by_task[ds.ACTION_TASK] == sum(len(x.actions) for x in generated.instances if x.actions[0].type != "Search")
    for item in items:  # the group is the label the unaugmented example gets
        example = dp.format_item(generated, item, _Chars(), SETTINGS, None)
        assert item.group == f"{item.task}/{example.group}", item


def test_action_history_keeps_the_last_max_frames_actions(generated):
    index = next(i for i, x in enumerate(generated.instances) if len(x.actions) == 2 and x.actions[0].type != "Search")
    items = [i for i in dp.split_items(generated.instances, generated.names, (ds.ACTION_TASK,), max_frames=1) if i.instance == index]
    assert [(i.first_action, i.stop_action, i.num_frames) for i in items] == [(0, 1, 1), (1, 2, 1)]
    example = dp.format_item(generated, items[1], _Chars(), SETTINGS, None)
    whole = ds.format_action_execution(generated.instances[index], generated.action_frames(index), _Chars(), generated.names)
    assert example.target_text == whole.target_text.split(". ", 1)[1].replace("<frame_token_2>", "<frame_token_1>")
    assert example.instance_id.endswith("#2") and example.encoded.scene_features.shape[0] == 1


def test_weights_follow_the_originals_group_temperature(generated):
    items = dp.split_items(generated.instances, generated.names, ALL_TASKS, max_frames=15)
    weights = dp.sampling_weights(items, temperature=1.3)
    counts = collections.Counter(item.group for item in items)
    share = collections.defaultdict(float)
    for item, w in zip(items, weights):
        share[item.group] += w
    expected = {g: c ** (1 - 1 / 1.3) for g, c in counts.items()}
    total = sum(expected.values())
    for group, value in share.items():
        assert value == pytest.approx(expected[group] / total, rel=1e-9)
    stream = dp.DownstreamBatches(generated, items, _Chars(), SETTINGS, buckets(4), global_batch_size=4,
                                  rows=slice(0, 4), weights=weights, seed=0)  # fmt: skip
    drawn = collections.Counter(items[i].group for k in range(3000) for i in stream.draw(k))
    for group, value in share.items():
        assert drawn[group] / 12000 == pytest.approx(value, abs=0.02)


# --- batches --------------------------------------------------------------------------------


def _stream(split, rows: slice, *, weights=True, tokenizer=None):
    items = dp.split_items(split.instances, split.names, ALL_TASKS, max_frames=2)
    w = dp.sampling_weights(items, 1.3) if weights else None
    return dp.DownstreamBatches(split, items, tokenizer or _Chars(), SETTINGS, buckets(rows.stop - rows.start),
                                global_batch_size=8, rows=rows, weights=w, seed=5)  # fmt: skip


@pytest.mark.parametrize("weights", [True, False])
def test_batches_depend_on_seed_and_step_only_and_two_processes_split_the_rows(generated, weights):
    whole = _stream(generated, slice(0, 8), weights=weights)
    first, second = _stream(generated, slice(0, 4), weights=weights), _stream(generated, slice(4, 8), weights=weights)
    for k in (0, 3, 7):
        batch = whole.batch(k)
        np.testing.assert_array_equal(batch["labels"], whole.batch(k)["labels"])
        halves = first.batch(k), second.batch(k)
        for key in batch:
            np.testing.assert_array_equal(np.concatenate([h[key] for h in halves]), batch[key], err_msg=key)
    resumed = _stream(generated, slice(0, 8), weights=weights)
    resumed.restore({"next_batch": 3})
    np.testing.assert_array_equal(next(resumed)["object_features"], whole.batch(3)["object_features"])
    assert resumed.state() == {"next_batch": 4}


def test_unweighted_epochs_visit_every_item_once(generated):
    stream = _stream(generated, slice(0, 8), weights=False)
    n = len(stream.items)
    epoch = np.concatenate([stream.draw(k) for k in range(n // 8)])
    assert len(set(epoch.tolist())) == len(epoch) == n // 8 * 8


def test_batches_carry_augmentations_and_masked_past_actions(generated, bpe):
    stream = _stream(generated, slice(0, 8), tokenizer=bpe)
    routes, frames = collections.Counter(), set()
    for k in range(12):
        batch = stream.batch(k)
        frames.add(batch["scene_features"].shape[1])
        for row in range(8):
            labels = batch["labels"][row]
            text = bpe.decode(labels[labels != IGNORE_LABEL].tolist())
            if batch["task_id"][row] == ds_task_id(ds.ROUTING_TASK):
                routes[text.split()[0].replace("<s>", "")] += 1
            if batch["task_id"][row] == ds_task_id(ds.ACTION_TASK):
                assert text.count(".") == 1  # only the last action carries loss
    assert routes["<act><no_match>"] > 0 and routes["<act><one_match>"] > 0  # negatives made on the fly
    assert frames == {1, 2}  # the smallest bucket that holds the batch


def ds_task_id(name: str) -> int:
    from emma_jax.data.batch import task_id

    return task_id(name)


def test_ordered_batches_give_each_item_once_on_matching_shapes(generated):
    items = dp.split_items(generated.instances, generated.names, ALL_TASKS, max_frames=2)
    per_process = [list(dp.ordered_batches(generated, items, _Chars(), SETTINGS, buckets(4), process_index=p, process_count=2))
                   for p in range(2)]  # fmt: skip
    assert len(per_process[0]) == len(per_process[1])
    for (a, _), (b, _) in zip(*per_process):
        assert a["object_features"].shape == b["object_features"].shape
    seen = [e.instance_id + e.encoded.task for part in per_process for _, examples in part for e in examples]
    assert len(seen) == len(set(seen)) == len(items)
    rows = sum(int((batch["task_id"] != FILLER_TASK_ID).sum()) for part in per_process for batch, _ in part)
    assert rows == len(items)


# --- the original's databases with feature files ---------------------------------------------


def test_fixture_databases_train_and_skip_instructions_without_features(fixtures_dir, tmp_path, bpe):
    instances = read_instances(fixtures_dir / DB_DIR / "simbot_instructions_train.db")
    write_features(instances, tmp_path, skip=4)
    assert dp.missing_feature_files(instances, tmp_path) == [4]
    kept = [x for i, x in enumerate(instances) if i != 4]
    split = dp.file_split(kept, tmp_path, ObjectNames())
    items = dp.split_items(split.instances, split.names, ALL_TASKS, max_frames=3)
    assert collections.Counter(i.task for i in items) == {ds.ROUTING_TASK: 9, ds.ACTION_TASK: sum(len(x.actions) for x in kept)}
    stream = dp.DownstreamBatches(split, items, bpe, SETTINGS, buckets(8, max_frames=3), global_batch_size=8,
                                  rows=slice(0, 8), weights=dp.sampling_weights(items, 1.3), seed=0)  # fmt: skip
    batch = next(stream)
    real = batch["task_id"] != FILLER_TASK_ID
    assert real.all() and batch["object_features"].shape[2] == 2048
    assert np.isin(batch["visual_token_ids"][batch["attention_mask"][:, batch["scene_features"].shape[1]:-64] == 1],
                   np.arange(vocabulary.FIRST_VIS_TOKEN_ID, vocabulary.FIRST_VIS_TOKEN_ID + 8)).all()  # fmt: skip
    validation = list(dp.ordered_batches(split, items, bpe, SETTINGS, buckets(8, max_frames=3)))
    assert sum(len(examples) for _, examples in validation) == len(items)
    texts = {e.source_text for _, examples in validation for e in examples}
    assert any(t.startswith("act according to the instruction: inventory: empty. <<commander>> ") for t in texts)


class _Chars:
    """A tokenizer for tests that do not need real ids: one id per character, `.` = 46."""

    def encode(self, text: str, *, add_special_tokens: bool = True, max_length: int | None = None) -> list[int]:
        ids = [0] + [min(ord(c), 10000) for c in text] + [2]
        return ids[:max_length] if max_length else ids

    def token_to_id(self, token: str) -> int:
        return ord(token) if len(token) == 1 else 10000
