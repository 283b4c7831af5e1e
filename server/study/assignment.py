"""Condition assignment by balanced permuted blocks: each block holds every condition the same
number of times in a shuffled order, so that any prefix of the participants is nearly balanced.
The sequence is a pure function of (conditions, seed, block size): it can be reproduced from
what the study records."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def permuted_blocks(conditions: Sequence[str], n: int, seed: int, blocks_of: int = 2) -> list[str]:
    """The first n assignments of the study's sequence."""
    if not conditions:
        raise ValueError("no conditions to assign")
    rng = np.random.default_rng(seed)
    block = [c for c in conditions for _ in range(blocks_of)]
    out: list[str] = []
    while len(out) < n:
        out.extend(block[i] for i in rng.permutation(len(block)))
    return out[:n]


def condition_for(conditions: Sequence[str], index: int, seed: int, blocks_of: int = 2) -> str:
    """The condition of the index-th participant of a study (0-based)."""
    return permuted_blocks(conditions, index + 1, seed, blocks_of)[index]
