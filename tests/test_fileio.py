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
