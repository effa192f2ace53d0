"""The seven pretraining tasks on the real fixture instances: prompts, targets, the regions their
visual tokens refer to, token lengths within the caps, and the batch contract downstream."""

import collections
import re

import numpy as np
import pytest

from emma_jax import vocabulary
from emma_jax.data.batch import BatchShape, collate, task_id
from emma_jax.data.instances import Instance
from emma_jax.data.sources import SkipReport, read_instance_db
from emma_jax.data.tasks import pretraining as pt
from emma_jax.data.tokenizer import load_tokenizer

LIMITS = pt.LengthLimits(max_text_tokens=64, max_target_tokens=48)
VIS = re.compile(r"<vis_token_(\d+)>")


@pytest.fixture(scope="module")
def instances(fixtures_dir) -> list[Instance]:
    report = SkipReport()
    read = list(read_instance_db(fixtures_dir / "storage/fixtures/instances.db", fixtures_dir, report=report))
    assert report.counts == {"missing_features": 28}
    return read


@pytest.fixture(scope="module")
def tokenizer(fixtures_dir):
    return load_tokenizer(fixtures_dir / "heriot-watt/emma-base")


@pytest.fixture(scope="module")
def examples(instances, tokenizer):
    """Every task item of every fixture instance, run once with a fixed seed and encoded."""
    rng = np.random.default_rng(0)
    outputs, none = [], collections.Counter()
    for instance in instances:
        for task, index in pt.task_items(instance):
            output = pt.make_task_output(task, instance, rng, index, negatives=instances)
            if output is None:
                none[task] += 1
            else:
                outputs.append((instance, output, pt.encode_task_output(output, tokenizer, LIMITS)))
    counts = collections.Counter(output.task for _, output, _ in outputs)
    print(f"\nexamples per task: {dict(counts)}; items without a usable annotation: {dict(none)}")
    return outputs, counts, none


def _iou(a, b) -> float:
    """IoU of two xyxy boxes (written independently of the module's vectorised version)."""
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if inter > 0 else 0.0


def _best_row(box, detected) -> tuple[int, float]:
    ious = [_iou(box, d) for d in detected]
    return int(np.argmax(ious)), max(ious)


def _rows_in(text: str) -> list[int]:
    """Object rows of the visual tokens in a single-frame text (row = n - 1)."""
    return [int(n) - 1 for n in VIS.findall(text)]


def test_every_task_yields_examples_on_the_fixtures(examples):
    _, counts, none = examples
    assert set(counts) == set(pt.PRETRAINING_TASKS)
    # one per caption (101) for itm/captioning; vqa per QA pair; mlm per caption + distinct region caption
    assert counts["itm"] == counts["captioning"] == 101 and counts["vqa"] == 218
    assert counts["mlm"] > 101 and counts["visual_grounding"] == counts["dense_captioning"] == 20
    assert counts["relation_detection"] + none["relation_detection"] == 18
    assert sum(none.values()) <= 2


def test_lengths_fit_the_caps_and_ids_are_framed(examples):
    for _, output, encoded in examples[0]:
        capped = ((encoded.language_token_ids, LIMITS.max_text_tokens), (encoded.target_token_ids, LIMITS.max_target_tokens))
        for ids, cap in capped:
            assert 3 <= len(ids) <= cap and ids[0] == vocabulary.BOS_ID and ids[-1] == vocabulary.EOS_ID, output
        assert encoded.task == output.task
        n = len(encoded.object_features)
        assert encoded.object_features.shape == (n, 2048) and encoded.scene_features.shape == (1, 1024)
        np.testing.assert_array_equal(encoded.visual_token_ids, vocabulary.FIRST_VIS_TOKEN_ID + np.arange(n))
        np.testing.assert_array_equal(encoded.object_frame_tokens, vocabulary.frame_token_id(1))
        np.testing.assert_array_equal(encoded.scene_coordinates, [[0, 0, 1, 1]])


