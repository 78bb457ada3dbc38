"""Which derived stores a dataset holds, and how much disk each takes.

    python -m sarm_jax.data.stores DATASET [--cache-dir DIR]

lists the frame stores (`<dataset>/frame_store_*`, or under `data.cache_dir`), the embedding
caches (`<dataset>.embeddings/<key>`) and the progress labels (`<dataset>/progress/*.npz`): for
each its size, the older versions still kept for processes reading them (`store_lock`), and
whether a build is running now.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from sarm_jax.data import store_lock


def _size(path: Path) -> int:
    """Bytes of the file, or of every file under the directory (apparent sizes)."""
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())


def _entry(kind: str, path: Path) -> dict:
    current = store_lock.current_version(path)
    versions = store_lock.versions_dir(path)
    old = [v for v in sorted(versions.iterdir()) if v.resolve() != current] if versions.is_dir() else []
    return {"kind": kind, "path": os.fspath(path), "bytes": _size(current) if current else 0,
            "old_versions": len(old), "old_bytes": sum(_size(v) for v in old),
            "building": store_lock.is_building(path)}


def _named(directory: Path, pattern: str) -> list[Path]:
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.glob(pattern) if not p.name.startswith("."))


def list_stores(dataset: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> list[dict]:
    """One entry per store of the dataset at `dataset`: kind, path, bytes (its current version),
    old_versions and old_bytes (kept for their readers), building (a build holds its lock)."""
    dataset = Path(dataset).expanduser().absolute()
    if not dataset.is_dir():
        raise FileNotFoundError(f"{dataset}: no dataset directory here")
    frame_dirs = [dataset] + ([Path(cache_dir).expanduser().absolute()] if cache_dir else [])
    out = [_entry("frame store", p) for d in frame_dirs for p in _named(d, "frame_store_*")]
    embeddings = dataset.with_name(dataset.name + ".embeddings")
    out += [_entry("embedding cache", p) for p in _named(embeddings, "*") if p.is_dir()]
    out += [_entry("progress labels", p) for p in _named(dataset / "progress", "*.npz")]
    return out


def _human(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def format_stores(entries: list[dict]) -> str:
    if not entries:
        return "no derived stores"
    lines = []
    for e in entries:
        extra = f", {e['old_versions']} old version(s) kept for readers ({_human(e['old_bytes'])})" \
            if e["old_versions"] else ""
        building = ", being built now" if e["building"] else ""
        lines.append(f"{e['kind']:<16} {_human(e['bytes']):>10}  {e['path']}{extra}{building}")
    lines.append(f"{'total':<16} {_human(sum(e['bytes'] + e['old_bytes'] for e in entries)):>10}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sarm_jax.data.stores", description=__doc__.splitlines()[0])
    parser.add_argument("dataset", help="dataset directory")
    parser.add_argument("--cache-dir", default=None, help="the training config's data.cache_dir, if set")
    args = parser.parse_args(argv)
    try:
        entries = list_stores(args.dataset, args.cache_dir)
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 1
    print(format_stores(entries))
    return 0


if __name__ == "__main__":
    sys.exit(main())
