import json

import numpy as np
import pytest

from sarm_jax.data import annotations as ann
from sarm_jax.data.labels import build_labels, read_annotation_records, save_labels, write_annotation_records
from sarm_jax.data.synthetic import synthetic_records

PROTOCOLS = {"sparse": ("A", "B"), "dense": ("a1", "a2", "b1")}


def records():
    return [
        {"episode_id": "s0", "task": "t", "num_frames": 10, "annotations": {"sparse": [("A", 0, 3), ("B", 4, 9)]}},
        {"episode_id": "s1", "task": "t", "num_frames": 10, "annotations": {"sparse": [("A", 0, 7), ("B", 8, 9)]}},
        {"episode_id": "s2", "task": "t", "num_frames": 10, "annotations": {"sparse": [("A", 0, 3)]}},
        {"episode_id": "s3", "task": "t", "num_frames": 10, "annotations": {"sparse": [("A", 0, 3), ("B", 4, 9)]},
         "mistakes": [(2, 3)]},
        {"episode_id": "d0", "task": "t", "num_frames": 6,
         "annotations": {"dense": [("a1", 0, 1), ("a2", 2, 3), ("b1", 4, 5)]}},
    ]


def test_build_labels_priors_per_protocol_and_targets():
    ls = build_labels(records(), PROTOCOLS)
    np.testing.assert_allclose(ls.proportions["sparse"], [0.6, 0.4])
    np.testing.assert_allclose(ls.proportions["dense"], [1 / 3] * 3)
    assert [e.episode_id for e in ls.episodes] == ["s0", "s1", "d0"]
    np.testing.assert_allclose(ls.episodes[0].progress[[0, 3, 4, 6, 9]], [0, 0.6, 0.6, 0.76, 1.0], atol=1e-6)
    s = ls.summaries["sparse"]
    assert (s.total, s.kept, s.not_kept) == (4, 2, {ann.MISSING: 1, ann.MISTAKE: 1})
    assert "2/4 trajectories kept" in ls.report() and "A=0.600" in ls.report()


def test_undeclared_protocol_is_an_error():
    recs = records() + [{"episode_id": "x", "task": "t", "num_frames": 3, "annotations": {"medium": []}}]
    with pytest.raises(ann.AnnotationError, match="episode 'x': annotation protocol 'medium' is not declared"):
        build_labels(recs, PROTOCOLS)


def test_jsonl_round_trip(tmp_path):
    path = write_annotation_records(tmp_path / "a.jsonl", records())
    back = read_annotation_records(path)
    assert [r["episode_id"] for r in back] == ["s0", "s1", "s2", "s3", "d0"]
    assert back[0]["annotations"]["sparse"] == [ann.Subtask("A", 0, 3), ann.Subtask("B", 4, 9)]
    assert back[3]["mistakes"] == [(2, 3)]
    np.testing.assert_allclose(build_labels(back, PROTOCOLS).proportions["sparse"], [0.6, 0.4])


@pytest.mark.parametrize("line,message", [
    ("{not json", "a.jsonl:2: not valid JSON"),
    (json.dumps({"episode_id": "e", "task": "t", "num_frames": "10", "annotations": {}}),
     "a.jsonl:2: field 'num_frames' must be a int"),
    (json.dumps({"episode_id": "s0", "task": "t", "num_frames": 10, "annotations": {}}),
     "a.jsonl:2: episode 's0' already appears on line 1"),
    (json.dumps({"episode_id": "e", "task": "t", "num_frames": 10, "annotations": {"sparse": [["A", 5, 2]]}}),
     "a.jsonl:2: trajectory 'e': subtask 'A': end frame 2 is before start frame 5"),
])
def test_jsonl_errors_name_file_and_line(tmp_path, line, message):
    first = json.dumps({"episode_id": "s0", "task": "t", "num_frames": 10, "annotations": {}})
    (tmp_path / "a.jsonl").write_text(first + "\n" + line + "\n")
    with pytest.raises(ann.AnnotationError) as e:
        read_annotation_records(tmp_path / "a.jsonl")
    assert message in str(e.value)


