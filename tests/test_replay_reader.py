"""Why: replay reads .tlog files with its own record framing (for speed) and
hands each packet to pymavlink's decode; it must give exactly the messages
pymavlink's own byte-stream reader gives, on clean and on damaged logs, and
account for the same skipped bytes. The two readers are compared here on the
same files."""

from __future__ import annotations

import random

import pytest

from loggen import generate, mapping_flight
from service.replay import read_log

#: a short flight with every message type replay reads (IMU, ATTITUDE, GPS, scans)
FLIGHT_S = 25.0


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return generate(mapping_flight(seed=3, duration=FLIGHT_S), tmp_path_factory.mktemp("rd") / "f.tlog")


def _read(path, reader):
    out = []
    rep = read_log(path, lambda m: out.append((m.get_type(), bytes(m.get_msgbuf()))), reader=reader)
    return out, rep


def test_clean_log_same_messages_as_pymavlink(log):
    fast, rf = _read(log.path, "fast")
    ref, rr = _read(log.path, "pymavlink")
    assert len(fast) > 1000
    assert fast == ref
    assert rf.types == rr.types
    assert rf.bytes_skipped == rr.bytes_skipped == 0
    assert not rf.damaged


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_damaged_log_same_good_messages_as_pymavlink(log, tmp_path, seed):
    data = bytearray(log.path.read_bytes())
    rnd = random.Random(seed)
    for _ in range(5):
        k = rnd.randrange(0, len(data))
        junk = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 300)))
        data[k:k] = junk
    data = data[:-rnd.randrange(1, 40)]
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data))
    fast, rf = _read(bad, "fast")
    ref, rr = _read(bad, "pymavlink")
    assert fast == ref
    assert rf.bytes_skipped == rr.bytes_skipped
    assert rf.damaged and rr.damaged


def test_unknown_reader_is_refused(log):
    with pytest.raises(ValueError, match="reader"):
        read_log(log.path, lambda m: None, reader="nope")


def test_decoded_fields_and_headers_match_pymavlink(log):
    def read(reader):
        out = []

        def sink(m):
            h = m.get_header()
            out.append((m.get_type(), m.to_dict(), m.get_crc(), bytes(m.get_payload()),
                        (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem,
                         h.srcComponent), m.get_srcSystem(), m.get_srcComponent()))

        read_log(log.path, sink, reader=reader)
        return out

    fast, ref = read("fast"), read("pymavlink")
    assert len(fast) == len(ref) and len({r[0] for r in ref}) >= 6
    for a, b in zip(fast, ref):
        assert a == b
