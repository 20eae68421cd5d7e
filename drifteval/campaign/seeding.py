"""The first ``random()`` of ``numpy.random.default_rng(key)`` for a block of keys at once,
without a Generator: numpy's ``SeedSequence`` and ``PCG64`` written out, in their order
(numpy's ``bit_generator.pyx`` and ``pcg64.h``).

Why it exists: the campaign's random draws come from one ``default_rng([seed, i, ...])`` per
set and quantity (:mod:`drifteval.campaign.expand`), so that set i draws the same whatever the
number of sets, the run order or the worker; a campaign of many sets needs one Generator per
set and random quantity, and building a Generator costs far more than its one draw.
:func:`first_randoms` computes the first draw of each of a block of consecutive keys directly:
SeedSequence's hash vectorised over the block with numpy, PCG64's seeding and first step in
Python integers. A uniform draw ``Generator.uniform(low, high)`` is then
``low + (high - low) * random()``.

The bits are numpy's (tests/test_expand_draws.py compares them for many keys); where they might
not be (another numpy), :func:`first_randoms_hold` checks a few keys once per process and the
expansion falls back to numpy's Generators. Normal draws always use numpy's Generator.
"""

from __future__ import annotations

import functools

import numpy as np

_SS_INIT_A, _SS_MULT_A = 0x43B0D7E5, 0x931E8875  # SeedSequence's hash constants
_SS_INIT_B, _SS_MULT_B = 0x8B51F9DD, 0x58F38DED
_SS_MIX_L, _SS_MIX_R = 0xCA01F9DD, 0x4973F715
_PCG64_MULT = (2549297995355413924 << 64) + 4865540595714422341  # PCG_DEFAULT_MULTIPLIER_128
_M32, _M64, _M128 = (1 << 32) - 1, (1 << 64) - 1, (1 << 128) - 1


def _uint32_words(n: int) -> list[int]:
    """An entropy integer as SeedSequence reads it: 32-bit words, least significant first."""
    words = [n & _M32]
    while n > _M32:
        n >>= 32
        words.append(n & _M32)
    return words


def first_randoms(prefix: tuple[int, ...], sets: range, suffix: tuple[int, ...]) -> list[float]:
    """``default_rng([*prefix, i, *suffix]).random()`` for each ``i`` of ``sets`` (each
    ``0 <= i < 2**32``, every key word a non-negative integer), without a Generator."""
    n = len(sets)
    if n == 0:
        return []
    if sets.start < 0 or sets[-1] > _M32 or sets.step != 1:
        raise ValueError(f"set indices must be consecutive in [0, 2**32), got {sets}")
    u32 = np.uint32
    cols = [np.full(n, w, u32) for x in prefix for w in _uint32_words(x)]
    cols.append(np.arange(sets.start, sets.stop, dtype=u32))
    cols += [np.full(n, w, u32) for x in suffix for w in _uint32_words(x)]
    hash_const = _SS_INIT_A

    def hashmix(value):
        nonlocal hash_const
        value = value ^ u32(hash_const)
        hash_const = (hash_const * _SS_MULT_A) & _M32
        value = value * u32(hash_const)
        return value ^ (value >> u32(16))

    def mix(x, y):
        result = x * u32(_SS_MIX_L) - y * u32(_SS_MIX_R)
        return result ^ (result >> u32(16))

    # SeedSequence.mix_entropy, pool size 4
    pool = [hashmix(cols[k] if k < len(cols) else np.zeros(n, u32)) for k in range(4)]
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    for src in range(4, len(cols)):
        for dst in range(4):
            pool[dst] = mix(pool[dst], hashmix(cols[src]))
    # SeedSequence.generate_state(4, np.uint64): 8 words, paired little-endian
    hash_const, words = _SS_INIT_B, []
    for k in range(8):
        value = pool[k % 4] ^ u32(hash_const)
        hash_const = (hash_const * _SS_MULT_B) & _M32
        value = value * u32(hash_const)
        words.append((value ^ (value >> u32(16))).astype(np.uint64))
    state = [(words[2 * k] | (words[2 * k + 1] << np.uint64(32))).tolist() for k in range(4)]
    out = []
    for s0, s1, s2, s3 in zip(*state):
        # pcg64_set_seed (srandom: state 0, step, add the seed, step), then one step and the
        # XSL-RR output; next_double keeps its top 53 bits
        inc = ((((s2 << 64) | s3) << 1) | 1) & _M128
        s = (inc + ((s0 << 64) | s1)) & _M128
        s = (s * _PCG64_MULT + inc) & _M128
        s = (s * _PCG64_MULT + inc) & _M128
        x, rot = (s >> 64) ^ (s & _M64), s >> 122
        x = ((x >> rot) | (x << (64 - rot))) & _M64
        out.append((x >> 11) * (1.0 / 9007199254740992.0))
    return out


@functools.lru_cache(maxsize=1)
def first_randoms_hold() -> bool:
    """Whether :func:`first_randoms` and ``low + (high - low) * u`` give numpy's bits here
    (a few keys, once per process)."""
    keys = ((2025,), (0,), (2**63 - 1,), (2**32,))
    for prefix in keys:
        got = first_randoms(prefix, range(3, 7), (1, 300))
        for i, u in zip(range(3, 7), got):
            rng = np.random.default_rng([*prefix, i, 1, 300])
            if float(rng.uniform(0.1, 14.7)) != 0.1 + (14.7 - 0.1) * u:
                return False
    return True
