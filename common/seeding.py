"""Every random stream of a run, derived from its root seed by numpy SeedSequence spawn keys.

No code in the project draws from a global generator. A stream is named by a spawn key whose first
element says what it is for, so streams never overlap, and whose other elements say where it is
used (generation, deme, individual). The same (root seed, key) always gives the same numbers, on
any machine and in any order of use; this is what makes a run's history independent of how many
workers there are, in what order results arrive, and whether the master was restarted.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Final

import numpy as np

from demewalk.common.messages import N_TRIALS

# First spawn-key element of each stream. Never renumber: stored runs depend on them.
_FOUNDERS: Final = 1
_LIFECYCLE: Final = 2
_TRIALS_BY_DEME: Final = 3
_TRIALS_BY_INDIVIDUAL: Final = 4
_HELD_OUT: Final = 5
_CONDITION_POOL: Final = 6
_POOL_DRAWS: Final = 7

_UINT63_SHIFT: Final = np.uint64(1)


def _check(name: str, value: int) -> int:
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return int(value)


def founders_rng(root_seed: int) -> np.random.Generator:
    """Generator for the founding population (generation 0)."""
    seq = np.random.SeedSequence(_check("root_seed", root_seed), spawn_key=(_FOUNDERS,))
    return np.random.default_rng(seq)


def lifecycle_rng(root_seed: int, generation: int) -> np.random.Generator:
    """Generator for the life cycle that turns generation g into generation g+1."""
    key = (_LIFECYCLE, _check("generation", generation))
    return np.random.default_rng(np.random.SeedSequence(_check("root_seed", root_seed), spawn_key=key))


def _uint63(seq: np.random.SeedSequence, n: int) -> tuple[int, ...]:
    # generate_state is the documented, stable way to read raw bits out of a SeedSequence; a
    # right shift keeps 63 bits, so each seed fits a signed 64-bit integer (SQLite, msgpack).
    words = seq.generate_state(n, dtype=np.uint64) >> _UINT63_SHIFT
    return tuple(int(w) for w in words)


def trial_seeds(
    root_seed: int,
    generation: int,
    deme: int,
    individual_id: int,
    *,
    common_random_numbers: bool,
    n: int = N_TRIALS,
    condition_pool_size: int = 0,
) -> tuple[int, ...]:
    """The n trial seeds (uint63) of one job.

    With common random numbers they depend on (root, generation, deme) only, so every individual
    of a deme in a generation is tried under the same conditions. With a condition pool they are n
    distinct members of the run's pool (condition_pool), chosen by (root, generation, individual
    id). Otherwise they are fresh seeds of (root, generation, individual id).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    root = _check("root_seed", root_seed)
    g = _check("generation", generation)
    if condition_pool_size > 0:
        if common_random_numbers:
            raise ValueError("common random numbers and a condition pool exclude each other")
        if condition_pool_size < n:
            raise ValueError(f"a pool of {condition_pool_size} conditions cannot give {n} distinct trials")
        pool = condition_pool(root, condition_pool_size)
        key = (_POOL_DRAWS, g, _check("individual_id", individual_id))
        picks = np.random.default_rng(np.random.SeedSequence(root, spawn_key=key)).choice(
            condition_pool_size, size=n, replace=False
        )
        return tuple(pool[int(i)] for i in picks)
    if common_random_numbers:
        key = (_TRIALS_BY_DEME, g, _check("deme", deme))
    else:
        key = (_TRIALS_BY_INDIVIDUAL, g, _check("individual_id", individual_id))
    return _uint63(np.random.SeedSequence(root, spawn_key=key), n)


@lru_cache(maxsize=8)
def condition_pool(root_seed: int, size: int) -> tuple[int, ...]:
    """The run's fixed pool of trial seeds (uint63): the conditions its jobs draw from.

    A prefix of a larger pool is the smaller pool, so a pool can grow without changing its members.
    """
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    seq = np.random.SeedSequence(_check("root_seed", root_seed), spawn_key=(_CONDITION_POOL,))
    return _uint63(seq, size)


def held_out_seeds(seed: int, n: int = N_TRIALS) -> tuple[int, ...]:
    """n trial seeds (uint63) that no run draws: for trying stored individuals again afterwards.

    They depend on `seed` alone, not on any run's root seed, so the same conditions can judge
    the individuals of different runs.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    return _uint63(np.random.SeedSequence(_check("seed", seed), spawn_key=(_HELD_OUT,)), n)
