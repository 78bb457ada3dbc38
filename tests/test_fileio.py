"""Atomic writes: the file appears whole or not at all; CSV columns and empty cells."""

from __future__ import annotations

import csv

import pytest

from sarm_jax import fileio


def test_csv_columns_default_to_every_key_in_first_seen_order(tmp_path):
    path = fileio.atomic_write_csv(tmp_path / "sub" / "t.csv", [{"b": 1, "a": 2.5}, {"a": 3, "c": "x"}])
    assert path.read_text() == "b,a,c\n1,2.5,\n,3,x\n"
    with open(path, newline="") as f:
        assert list(csv.DictReader(f)) == [{"b": "1", "a": "2.5", "c": ""}, {"b": "", "a": "3", "c": "x"}]


def test_csv_with_explicit_fields_keeps_their_order_and_refuses_unknown_keys(tmp_path):
    path = fileio.atomic_write_csv(tmp_path / "t.csv", iter([{"a": 1, "b": 2}]), ["b", "a"])
    assert path.read_text() == "b,a\n2,1\n"
    with pytest.raises(ValueError, match="'c'"):
        fileio.atomic_write_csv(path, [{"a": 1, "c": 2}], ["a"])
    assert path.read_text() == "b,a\n2,1\n"  # the failed write left the old file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]  # and no temporary file


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = fileio.atomic_write_text(tmp_path / "t.txt", "old")

    def broken_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(fileio.os, "fsync", broken_fsync)
    with pytest.raises(OSError, match="disk full"):
        fileio.atomic_write_text(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["t.txt"]


def test_json_writes_null_for_nan_and_infinity(tmp_path):
    import json

    import numpy as np

    path = fileio.atomic_write_json(tmp_path / "m.json", {
        "loss": float("nan"), "rho": np.float32("inf"), "ok": 0.5, "curve": np.array([1.0, np.nan]),
        "pair": (np.float64("-inf"), 2), "n": np.int64(3)})
    assert json.loads(path.read_text()) == {"curve": [1.0, None], "loss": None, "n": 3, "ok": 0.5,
                                            "pair": [None, 2], "rho": None}
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()
