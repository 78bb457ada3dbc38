"""Argument types shared by the benchmark scripts."""

import argparse


def int_list(text: str) -> tuple[int, ...]:
    """`--worlds=1024,8192` -> (1024, 8192)."""
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of integers, got {text!r}") from None
