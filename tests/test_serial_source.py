"""Serial CSV source: parsing, counted skipping of bad lines, chunking, and a real pseudo-terminal."""

from __future__ import annotations

import io
import os
import termios
import threading
import time

import numpy as np
import pytest

from clients.node.serial_source import (
    LINE_REASONS,
    CsvBatcher,
    SerialSource,
    open_serial,
    read_chunks,
)
from pipeline_helpers import wait_until
from server.protocol.wire import decode_batch, encode_batch


def line(t, mag=True, g=(0.01, -0.02, 0.03), a=(0.0, 0.1, 9.81), m=(20.0, 1.0, -40.0)):
    tail = ",".join(map(str, m)) if mag else ",,"
    return f"{t},{','.join(map(str, g))},{','.join(map(str, a))},{tail}"


def all_samples(chunks):
    return np.concatenate([c.t_us for c in chunks]) if chunks else np.array([], dtype=np.int64)


def test_a_line_becomes_a_sample_with_its_values():
    (chunk,) = list(read_chunks([line(1000, g=(1, 2, 3), a=(4, 5, 6), m=(7, 8, 9))]))
    assert chunk.t_us.tolist() == [1000]
    assert chunk.gyr.tolist() == [[1, 2, 3]] and chunk.acc.tolist() == [[4, 5, 6]] and chunk.mag.tolist() == [[7, 8, 9]]


def test_empty_mag_fields_become_nan_rows_and_no_mag_at_all_gives_none():
    (mixed,) = list(read_chunks([line(1), line(2, mag=False), line(3)]))
    assert np.isnan(mixed.mag[1]).all() and np.isfinite(mixed.mag[[0, 2]]).all()
    (six_d,) = list(read_chunks([line(1, mag=False), "2,0,0,0,0,0,9.8"]))
    assert six_d.mag is None and six_d.t_us.tolist() == [1, 2]


def test_chunks_encode_to_valid_wire_batches():
    chunks = list(read_chunks([line(10 * i, mag=i % 2 == 0) for i in range(1, 26)], CsvBatcher(batch_size=10)))
    for seq, chunk in enumerate(chunks):
        batch = decode_batch(encode_batch(1, 10 * seq, chunk.t_us, chunk.gyr, chunk.acc, chunk.mag))
        assert batch.dropped == 0 and len(batch) == len(chunk)
    assert [len(c) for c in chunks] == [10, 10, 5]


@pytest.mark.parametrize(
    "bad,reason",
    [
        ("1,2,3", "field_count"),
        ("1,0,0,0,0,0,9.8,1,2,3,4", "field_count"),
        ("1.5,0,0,0,0,0,9.8,,,", "bad_time"),
        ("abc,0,0,0,0,0,9.8,,,", "bad_time"),
        ("99999999999999999999,0,0,0,0,0,9.8,,,", "bad_time"),
        ("20,zero,0,0,0,0,9.8,,,", "bad_number"),
        ("20,,0,0,0,0,9.8,,,", "bad_number"),
        ("20,1_0,0,0,0,0,9.8,,,", "bad_number"),
        ("20,nan,0,0,0,0,9.8,,,", "non_finite"),
        ("20,0,0,0,0,0,inf,,,", "non_finite"),
        ("20,0,0,0,0,0,9.8,1,2,nan", "non_finite"),
        ("20,0,0,0,0,0,9.8,1,,3", "partial_mag"),
        ("5,0,0,0,0,0,9.8,,,", "time_backwards"),
        ("10,0,0,0,0,0,9.8,,,", "time_backwards"),
        ("20," + "1" * 600 + ",0,0,0,0,9.8,,,", "too_long"),
        (b"20,\xff\xfe,0,0,0,0,9.8,,,", "encoding"),
    ],
)
def test_a_malformed_line_is_counted_by_reason_and_the_good_lines_all_come_through(bad, reason):
    batcher = CsvBatcher(batch_size=4)
    chunks = list(read_chunks([line(10), bad, line(30), line(40)], batcher))
    assert reason in LINE_REASONS
    assert dict(batcher.malformed) == {reason: 1}
    assert all_samples(chunks).tolist() == [10, 30, 40] and batcher.samples == 3


def test_blank_lines_comments_and_the_header_are_ignored_but_counted():
    batcher = CsvBatcher()
    chunks = list(read_chunks(["t_us,gx,gy,gz,ax,ay,az,mx,my,mz", "", "# boot", line(1), "\r\n"], batcher))
    assert all_samples(chunks).tolist() == [1] and not batcher.malformed
    assert dict(batcher.ignored) == {"header": 1, "blank": 2, "comment": 1}


def test_a_device_clock_restart_starts_a_new_epoch_instead_of_dropping_everything():
    batcher = CsvBatcher(batch_size=100)
    chunks = list(read_chunks([line(50_000_000), line(50_010_000), line(100), line(10_100)], batcher))
    assert [(c.epoch, c.t_us.tolist()) for c in chunks] == [(0, [50_000_000, 50_010_000]), (1, [100, 10_100])]
    assert not batcher.malformed and batcher.stats()["clock_restarts"] == 1


