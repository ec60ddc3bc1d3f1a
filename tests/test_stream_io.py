"""Streaming sources, sinks and the socket frame protocol."""

import csv
import json
import socket
import struct
import threading
import time

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.stream import (
    CsvSink,
    FolderSource,
    FrameQueue,
    TcpPublisher,
    TcpSource,
    encode_frame,
    open_sink,
    open_source,
    send_frames,
)
from hybridforce.stream.protocol import Frame, FrameError, decode_header


def _volume(seed=0, shape=(4, 5, 6)):
    return np.random.default_rng(seed).random(shape, dtype=np.float32)


def _collect(source, n, timeout=10.0):
    """Read ``n`` frames from a source in a thread (sources block while waiting)."""
    got = []

    def run():
        for frame in source:
            got.append(frame)
            if len(got) >= n:
                break

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return got, thread


def _wait_for(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


@pytest.mark.network
# -- protocol ---------------------------------------------------------------------------------
def test_frame_round_trip_through_a_socket_pair():
    vol = _volume()
    a, b = socket.socketpair()
    with a, b:
        a.sendall(encode_frame(vol, 1.25, reference=True, force_N=[0.1, 0.2, 0.3],
                               spacing_mm=np.array([0.04, 0.15, 0.15])))
        a.sendall(encode_frame((vol * 255).astype(np.uint8), 1.5))
        from hybridforce.stream.protocol import read_frame

        header, got, _ = read_frame(b)
        assert header["t"] == 1.25 and header["reference"] is True
        assert header["force_N"] == [0.1, 0.2, 0.3]
        assert header["spacing_mm"] == (0.04, 0.15, 0.15)
        np.testing.assert_array_equal(got, vol)
        header, got, _ = read_frame(b)
        assert "spacing_mm" not in header
        # uint8 is scaled to [0, 1] by 255
        np.testing.assert_allclose(got, np.floor(vol * 255) / 255, atol=1e-6)
        a.close()
        assert read_frame(b) is None  # clean end of stream


@pytest.mark.parametrize("header, message", [
    (b"not json", "not UTF-8 JSON"),
    (b"[1, 2]", "JSON object"),
    (json.dumps({"shape": [2, 2, 2], "dtype": "float32"}).encode(), "lacks 't'"),
    (json.dumps({"shape": [2, 2], "dtype": "float32", "t": 0}).encode(), "three positive"),
    (json.dumps({"shape": [2, 2, 2], "dtype": "object", "t": 0}).encode(), "not allowed"),
    (json.dumps({"shape": [2, 2, 2], "dtype": "float32", "t": "x"}).encode(), "number"),
    (json.dumps({"shape": [1024, 1024, 1024], "dtype": "float32", "t": 0}).encode(),
     "exceeds the limit"),
    *[(json.dumps({"shape": [2, 2, 2], "dtype": "float32", "t": 0, "spacing_mm": bad}).encode(),
       "'spacing_mm' must be three finite positive") for bad in
      ([0.04, 0.15], [0.04, 0.0, 0.15], [0.04, -0.1, 0.15], [0.04, "0.1", 0.15],
       [0.04, True, 0.15], 0.1, {"dz": 0.04})],
    (b'{"shape": [2, 2, 2], "dtype": "float32", "t": 0, "spacing_mm": [NaN, 0.1, 0.1]}',
     "'spacing_mm' must be three finite positive"),
])
def test_bad_headers_are_rejected(header, message):
    with pytest.raises(FrameError, match=message):
        decode_header(header)


def test_unsendable_dtype_is_refused():
    with pytest.raises(FrameError, match="not sendable"):
        encode_frame(np.zeros((2, 2, 2), dtype=np.int64), 0.0)
    with pytest.raises(FrameError, match="spacing_mm"):
        encode_frame(np.zeros((2, 2, 2), dtype=np.float32), 0.0, spacing_mm=(0.1, 0.1))


@pytest.mark.network
# -- TCP source ----------------------------------------------------------------------------
def test_tcp_source_rejects_bad_clients_and_keeps_serving():
    source = TcpSource("127.0.0.1", 0, max_frame_bytes=4096).start()
    try:
        assert source.address[0] == "127.0.0.1"
        got, thread = _collect(source, 2)
        vol = _volume(1)
        # 1. garbage bytes: bad magic
        with socket.create_connection(source.address) as s:
            s.sendall(b"GET / HTTP/1.1\r\n\r\n")
            reply = s.recv(1024)
        assert b"bad frame magic" in reply
        # 2. malformed JSON header
        head = b"{shape: nope"
        with socket.create_connection(source.address) as s:
            s.sendall(struct.pack(">4sI", b"HFV1", len(head)) + head)
            assert b"not UTF-8 JSON" in s.recv(1024)
        # 3. oversized frame (announced 64**3 float32 > 4096 bytes)
        with socket.create_connection(source.address) as s:
            s.sendall(encode_frame(np.zeros((64, 64, 64), np.float32), 0.0)[:200])
            assert b"exceeds the limit" in s.recv(1024)
        assert _wait_for(lambda: source.rejected == 3)
        # the server still takes good frames, from a new connection
        assert send_frames(source.address, [(vol, 0.5), (vol, 0.75, {"reference": True})]) == 2
        thread.join(10)
        assert [f.t for f in got] == [0.5, 0.75]
        assert [f.reference for f in got] == [False, True]
        np.testing.assert_array_equal(got[0].volume, vol)
    finally:
        source.close()


@pytest.mark.network
def test_tcp_source_drops_a_sender_stalled_mid_frame_but_not_an_idle_one():
    source = TcpSource("127.0.0.1", 0, frame_timeout_s=0.3).start()
    try:
        got, thread = _collect(source, 1)
        idle = socket.create_connection(source.address)       # connected, sends nothing
        stalled = socket.create_connection(source.address)
        stalled.sendall(encode_frame(_volume(), 0.0)[:50])     # half a header, then silence
        assert _wait_for(lambda: source.connections == 2)
        time.sleep(0.6)
        stalled.settimeout(2)
        reply = b"".join(iter(lambda: stalled.recv(4096), b""))  # told why, then closed
        assert b"frame not complete in time" in reply
        idle.sendall(encode_frame(_volume(4), 1.0))             # the idle one still works
        thread.join(10)
        assert len(got) == 1 and got[0].t == 1.0
        idle.close()
        stalled.close()
    finally:
        source.close()


def test_open_source_specs(tmp_path):
    with pytest.raises(InputError, match="did you mean 'folder'"):
        open_source("foldr:/tmp")
    with pytest.raises(InputError, match="expected dataset"):
        open_source("folder")
    with pytest.raises(InputError, match="no such folder"):
        open_source(f"folder:{tmp_path / 'missing'}")
    with pytest.raises(InputError, match="tcp:HOST:PORT"):
        open_source("tcp:localhost")
    src = open_source("tcp::0")
    assert isinstance(src, TcpSource) and src.host == "127.0.0.1"


# -- folder source -------------------------------------------------------------------------
def test_folder_source_picks_up_files_written_while_running(tmp_path):
    np.save(tmp_path / "reference.npy", _volume(0))
    source = FolderSource(tmp_path, poll_s=0.02)
    got, thread = _collect(source, 3)
    try:
        assert _wait_for(lambda: len(got) == 1)
        assert got[0].reference and got[0].meta["file"] == "reference.npy"
        # a file being written is not read until it is complete and unchanged
        partial = tmp_path / "f001.npz"
        with open(partial, "wb") as fh:
            fh.write(b"PK\x03\x04 half a zip")
            fh.flush()
            time.sleep(0.02)
            assert len(got) == 1
        vol = _volume(2)
        np.savez(tmp_path / "f001.npz", volume=vol, t=3.5, force_N=[0, 0, 0.1])
        # write-then-rename
        with open(tmp_path / "f002.npy.partial", "wb") as fh:
            np.save(fh, _volume(3))
        (tmp_path / "f002.npy.partial").rename(tmp_path / "f002.npy")
        thread.join(10)
        assert len(got) == 3
        assert got[1].t == 3.5 and not got[1].reference
        np.testing.assert_array_equal(got[1].volume, vol)
        np.testing.assert_array_equal(got[1].force_N, [0, 0, 0.1])
        np.testing.assert_array_equal(got[2].volume, _volume(3))
    finally:
        source.close()


def test_folder_source_skips_unreadable_files(tmp_path):
    (tmp_path / "bad.npy").write_bytes(b"not a numpy file at all")
    np.savez(tmp_path / "nokey.npz", data=np.zeros(3))
    np.savez(tmp_path / "badspacing.npz", volume=_volume(), spacing_mm=[0.04, 0.0, 0.15])
    np.savez(tmp_path / "textspacing.npz", volume=_volume(), spacing_mm=["a", "b", "c"])
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.2)
    assert list(source) == []
    assert source.rejected == 4


