"""Keyed randomness: the compiled chain (``_keyed``) gives the numpy form's bits, whatever the key."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import scrimp_runtime.world.keyed_random as keyed

from .forms import reference_form

needs_compiled = pytest.mark.skipif(keyed._keyed is None, reason="the compiled keyed hashing was not built here")

_words = st.integers(-(2**70), 2**70)


def _numpy_form(function, *args):
    return reference_form(keyed, "_keyed", function, *args)


@st.composite
def keys(draw):
    """(leading scalar words, then an int64 or uint64 array, then arrays of its shape or scalars)."""
    n = draw(st.integers(0, 20))
    shape = draw(st.sampled_from([(n,), (1, n), ()])) if n == 1 else (n,)
    lead = draw(st.lists(_words, max_size=3))
    rest = []
    for _ in range(draw(st.integers(1, 4))):
        if rest and draw(st.booleans()):
            rest.append(draw(st.one_of(_words, _words.map(lambda v: np.int64(v % 2**63)))))
        else:
            dtype = draw(st.sampled_from([np.int64, np.uint64]))
            values = draw(st.lists(st.integers(0, 2**64 - 1), min_size=n, max_size=n))
            rest.append(np.array(values, dtype=np.uint64).astype(dtype).reshape(shape))
    return (*lead, *rest)


@needs_compiled
@settings(max_examples=200, deadline=None)
@given(keys(), st.integers(1, 6))
def test_the_compiled_chain_equals_the_numpy_form(key, count):
    for function, args in ((keyed.keyed_hash, key), (keyed.keyed_uniform, key), (keyed.keyed_uniforms, (count, *key))):
        compiled, reference = function(*args), _numpy_form(function, *args)
        assert compiled.dtype == reference.dtype and compiled.shape == reference.shape
        assert np.array_equal(compiled, reference)


def test_keys_that_broadcast_or_hold_other_integer_types_take_the_numpy_form_with_the_same_meaning():
    ids = np.arange(6, dtype=np.int64)
    grid = keyed.keyed_hash(7, ids[:, None], ids[None, :])  # (6, 6): broadcast
    assert grid.shape == (6, 6)
    assert all(np.array_equal(grid[i], keyed.keyed_hash(7, np.full(6, i, dtype=np.int64), ids)) for i in range(6))
    assert np.array_equal(keyed.keyed_hash(7, ids.astype(np.int32)), keyed.keyed_hash(7, ids))  # the same words as int64
    assert np.array_equal(keyed.keyed_hash(7, ids[::2]), keyed.keyed_hash(7, ids[::2].copy()))  # not contiguous
    assert keyed.keyed_uniforms(0, 7, ids).shape == (6, 0)
    long_key = (7, *([ids] * 20))  # more array words than the extension takes
    assert np.array_equal(keyed.keyed_hash(*long_key), _numpy_form(keyed.keyed_hash, *long_key))


def test_uniforms_are_the_hash_bits_and_the_ith_draw_is_the_key_extended_by_i():
    ids = np.arange(5, dtype=np.int64)
    hashes = keyed.keyed_hash(3, 1, ids, 9)
    assert np.array_equal(keyed.keyed_uniform(3, 1, ids, 9), (hashes >> np.uint64(11)).astype(np.float64) / 2.0**53)
    assert np.array_equal(keyed.keyed_uniforms(4, 3, 1, ids, 9)[:, 2], keyed.keyed_uniform(3, 1, ids, 9, 2))


@needs_compiled
def test_the_extension_refuses_what_it_cannot_chain():
    out = np.empty(3, dtype=np.uint64)
    with pytest.raises(TypeError, match="int64 or uint64"):
        keyed._keyed.chain(0, (np.zeros(3, dtype=np.float64),), out, 0)
    with pytest.raises(TypeError, match="first word"):
        keyed._keyed.chain(0, (5, np.zeros(3, dtype=np.int64)), out, 0)
    with pytest.raises(ValueError, match="same number"):
        keyed._keyed.chain(0, (np.zeros(3, dtype=np.int64), np.zeros(2, dtype=np.int64)), out, 0)
    with pytest.raises(ValueError, match="out must hold"):
        keyed._keyed.chain(0, (np.zeros(3, dtype=np.int64),), out, 2)
    with pytest.raises(ValueError, match="1 to 16"):
        keyed._keyed.chain(0, (), out, 0)