def test_missing_annotation_file(tmp_path):
    with pytest.raises(ann.AnnotationError, match="does not exist"):
        read_annotation_records(tmp_path / "nope.jsonl")


def test_save_labels_npz(tmp_path):
    ls = build_labels(records(), PROTOCOLS)
    with np.load(save_labels(tmp_path / "labels.npz", ls)) as z:
        np.testing.assert_array_equal(z["offsets"], [0, 10, 20, 26])
        np.testing.assert_array_equal(z["protocol"], ["sparse", "sparse", "dense"])
        np.testing.assert_allclose(z["progress"][10:20], ls.episodes[1].progress)
    assert not list(tmp_path.glob("*.tmp"))


def test_synthetic_defects_are_caught_with_their_reason():
    recs = synthetic_records(300, ["A", "B", "C"], [0.2, 0.3, 0.5], defect_rate=0.4, seed=1)
    ls = build_labels(recs, {"sparse": ["A", "B", "C"]})
    verdict = {r["episode_id"]: r["tags"]["defect"] for r in recs}
    kept = {e.episode_id for e in ls.episodes}
    assert kept == {k for k, d in verdict.items() if not d}
    expected = {}
    for d in verdict.values():
        if d:
            expected[d] = expected.get(d, 0) + 1
    assert ls.summaries["sparse"].not_kept == expected and len(expected) == 7
    np.testing.assert_allclose(ls.proportions["sparse"], [0.2, 0.3, 0.5], atol=0.02)


@pytest.mark.parametrize("mistakes,message", [
    ([[5]], "field 'mistakes': segment 0 must be a pair [start, end] of integer frames, got [5]"),
    ("abc", "field 'mistakes' must be a list of [start, end] frame pairs, got 'abc'"),
    ([[2, 3], [500, 99999]], "field 'mistakes': segment 1 [500, 99999] must satisfy 0 <= start <= end < num_frames (600)"),
    ([[7, 6]], "field 'mistakes': segment 0 [7, 6] must satisfy 0 <= start <= end < num_frames (600)"),
    ([[1.5, 3]], "field 'mistakes': segment 0 must be a pair [start, end] of integer frames, got [1.5, 3]"),
])
def test_malformed_mistakes_are_an_error_naming_episode_and_field(tmp_path, mistakes, message):
    rec = {"episode_id": "e0", "task": "t", "num_frames": 600, "annotations": {"sparse": [["A", 0, 9], ["B", 10, 599]]},
           "mistakes": mistakes}
    (tmp_path / "a.jsonl").write_text(json.dumps(rec) + "\n")
    with pytest.raises(ann.AnnotationError) as e:
        read_annotation_records(tmp_path / "a.jsonl")
    assert str(e.value) == f"{tmp_path / 'a.jsonl'}:1: trajectory 'e0': {message}"
    # The same record given to build_labels directly (e.g. from dataset metadata) is no mistake segment either.
    with pytest.raises(ann.AnnotationError) as e:
        build_labels([rec], PROTOCOLS)
    assert str(e.value) == f"trajectory 'e0': {message}"


@pytest.mark.parametrize("num_frames", [0, -5])
def test_num_frames_must_be_at_least_one(tmp_path, num_frames):
    rec = {"episode_id": "e0", "task": "t", "num_frames": num_frames, "annotations": {"sparse": []}}
    (tmp_path / "a.jsonl").write_text(json.dumps(rec) + "\n")
    with pytest.raises(ann.AnnotationError) as e:
        read_annotation_records(tmp_path / "a.jsonl")
    assert str(e.value) == f"{tmp_path / 'a.jsonl'}:1: trajectory 'e0': field 'num_frames' must be an integer >= 1, got {num_frames}"
    with pytest.raises(ann.AnnotationError, match=r"^trajectory 'e0': field 'num_frames' must be an integer >= 1"):
        build_labels([rec], PROTOCOLS)
