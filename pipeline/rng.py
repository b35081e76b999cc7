"""Deterministic random streams: every draw comes from (workflow seed, tile id, query index, stage).

Streams are numpy SeedSequence spawn keys, so results never depend on worker count or order.
"""

from __future__ import annotations

import hashlib

import numpy as np


def _key_words(key: str | int) -> tuple[int, ...]:
    if isinstance(key, (int, np.integer)):
        return (int(key) & 0xFFFFFFFF, (int(key) >> 32) & 0xFFFFFFFF)
    digest = hashlib.sha256(str(key).encode()).digest()
    return tuple(int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4))


def stream(seed: int, *keys: str | int) -> np.random.Generator:
    """The generator for one (seed, keys...) address, e.g. stream(seed, tile_id, query, "paths")."""
    spawn_key: tuple[int, ...] = ()
    for key in keys:
        spawn_key += _key_words(key)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy=int(seed), spawn_key=spawn_key)))


def seed32(rng: np.random.Generator) -> int:
    """A 32-bit seed drawn from rng, for libraries with their own generator (OMPL)."""
    return int(rng.integers(1, 2**31 - 1))