def test_a_chunk_never_spans_more_than_max_span_of_device_time():
    batcher = CsvBatcher(batch_size=100, max_span_us=30_000)
    chunks = list(read_chunks([line(10_000 * i) for i in range(1, 11)], batcher))
    assert all(c.t_us[-1] - c.t_us[0] <= 30_000 for c in chunks)
    assert all_samples(chunks).tolist() == [10_000 * i for i in range(1, 11)]


def test_reads_a_text_stream():
    stream = io.StringIO("\n".join(line(i) for i in range(1, 8)) + "\n")
    assert all_samples(list(read_chunks(stream))).tolist() == list(range(1, 8))


# --- a real pseudo-terminal ---------------------------------------------------------------


@pytest.fixture
def pty():
    master, slave = os.openpty()
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


def collect(source, want, timeout_s=30.0):
    """Run ``source.chunks`` until ``want`` samples arrived; returns the chunks.  Fails after
    ``timeout_s`` (stopping the source flushes what is pending: that must not count)."""
    stop = threading.Event()
    timed_out = threading.Event()
    timer = threading.Timer(timeout_s, lambda: (timed_out.set(), stop.set()))
    timer.start()
    got = []
    try:
        for chunk in source.chunks(stop):
            got.append(chunk)
            if sum(len(c) for c in got) >= want and not timed_out.is_set():
                stop.set()
    finally:
        timer.cancel()
    assert not timed_out.is_set(), f"{sum(len(c) for c in got)} of {want} samples within {timeout_s} s"
    return got


def unread_bytes(path) -> int:
    """Bytes written to the pseudo-terminal ``path`` that no reader took yet."""
    import fcntl
    import struct

    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
    finally:
        os.close(fd)


def test_serial_device_is_opened_raw_at_the_requested_baud(pty):
    _, path = pty
    fd = open_serial(path, 230400)
    try:
        iflag, oflag, cflag, lflag, ispeed, ospeed, _ = termios.tcgetattr(fd)
        assert not lflag & (termios.ICANON | termios.ECHO) and not iflag & termios.ICRNL
        assert cflag & termios.CSIZE == termios.CS8 and ispeed == ospeed == termios.B230400
    finally:
        os.close(fd)


def test_lines_written_to_a_pty_in_pieces_arrive_as_samples(pty):
    master, path = pty
    text = "".join(line(1000 * i) + "\r\n" for i in range(1, 31)).encode()
    with SerialSource(path, batch_size=8) as source:
        def writer():
            for i in range(0, len(text), 37):  # cuts lines mid-way, as a UART would
                os.write(master, text[i : i + 37])
                time.sleep(0.001)  # pacing: the pieces arrive one by one

        threading.Thread(target=writer, daemon=True).start()
        chunks = collect(source, 30)
    assert all_samples(chunks).tolist() == [1000 * i for i in range(1, 31)]
    assert not source.batcher.malformed and source.end_reason == "stopped"


def test_garbage_on_the_wire_is_counted_and_the_good_lines_survive(pty):
    master, path = pty
    with SerialSource(path, batch_size=4) as source:
        os.write(master, (line(1) + "\n").encode() + b"\x00\xff garbage\n" + b"x" * 2000 + b"\n")
        os.write(master, (line(2) + "\n" + line(3) + "\n").encode())
        chunks = collect(source, 3)
    assert all_samples(chunks).tolist() == [1, 2, 3]
    assert source.batcher.malformed["too_long"] == 1 and sum(source.batcher.malformed.values()) == 2


def test_a_slow_device_is_flushed_after_idle_time(pty):
    master, path = pty
    with SerialSource(path, batch_size=100, idle_flush_s=0.1, poll_s=0.02) as source:
        os.write(master, (line(1) + "\n" + line(2) + "\n").encode())
        chunks = collect(source, 2)  # a batch of 100 never fills: only the idle flush hands them over
    assert all_samples(chunks).tolist() == [1, 2]


def test_closing_the_other_end_ends_the_source_with_eof_and_flushes(pty):
    master, path = pty
    with SerialSource(path, batch_size=100, idle_flush_s=10.0) as source:
        chunks = []
        reader = threading.Thread(target=lambda: chunks.extend(source.chunks()), daemon=True)
        reader.start()
        os.write(master, (line(1) + "\n" + line(2) + "\npartial,1").encode())
        # everything written was read, the partial line too
        assert wait_until(lambda: source.batcher.samples >= 2 and unread_bytes(path) == 0, 10.0)
        os.close(master)  # (a pty discards what was not read yet: close only after reading)
        reader.join(10.0)
    assert not reader.is_alive() and source.end_reason == "eof"
    assert all_samples(chunks).tolist() == [1, 2] and source.batcher.malformed["truncated_line"] == 1


def test_open_serial_refuses_a_non_terminal_and_an_unknown_baud(tmp_path, pty):
    plain = tmp_path / "not-a-tty"
    plain.write_text("")
    with pytest.raises(OSError, match="not a serial device"):
        open_serial(str(plain))
    with pytest.raises(ValueError, match="baud"):
        open_serial(pty[1], 12345)