def test_folder_source_reads_the_spacing_of_npz_files(tmp_path):
    np.savez(tmp_path / "a.npz", volume=_volume(), t=0.0, spacing_mm=[0.04, 0.15, 0.15])
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.2)
    frames = list(source)
    assert [f.spacing_mm for f in frames] == [(0.04, 0.15, 0.15)]


# -- queue and sinks ----------------------------------------------------------------------------
def test_frame_queue_drops_the_oldest_but_never_a_reference():
    q = FrameQueue(2)
    frames = [Frame(np.zeros(1), t=i, index=i, reference=(i == 0)) for i in range(5)]
    for f in frames:
        q.put(f)
    q.finish()
    assert q.dropped == 3
    assert [f.index for f in iter(q.get, None)] == [0, 4]


def _estimate(i, valid=True):
    return {"t": 0.1 * i, "frame": i, "force_N": [0.0, 0.001 * i, float("nan")],
            "std_N": [0.01] * 3, "raw_force_N": None if not valid else [0.0, 0.0, 0.1],
            "raw_std_N": None, "latency_ms": 12.5, "valid": valid,
            "reason": None if valid else "volume holds NaN or inf"}


def test_csv_and_json_lines_sinks(tmp_path):
    sink = open_sink(str(tmp_path / "out.csv"))
    assert isinstance(sink, CsvSink)
    for i in range(3):
        sink.write(_estimate(i, valid=i != 1))
    sink.close()
    rows = list(csv.DictReader(open(tmp_path / "out.csv")))
    assert len(rows) == 3
    assert rows[2]["force_N_y"] == repr(0.002) and rows[2]["force_N_z"] == ""
    assert rows[1]["valid"] == "False" and rows[1]["raw_force_N_x"] == ""
    sink = open_sink(str(tmp_path / "out.jsonl"))
    sink.write(_estimate(0))
    sink.close()
    line = json.loads((tmp_path / "out.jsonl").read_text())  # strict JSON: NaN -> null
    assert line["force_N"][2] is None
    with pytest.raises(InputError, match="expected FILE.csv"):
        open_sink(str(tmp_path / "out.txt"))


@pytest.mark.network
def test_tcp_publisher_sends_json_lines():
    pub = TcpPublisher("127.0.0.1", 0)
    try:
        with socket.create_connection(pub.address, timeout=5) as s:
            assert _wait_for(lambda: pub.n_subscribers == 1)
            pub.write(_estimate(7))
            data = b""
            while not data.endswith(b"\n"):
                data += s.recv(4096)
        assert json.loads(data)["frame"] == 7
    finally:
        pub.close()
