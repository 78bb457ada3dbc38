"""experiments/benchmarks/sarm_label_throughput.py: the labelling benchmark runs the real path.

Tiny sizes (a tiny random CLIP, a 1-layer x 32 SARM, 3 episodes of 20 frames at 32x32) so it
runs on the CPU; the figures themselves are only checked for sanity, the behaviour exactly.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scripts import load_script

pytestmark = pytest.mark.compile_bound

pytest.importorskip("torch")

EPISODES, FRAMES = 3, 20
TINY_MODEL = ["--layers=1", "--d_model=32", "--heads=2", "--head_dim=32"]


def _script():
    return load_script("experiments/benchmarks/sarm_label_throughput.py")


def _positive(x) -> bool:
    return isinstance(x, float) and math.isfinite(x) and x > 0


def test_dataset_mode_labels_every_frame_and_reuses_the_cache(tmp_path, capsys):
    res = _script().main(["--source=dataset", "--clip=tiny", *TINY_MODEL, f"--episodes={EPISODES}",
                          f"--frames={FRAMES}", "--image_size=32", "--batch=32", f"--workdir={tmp_path}", "--keep", "--encode-repeats=2",
                          "--decode-threads=1,2", "--decode-processes=1", f"--cprofile={tmp_path / 'encode.prof.txt'}",
                          "--clip-probe", "--h2d-probe"])
    n = EPISODES * FRAMES
    assert res["frames"] == n and res["heads"] == 2 and res["skipped"] == []
    for case in ("encode", "cached"):
        assert _positive(res[f"{case}_frames_per_s"]), res
        assert res[f"{case}_frames_per_s_per_head"] == pytest.approx(2 * res[f"{case}_frames_per_s"])
        assert res[f"{case}_frames_per_s"] == pytest.approx(n / res[f"{case}_wall_s"])
        assert 0 < res[f"{case}_label_loop_s"] <= res[f"{case}_wall_s"]
        if f"{case}_steady_frames_per_s" in res:  # two-point rate; absent only if timing noise inverts it
            assert _positive(res[f"{case}_steady_frames_per_s"])
            # The fastest run of each dataset counts (encode: --encode-repeats=2, cached: 3 by default).
            walls, warm_walls = res[f"{case}_all_wall_s"], res[f"warm_{case}_all_wall_s"]
            assert len(walls) == len(warm_walls) == (2 if case == "encode" else 3)
            assert res[f"{case}_wall_s"] == min(walls)
            assert res[f"{case}_steady_frames_per_s"] == pytest.approx((n - FRAMES) / (min(walls) - min(warm_walls)))
            if np.median(walls) > np.median(warm_walls):
                assert res[f"{case}_steady_median_frames_per_s"] == pytest.approx(
                    (n - FRAMES) / (np.median(walls) - np.median(warm_walls)))
    # Labelled while the cache built (batch 32 of 20-frame episodes), none when it exists.
    assert res["encode_frames_during_build"] == 32 and res["cached_frames_during_build"] == 0
    assert _positive(res["decode_1_threads_frames_per_s"]) and _positive(res["decode_2_threads_frames_per_s"])
    assert _positive(res["decode_1_processes_frames_per_s"])
    assert _positive(res["decode_1_processes_after_first_frames_per_s"])
    for b in (512, 1024):
        assert all(_positive(res[f"clip_{b}_{k}_frames_per_s"]) for k in ("device", "host", "pipeline"))
    assert all(_positive(res[f"h2d_512_{k}_frames_per_s"]) for k in (
        "pageable, 1 thread", "pageable, 4 threads at once", "fresh /dev/shm mapping"))
    profile = (tmp_path / "encode.prof.txt").read_text()
    assert "Ordered by: internal time" in profile and "Ordered by: cumulative time" in profile
    assert "build_cache" in profile  # the encode call, not the cached one, was profiled
    out = capsys.readouterr().out
    assert "(a) encode end-to-end:" in out and "(b) cached end-to-end:" in out and "device: cpu" in out

    # Every frame of every episode labelled under both heads, identically by both runs.
    work = Path(res["workdir"])
    labels = {}
    for case in ("encode", "cached"):
        path = Path(res[f"{case}_labels"])
        assert path.parent == work / "data" / "progress" and path.is_file()
        meta = json.loads(path.with_suffix(".json").read_text())
        assert meta["frames"] == n and meta["heads"] == ["sparse", "dense"] and meta["episodes"] == EPISODES
        with np.load(path) as z:
            labels[case] = {k: z[k] for k in z.files}
        np.testing.assert_array_equal(labels[case]["offsets"], np.arange(EPISODES + 1) * FRAMES)
        assert list(labels[case]["episode_ids"]) == [f"ep{i:05d}" for i in range(EPISODES)]
        for head in ("sparse", "dense"):
            y = labels[case][f"progress_{head}"]
            assert y.shape == (n,) and y.dtype == np.float32
            assert np.all(np.isfinite(y)) and y.min() >= 0.0 and y.max() <= 1.0
    for head in ("sparse", "dense"):
        np.testing.assert_array_equal(labels["encode"][f"progress_{head}"], labels["cached"][f"progress_{head}"])

    # The first run encoded each frame exactly once; the second left the cache untouched.
    assert res["encode_encoded_frames"] == n and res["cached_encoded_frames"] == 0
    (index,) = (work / "data.embeddings").glob("*/index.json")
    stats = json.loads(index.read_text())["build_stats"]
    assert stats["encoded_frames"] == n and stats["reused_frames"] == 0
    encode_json = Path(res["encode_labels"]).with_suffix(".json")
    assert index.stat().st_mtime_ns <= encode_json.stat().st_mtime_ns  # not rewritten by the cached run


def test_arrays_mode_and_budget_guard(capsys):
    script = _script()
    res = script.main(["--source=arrays", *TINY_MODEL, "--batch=8", "--iters=2"])
    assert _positive(res["arrays_batch8_frames_per_s_per_head"])
    assert "arrays batch     8:" in capsys.readouterr().out
    res = script.main(["--source=arrays", *TINY_MODEL, "--batch=8", "--budget-s=1e-9"])
    assert res["skipped"] == ["arrays batch 8"] and not any(k.startswith("arrays_") for k in res)
    assert "not run (over --budget-s" in capsys.readouterr().out