def test_visual_tokens_in_text_are_the_referenced_objects(examples):
    for _, output, encoded in examples[0]:
        rows = _rows_in(output.source_text) + _rows_in(output.target_text)
        assert tuple(rows) == output.referenced_objects, output
        ids = set(encoded.language_token_ids.tolist()) | set(encoded.target_token_ids.tolist())
        assert {vocabulary.FIRST_VIS_TOKEN_ID + r for r in rows} <= ids


def test_grounding_and_dense_captioning_point_at_the_matching_box(examples):
    checked = 0
    for instance, output, encoded in examples[0]:
        if output.task not in ("visual_grounding", "dense_captioning"):
            continue
        (row,) = output.referenced_objects
        caption = output.source_text.split(": ", 1)[1] if output.task == "visual_grounding" else output.target_text
        detected = instance.frames[0].boxes
        # some region with this caption has `row` as its best box, with IoU > 0.5
        best = [_best_row(r.box, detected) for r in instance.regions if r.caption == caption]
        assert any(b == row and iou > 0.5 for b, iou in best), output
        if output.task == "visual_grounding":
            assert output.target_text == f"<vis_token_{row + 1}>"
            np.testing.assert_array_equal(encoded.target_token_ids, [0, vocabulary.FIRST_VIS_TOKEN_ID + row, 2])
            # the reference is the annotated box of that region, not the detected box it matched
            annotated = {r.box for r in instance.regions if r.caption == caption and _best_row(r.box, detected)[0] == row}
            assert output.references == encoded.references and set(output.references) == {"box"}
            assert output.references["box"] in annotated and output.references["box"] != tuple(detected[row])
        checked += 1
    assert checked == 40


def _attribute_phrases(attributes) -> set[str]:
    """Every phrase of at most two distinct attributes, in any order."""
    return {""} | set(attributes) | {f"{a} {b}" for a in attributes for b in attributes if a != b}


def test_relation_detection_points_at_subject_and_object(examples):
    checked = 0
    for instance, output, _ in examples[0]:
        if output.task != "relation_detection":
            continue
        rows = output.referenced_objects
        detected = instance.frames[0].boxes
        found = []
        for rel in instance.relations:
            s, o = instance.objects[rel.subject], instance.objects[rel.object]
            best_s, best_o = _best_row(s.box, detected), _best_row(o.box, detected)
            if (best_s[0], best_o[0]) != rows or min(best_s[1], best_o[1]) <= 0.5:
                continue
            left, sep, right = output.target_text.partition(f" {rel.predicate} ")
            subject_ok = left.endswith(s.name) and left[: -len(s.name)].strip() in _attribute_phrases(s.attributes)
            object_ok = right.endswith(o.name) and right[: -len(o.name)].strip() in _attribute_phrases(o.attributes)
            if sep and subject_ok and object_ok:
                found.append(rel)
        assert found, output
        checked += 1
    assert checked == 17


def test_prompts_come_from_the_templates_and_targets_from_annotations(examples):
    for instance, output, _ in examples[0]:
        templates = pt.TEMPLATES[output.task]
        patterns = [re.escape(t).replace(r"\{", "{").replace(r"\}", "}") for t in templates]
        regexes = [re.compile("^" + re.sub(r"\{\w+\}", "(.+)", p) + "$", re.S) for p in patterns]
        assert any(r.match(output.source_text) for r in regexes), output.source_text
        if output.task == "captioning":
            assert output.target_text in instance.captions
            assert output.references == {"captions": instance.captions, "image": instance.instance_id}
        elif output.task == "vqa":
            asked = [qa.answers for qa in instance.qa_pairs if qa.question in output.source_text and output.target_text in qa.answers]
            assert set(output.references) == {"answers"} and output.references["answers"] in asked
        elif output.task == "itm":
            assert output.target_text in ("true", "false")
        elif output.task == "mlm":
            assert output.target_text in pt.mlm_texts(instance) and "<mask>" in output.source_text


def test_templates_are_sampled_uniformly(instances):
    instance = next(i for i in instances if i.captions)
    rng = np.random.default_rng(1)
    sources = collections.Counter(pt.captioning(instance, rng).source_text for _ in range(6000))
    assert set(sources) == set(pt.TEMPLATES["captioning"])
    assert all(abs(c / 6000 - 1 / 6) < 0.02 for c in sources.values())


