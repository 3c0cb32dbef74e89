"""Keyed randomness: random numbers that are a pure function of a key, not of a generator's history.

Every random choice SCRIMP makes at run time (an agent's action draw, a conflict's winner, the episodic
buffer's threshold and overwrite slot) is drawn from a key such as ``(seed, stream, agent id, step)``.
Two processes that agree on the key draw the same number, whatever else either of them drew before;
that is what lets one Zenoh agent per robot reproduce exactly what the in-process ``Planner`` decides.

The hash is SplitMix64 (Steele, Lea and Flood 2014), chained over the key's words, vectorized in numpy
``uint64`` arithmetic (which wraps modulo 2**64 by definition). Where the optional extension ``_keyed``
is built, keys whose array words are 8-byte integer arrays of one shape (the agent ids of a team: every
key a step draws) are chained by it in one call, with the same 64 bits.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum

import numpy as np

try:
    from . import _keyed
except ImportError:  # built without a C compiler: the numpy form
    _keyed = None

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_GOLDEN_INT, _MIX1_INT, _MIX2_INT, _MASK = int(_GOLDEN), int(_MIX1), int(_MIX2), (1 << 64) - 1


class Stream(IntEnum):
    """Independent streams of keyed draws; the value is part of the key."""

    ACTION = 1
    ALTERNATIVE = 2
    CONFLICT = 3
    EPISODIC_BUFFER = 4
    INSTANCE = 5
    TASKS = 6  # lifelong task streams (world.tasks)
    REVISIT = 7  # the shield's orders of deciding when its joint move would return the team to a configuration (pibt.Revisits)
    PIBT = 101  # PIBT's candidate and priority draws (the number the expert used before it moved here)


_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)


def _splitmix(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser on a uint64 array (a new array; the input is not changed)."""
    z = x + _GOLDEN
    z ^= z >> _S30
    z *= _MIX1
    z ^= z >> _S27
    z *= _MIX2
    z ^= z >> _S31
    return z


def _as_words(value: int | np.ndarray) -> np.ndarray:
    """A key word as uint64 (negative integers wrap, as two's complement)."""
    if isinstance(value, (int, np.integer)):
        return np.array([int(value) & 0xFFFFFFFFFFFFFFFF], dtype=np.uint64)
    array = np.asarray(value)
    if array.dtype.kind not in "iub":
        raise TypeError(f"key words must be integers, got dtype {array.dtype}")
    if array.dtype.kind != "u":
        array = array.astype(np.int64)
    return np.atleast_1d(array.astype(np.uint64))


def keyed_hash(*key: int | np.ndarray) -> np.ndarray:
    """64-bit hash of a key of integer words; array words broadcast against each other.

    The chain runs in Python integers over the leading scalar words (``(seed, stream)`` of most keys)
    and in numpy (or ``_keyed``) from the first array word on: the same values as chaining every word as
    an array, with a fraction of the numpy calls (a step draws a few dozen keys)."""
    return _chain(key, 0)


def keyed_uniform(*key: int | np.ndarray) -> np.ndarray:
    """Uniform float64 in [0, 1) for each broadcast key (53 random bits)."""
    return _chain(key, -1)


def keyed_uniforms(count: int, *key: int | np.ndarray) -> np.ndarray:
    """``count`` independent uniforms per broadcast key: shape ``key_shape + (count,)``.

    The i-th value is hashed from ``key + (i,)``'s chain state, so ``keyed_uniforms(1, *k)[..., 0]``
    equals ``keyed_uniform(*k, 0)``.
    """
    if count < 1:  # no draws: the keys' shape with an empty last axis
        return np.empty(_chain(key, 0).shape + (0,), dtype=np.float64)
    return _chain(key, count)


def _chain(key: tuple, count: int) -> np.ndarray:
    """The key's hashes (``count`` 0), uniforms (-1) or ``count`` uniforms per key (``count`` > 0)."""
    state, first = 0, 0
    while first < len(key) and isinstance(key[first], (int, np.integer)):
        state = _splitmix_int(state ^ (int(key[first]) & _MASK))
        first += 1
    if first == len(key):
        chained = np.array([state], dtype=np.uint64)
    else:
        compiled = _compiled_words(key[first:]) if _keyed is not None else None
        if compiled is not None:
            words, shape = compiled
            out = np.empty(shape + ((count,) if count > 0 else ()), dtype=np.uint64 if count == 0 else np.float64)
            _keyed.chain(state, words, out, count)
            return out
        words = [_as_words(word) for word in key[first:]]
        shape = np.broadcast_shapes((1,), *(w.shape for w in words))
        chained = _splitmix(words[0] ^ np.uint64(state))
        for word in words[1:]:
            chained = _splitmix(chained ^ word)
        if chained.shape != shape:
            chained = np.broadcast_to(chained, shape).copy()
    if count == 0:
        return chained
    if count > 0:
        chained = _splitmix(chained[..., None] ^ np.arange(count, dtype=np.uint64))
    return (chained >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def _compiled_words(words: tuple) -> tuple[tuple, tuple[int, ...]] | None:
    """The words for ``_keyed.chain`` and the key's shape, when every array word is a C-contiguous
    array of 8-byte integers and all of them have one shape (nothing to broadcast); else None."""
    if len(words) > _keyed.MAX_WORDS:  # the extension's own limit
        return None
    shape, out = None, []
    for word in words:
        if isinstance(word, np.ndarray):
            if word.dtype.kind not in "iu" or word.dtype.itemsize != 8 or not word.flags.c_contiguous:
                return None
            if shape is None:
                shape = word.shape
            elif word.shape != shape:
                return None
            out.append(word)
        elif isinstance(word, (int, np.integer)):
            out.append(int(word) & _MASK)
        else:
            return None
    return tuple(out), (shape if shape != () else (1,))


def keyed_integers(high: int | np.ndarray, *key: int | np.ndarray) -> np.ndarray:
    """Uniform integers in ``[0, high)`` for each broadcast key."""
    high = np.asarray(high)
    if np.any(high < 1):
        raise ValueError(f"high must be >= 1, got {high}")
    return np.minimum((keyed_uniform(*key) * high).astype(np.int64), high - 1)


def _splitmix_int(x: int) -> int:
    """``_splitmix`` on one word as a Python int (the same value; no numpy scalar per operation)."""
    z = (x + _GOLDEN_INT) & _MASK
    z = ((z ^ (z >> 30)) * _MIX1_INT) & _MASK
    z = ((z ^ (z >> 27)) * _MIX2_INT) & _MASK
    return z ^ (z >> 31)


def sequence_key(values: Sequence[int] | np.ndarray) -> int:
    """One key word for a whole sequence of integers (for example a conflict's agents and cells):
    ``keyed_hash(len)`` chained through every value (as a uint64 word) with ``_splitmix``."""
    words = np.asarray(values, dtype=np.int64).ravel().astype(np.uint64).tolist()
    state = _splitmix_int(len(words))  # keyed_hash(len): splitmix of (0 ^ len)
    for word in words:
        state = _splitmix_int(state ^ word)
    return state


def sample_categorical(probabilities: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """Inverse-CDF draw per row of ``probabilities`` ``(N, A)`` with the given ``(N,)`` uniforms."""
    cumulative = np.cumsum(probabilities, axis=-1)
    total = cumulative[..., -1:]
    choice = (cumulative <= uniforms[..., None] * total).sum(axis=-1)
    return np.minimum(choice, probabilities.shape[-1] - 1)
