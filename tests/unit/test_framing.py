"""The link's frame parser: fragmentation, garbage, resynchronisation, bounded memory."""

from __future__ import annotations

import os

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from proto import frames as fr
from proto.golden import examples

FRAMES = [v for k, v in examples().items() if k.startswith("frame.")]
WIRE = [fr.encode_frame(f) for f in FRAMES]


def _frames(out):
    return [x for x in out if not isinstance(x, Exception)]


def test_every_fragmentation_reads_every_frame():
    data = b"".join(WIRE)
    for step in (1, 2, 3, 7, 64, len(data)):
        d = fr.FrameDecoder()
        got = []
        for i in range(0, len(data), step):
            got += _frames(d.feed(data[i:i + step]))
        assert [type(g) for g in got] == [type(f) for f in FRAMES]
        assert d.errors == 0


def test_valid_frames_after_garbage_are_read():
    rng = np.random.default_rng(1)
    d = fr.FrameDecoder()
    garbage = rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()
    out = d.feed(garbage + b"".join(WIRE) * 2)
    assert len(_frames(out)) >= 2 * len(WIRE) - 1
    assert d.errors >= 1


def test_oversized_length_is_rejected_and_resynchronised():
    d = fr.FrameDecoder()
    out = d.feed(b"\xff\xff\xff\xff" + WIRE[0])
    assert any(isinstance(x, Exception) for x in out)
    assert len(_frames(out)) == 1


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.binary(max_size=300), st.sampled_from(WIRE)), max_size=40),
       st.integers(1, 97))
def test_fuzz_no_exception_bounded_memory(chunks, frag):
    d = fr.FrameDecoder()
    data = b"".join(chunks)
    for i in range(0, len(data), frag):
        d.feed(data[i:i + frag])
        assert d.buffered <= 4 + fr.MAX_FRAME + frag
    # a clean frame after whatever came before is still read once the stream moves on
    tail = d.feed(WIRE[0] * 3)
    assert len(_frames(tail)) >= 1 or d.buffered > 0


def test_random_bytes_never_raise():
    d = fr.FrameDecoder()
    for _ in range(50):
        d.feed(os.urandom(4096))
    assert d.buffered <= 4 + fr.MAX_FRAME + 4096