def test_mlm_masks_each_word_with_probability_and_at_least_one():
    rng = np.random.default_rng(2)
    text = " ".join(f"w{k}" for k in range(20))
    masked = [pt.mask_words(text, rng, 0.3).split() for _ in range(2000)]
    rate = np.mean([[w == "<mask>" for w in words] for words in masked])
    assert abs(rate - 0.3) < 0.01
    assert all("<mask>" in pt.mask_words("dog", rng, 0.3) for _ in range(50))
    assert pt.mask_words("a", rng, 0.3) is None


def test_itm_negatives_are_half_and_from_another_image(instances):
    rng = np.random.default_rng(3)
    instance = next(i for i in instances if i.captions and len(i.image_ids) > 1)
    others = {c.strip("."): i for i in instances for c in i.captions}
    outputs = [pt.itm(instance, rng, 0, negatives=instances) for _ in range(2000)]
    negatives = [o for o in outputs if o.target_text == "false"]
    assert abs(len(negatives) / 2000 - 0.5) < 0.03
    for output in negatives:
        statement = output.source_text.split(": ", 1)[1]
        source = others[statement]
        assert source.instance_id != instance.instance_id and not set(source.image_ids) & set(instance.image_ids)
    positives = {o.source_text.split(": ", 1)[1] for o in outputs if o.target_text == "true"}
    assert positives == {instance.captions[0].strip(".")}


def test_itm_without_a_usable_negative_raises(instances):
    instance = next(i for i in instances if i.captions)
    rng = np.random.default_rng(4)
    with pytest.raises(ValueError, match=f"ITM for instance '{instance.instance_id}'"):
        for _ in range(20):
            pt.itm(instance, rng, 0, negatives=[instance], config=pt.TaskConfig(max_negative_draws=5))


def test_tasks_are_deterministic_given_the_rng(instances):
    instance = next(i for i in instances if i.relations)
    a = pt.make_task_output("relation_detection", instance, np.random.default_rng(5))
    b = pt.make_task_output("relation_detection", instance, np.random.default_rng(5))
    assert (a.source_text, a.target_text, a.referenced_objects) == (b.source_text, b.target_text, b.referenced_objects)


def test_no_match_gives_none(instances):
    instance = next(i for i in instances if i.regions)
    far = [type(r)((0.0, 0.0, 0.001, 0.001), r.caption) for r in instance.regions]
    shifted = Instance(instance.instance_id, "image", instance.frames, regions=tuple(far))
    assert pt.visual_grounding(shifted, np.random.default_rng(0)) is None
    assert pt.dense_captioning(shifted, np.random.default_rng(0)) is None


def test_truncation_dropping_a_reference_raises(instances, tokenizer):
    instance = next(i for i in instances if i.relations)
    output = pt.make_task_output("relation_detection", instance, np.random.default_rng(0))
    with pytest.raises(ValueError, match="drops referenced visual tokens"):
        pt.encode_task_output(output, tokenizer, pt.LengthLimits(max_text_tokens=4, max_target_tokens=8))


def test_videos_have_no_image_task_items(instances):
    video = Instance("clip", "video", instances[0].frames * 2, captions=("open the fridge",))
    assert pt.task_items(video) == []
    with pytest.raises(ValueError, match="needs an image instance"):
        pt.make_task_output("captioning", video, np.random.default_rng(0))


def test_encoded_examples_collate_into_the_batch_contract(examples):
    chosen = [encoded for _, _, encoded in examples[0][::40]][:8]
    shape = BatchShape(batch_size=8, num_frames=1, num_objects=36, text_length=64, target_length=48)
    batch = collate(chosen, shape)
    assert batch["object_features"].shape == (8, 36, 2048)
    np.testing.assert_array_equal(batch["task_id"][: len(chosen)], [task_id(e.task) for e in chosen])
    assert (batch["labels"][:, 0][: len(chosen)] == vocabulary.BOS_ID).all()
