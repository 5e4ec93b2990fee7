"""Fuzzing the link's frame parser: ≥ 100,000 frames in all, valid golden frames mixed with
every kind of garbage, in arbitrary fragmentation. No exception escapes, nothing hangs,
memory stays bounded (`decoder.buffered` < header + MAX_FRAME after every feed), and every
valid frame is read, also right after garbage."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from proto import frames as fr
from proto.golden import examples
from proto.schema import Message, ProtoError

WIRE = [fr.encode_frame(v) for k, v in examples().items() if k.startswith("frame.")]
FRAMES_PER_EXAMPLE = 520
EXAMPLES = 200
TOTAL = {"frames": 0, "garbage_bytes": 0}
GARBAGE_KINDS = ("random", "zeros", "truncated", "bitflip", "plausible_header", "markers",
                 "oversized_header", "hypothesis")


def _garbage(rng: np.random.Generator, kind: str, extra: list[bytes]) -> tuple[bytes, bool]:
    """(garbage bytes, whether it may itself decode as a valid frame)."""
    if kind == "random":
        return rng.integers(0, 256, int(rng.integers(1, 700)), dtype=np.uint8).tobytes(), False
    if kind == "zeros":
        return bytes(int(rng.integers(1, 300))), False
    if kind == "truncated":
        w = WIRE[int(rng.integers(len(WIRE)))]
        return w[:int(rng.integers(1, len(w)))], False
    if kind == "bitflip":
        w = bytearray(WIRE[int(rng.integers(len(WIRE)))])
        i = int(rng.integers(len(w)))
        w[i] ^= 1 << int(rng.integers(8))
        return bytes(w), True
    if kind == "plausible_header":   # a header in range and a map marker, then noise
        n = int(rng.integers(1, fr.MAX_FRAME + 1))
        body = rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
        return fr.HEADER.pack(n) + bytes([0x80 | int(rng.integers(16))]) + body, False
    if kind == "markers":            # many short plausible headers in a row
        k = int(rng.integers(1, 40))
        return b"".join(fr.HEADER.pack(int(rng.integers(1, 9))) + b"\x81" for _ in range(k)), \
            False
    if kind == "oversized_header":
        return fr.HEADER.pack(int(rng.integers(fr.MAX_FRAME + 1, 2**32))) + b"\x85", False
    return (extra[int(rng.integers(len(extra)))] if extra else b"\xc1"), True


def _chunks(data: bytes, rng: np.random.Generator, frag: int):
    i = 0
    while i < len(data):
        n = frag if frag > 0 else int(rng.choice([1, 2, 3, 5, 17, 100, 1500, 8192, 65536]))
        yield data[i:i + n]
        i += n


@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(seed=st.integers(0, 2**32 - 1), garbage_ratio=st.floats(0.0, 0.6),
       kinds=st.sets(st.sampled_from(GARBAGE_KINDS), min_size=1),
       frag=st.one_of(st.just(0), st.integers(1, 9000)),
       extra=st.lists(st.binary(min_size=1, max_size=80), max_size=6))
def test_fuzz_frames_and_garbage(seed, garbage_ratio, kinds, frag, extra):
    rng = np.random.default_rng(seed)
    kinds = sorted(kinds)
    parts: list[bytes] = []
    valid = 0
    may_decode = 0     # garbage that may itself be a valid frame (a harmless bit flip)
    garbage_runs = 0
    for _ in range(FRAMES_PER_EXAMPLE):
        if rng.random() < garbage_ratio:
            g, maybe = _garbage(rng, kinds[int(rng.integers(len(kinds)))], extra)
            parts.append(g)
            garbage_runs += 1
            may_decode += maybe
            TOTAL["garbage_bytes"] += len(g)
        parts.append(WIRE[int(rng.integers(len(WIRE)))])
        valid += 1
    # enough valid frames at the end that any plausible header left waiting is resolved
    tail = 0
    while tail <= fr.MAX_FRAME + 4:
        w = WIRE[valid % len(WIRE)]
        parts.append(w)
        tail += len(w)
        valid += 1
    data = b"".join(parts)

    d = fr.FrameDecoder()
    got = 0
    t0 = time.perf_counter()
    for chunk in _chunks(data, rng, frag):
        out = d.feed(chunk)          # never raises
        for x in out:
            assert isinstance(x, (Message, ProtoError))
            got += not isinstance(x, ProtoError)
        assert d.buffered < 4 + fr.MAX_FRAME, "the parser holds more than one frame"
    assert time.perf_counter() - t0 < 10.0, "the parser is too slow (a hang?)"
    TOTAL["frames"] += valid
    # every valid frame is read, also those right after garbage
    assert valid <= got <= valid + may_decode, (valid, got, may_decode)
    assert got == d.frames
    assert d.errors <= garbage_runs
    assert d.buffered == 0


def test_fuzz_fed_enough_frames():
    """Runs after the property test (file order): it fed at least 100,000 frames."""
    if TOTAL["frames"] == 0:   # run alone (-k): nothing to check
        return
    assert TOTAL["frames"] >= 100_000, TOTAL


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=5000), st.integers(1, 700))
def test_fuzz_arbitrary_bytes_then_a_frame(data, frag):
    """Arbitrary bytes, then clean frames: no exception, bounded memory, and once enough
    clean bytes followed, the clean frames are read."""
    d = fr.FrameDecoder()
    for i in range(0, len(data), frag):
        d.feed(data[i:i + frag])
        assert d.buffered < 4 + fr.MAX_FRAME
    w = WIRE[0]
    flush = w * ((fr.MAX_FRAME + 4) // len(w) + 2)
    out = d.feed(flush)
    frames = [x for x in out if not isinstance(x, ProtoError)]
    # the whole flush is read, bar frames that a plausible header in `data` absorbed
    assert len(frames) >= (len(flush) - (4 + fr.MAX_FRAME)) // len(w)
    assert d.buffered < len(w)
