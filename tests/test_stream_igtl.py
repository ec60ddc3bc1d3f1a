"""OpenIGTLink: IMAGE messages in (axes, spacing, limits), force estimates out, end to end.

The wire layout is checked against the OpenIGTLink IMAGE specification by reading the
packed bytes with ``struct`` (not with the code under test); the sockets are loopback only.
"""

import json
import socket
import struct
import threading
import time

import numpy as np
import pytest

pyigtl = pytest.importorskip("pyigtl")

from hybridforce.cli import main  # noqa: E402
from hybridforce.errors import InputError  # noqa: E402
from hybridforce.stream import open_sink, open_source  # noqa: E402
from hybridforce.stream.igtl import (  # noqa: E402
    IgtlPublisher,
    IgtlSource,
    MessageError,
    decode_image,
    estimate_messages,
    image_message,
    read_message,
)
from hybridforce.stream.igtl.wire import crc64  # noqa: E402

SPACING = (0.04, 0.15, 0.2)  # (dz, dy, dx) mm, all different so a swap shows


def _indexed_volume(shape=(3, 4, 5), dtype=np.float32):
    """Voxel value encodes its (z, y, x) index: 100 z + 10 y + x (scaled for floats)."""
    z, y, x = np.indices(shape)
    values = 100 * z + 10 * y + x
    return (values / 1000).astype(dtype) if np.dtype(dtype).kind == "f" else values.astype(dtype)


def _read_ijk(packed: bytes):
    """Voxel grid (i, j, k) sizes, matrix columns and a voxel getter, read from the bytes as
    the OpenIGTLink IMAGE specification lays them out (header v1)."""
    body = packed[58:]
    _, _, scalar, endian, _, ni, nj, nk = struct.unpack_from(">HBBBBHHH", body, 0)
    matrix = np.array(struct.unpack_from(">12f", body, 12)).reshape(4, 3)  # t, s, n, centre
    dtype = np.dtype({3: "u1", 5: "u2", 10: "f4", 11: "f8"}[scalar])
    dtype = dtype.newbyteorder(">" if endian == 1 else "<")
    voxels = body[72:]

    def voxel(i, j, k):
        offset = (i + j * ni + k * ni * nj) * dtype.itemsize
        return np.frombuffer(voxels, dtype, count=1, offset=offset)[0]

    return (ni, nj, nk), matrix[:3], voxel


def _message_over_a_socket(packed: bytes, **options):
    a, b = socket.socketpair()
    with a, b:
        a.sendall(packed)
        return read_message(b, **options)


# -- axes and spacing -----------------------------------------------------------------------
@pytest.mark.parametrize("axes, ijk_of_zyx", [("kji", (2, 1, 0)), ("ikj", (0, 2, 1))])
def test_image_axes_follow_the_igtl_layout(axes, ijk_of_zyx):
    """Our (Z, Y, X) voxel (z, y, x) sits where the IGTL index axes named by ``axes`` say."""
    volume = _indexed_volume()
    packed = image_message(volume, SPACING, t=5.0, axes=axes).pack()
    sizes, columns, voxel = _read_ijk(packed)
    # our axis n is IGTL axis axes[n]: its size and its matrix column's length (spacing)
    for n, letter in enumerate(axes):
        column = "ijk".index(letter)
        assert sizes[column] == volume.shape[n]
        assert np.linalg.norm(columns[column]) == pytest.approx(SPACING[n], rel=1e-6)
    for z, y, x in [(0, 0, 0), (2, 3, 4), (1, 2, 3), (2, 0, 1)]:
        ijk = [0, 0, 0]
        for n, value in enumerate((z, y, x)):
            ijk["ijk".index(axes[n])] = value
        assert voxel(*ijk) == volume[z, y, x]
    # and our decoder reads the same bytes back into (Z, Y, X)
    got = decode_image(_message_over_a_socket(packed), axes=axes)
    np.testing.assert_array_equal(got.volume, volume)
    np.testing.assert_allclose(got.spacing_mm, SPACING, rtol=1e-6)
    assert got.timestamp == pytest.approx(5.0) and got.device == "Image"


def test_spacing_comes_from_an_oriented_matrix_as_slicer_sends_it():
    """A rotated ijk-to-world matrix (direction cosines × spacing) gives the column norms."""
    rng = np.random.default_rng(3)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    di, dj, dk = 0.2, 0.15, 0.04
    matrix = np.eye(4)
    matrix[:3, :3] = rotation @ np.diag([di, dj, dk])
    matrix[:3, 3] = [10.0, -5.0, 3.0]
    voxels = _indexed_volume(dtype=np.uint16)   # pyigtl's array axes are (k, j, i)
    packed = pyigtl.ImageMessage(voxels, ijk_to_world_matrix=matrix, timestamp=7.5,
                                 device_name="OCT").pack()
    got = decode_image(_message_over_a_socket(packed))
    assert got.spacing_mm == pytest.approx((dk, dj, di), rel=1e-6)
    np.testing.assert_allclose(got.volume, voxels / 65535.0, rtol=1e-6)
    assert got.volume.dtype == np.float32 and got.device == "OCT"


def _as_big_endian(packed: bytes, itemsize: int) -> bytes:
    """The same IMAGE with big-endian voxels (endianness code 1), as some senders write."""
    body = bytearray(packed[58:])
    body[4] = 1
    voxels = np.frombuffer(bytes(body[72:]), f"<u{itemsize}") if itemsize > 1 else None
    if voxels is not None:
        body[72:] = voxels.astype(f">u{itemsize}").tobytes()
    return _raw(b"IMAGE", bytes(body))


@pytest.mark.parametrize("dtype", ["u1", "u2", "f4", "f8"])
@pytest.mark.parametrize("big_endian", [False, True])
def test_accepted_scalar_types_and_byte_orders(dtype, big_endian):
    volume = _indexed_volume(dtype=np.dtype(dtype))
    packed = image_message(volume, SPACING).pack()
    if big_endian:
        packed = _as_big_endian(packed, volume.dtype.itemsize)
    got = decode_image(_message_over_a_socket(packed))
    scale = np.iinfo(volume.dtype).max if volume.dtype.kind == "u" else 1.0
    np.testing.assert_allclose(got.volume, volume.astype(np.float64) / scale, rtol=1e-6)


# -- malformed messages ----------------------------------------------------------------------
def _raw(kind: bytes, body: bytes, *, device=b"Image", version=1, body_size=None, crc=None):
    """A message packed by hand (so it can break the rules)."""
    header = struct.pack(">H12s20sIIQQ", version, kind, device, 0, 0,
                         len(body) if body_size is None else body_size,
                         crc64(body) if crc is None else crc)
    return header + body


def _image_with_scalar_type(code: int) -> bytes:
    packed = bytearray(image_message(_indexed_volume(dtype=np.uint8), SPACING).pack())
    packed[58 + 3] = code
    body = bytes(packed[58:])
    return _raw(b"IMAGE", body)


@pytest.mark.parametrize("packed, message, options", [
    (_raw(b"IMAGE", b"", body_size=10 ** 9), "exceeds the limit", {}),
    (_raw(b"IMAGE", bytes(80), crc=12345), "CRC mismatch", {}),
    (_raw(b"IMAGE", bytes(80), version=7), "header version 7", {}),
    (_raw(b"IM\x01AGE", bytes(8)), "printable ASCII", {}),
    (b"GET / HTTP/1.1\r\nHost: x\r\n\r\n" + bytes(40), "header version", {}),
    (_raw(b"IMAGE", bytes(8), body_size=20), "not complete", {"timeout_s": 0.2}),
])
def test_read_message_refuses_what_breaks_the_protocol(packed, message, options):
    a, b = socket.socketpair()
    with a, b:
        a.sendall(packed)
        with pytest.raises(MessageError, match=message):
            read_message(b, max_message_bytes=1 << 20, **options)


@pytest.mark.parametrize("code, message", [(4, "int16 not accepted"),
                                           (99, "code 99 not accepted")])
def test_decode_refuses_other_scalar_types(code, message):
    with pytest.raises(MessageError, match=message):
        decode_image(_message_over_a_socket(_image_with_scalar_type(code)))


def test_decode_refuses_a_body_that_does_not_fit_the_grid():
    packed = image_message(_indexed_volume(dtype=np.uint8), SPACING).pack()
    body = packed[58:-7]                                      # seven voxels short
    with pytest.raises(MessageError, match="malformed IMAGE"):
        decode_image(_message_over_a_socket(_raw(b"IMAGE", body)))


# -- the source on loopback ------------------------------------------------------------------
def _collect(source, n):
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


def _closed_by_peer(sock, timeout=5.0) -> bool:
    sock.settimeout(timeout)
    try:
        while sock.recv(4096):
            pass
        return True
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


@pytest.mark.network
def test_source_receives_what_a_pyigtl_client_sends():
    source = IgtlSource("127.0.0.1", 0).start()
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", source.address[1])
    try:
        assert source.address[0] == "127.0.0.1"
        got, thread = _collect(source, 2)
        volume = _indexed_volume(dtype=np.uint8)
        client.send_message(image_message(volume, SPACING, t=10.25, device="OCT",
                                          reference=True), wait=True)
        client.send_message(image_message(volume, SPACING, t=10.5, device="OCT",
                                          force_N=[0.01, -0.02, 0.3]), wait=True)
        thread.join(10)
        assert [f.t for f in got] == pytest.approx([10.25, 10.5])
        assert [f.reference for f in got] == [True, False]
        assert got[0].force_N is None
        np.testing.assert_allclose(got[1].force_N, [0.01, -0.02, 0.3])
        np.testing.assert_allclose(got[1].volume, volume / 255.0, rtol=1e-6)
        assert got[1].spacing_mm == pytest.approx(SPACING, rel=1e-6)
        assert got[1].meta["device"] == "OCT" and got[1].index == 1
        assert source.rejected == 0
    finally:
        client.stop()
        source.close()


def _slow_sender(address, packed, stop):
    """Sends the header, then one body byte every 50 ms (alive, but far too slow)."""
    with socket.create_connection(address) as s:
        s.sendall(packed[:58])
        for byte in packed[58:]:
            if stop.is_set():
                return
            try:
                s.sendall(bytes([byte]))
            except OSError:
                return
            time.sleep(0.05)


@pytest.mark.network
def test_source_refuses_bad_messages_while_a_good_sender_keeps_streaming():
    source = IgtlSource("127.0.0.1", 0, max_message_bytes=1 << 16,
                        message_timeout_s=2.0).start()
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", source.address[1])
    stop = threading.Event()
    n_good = 12
    volume = _indexed_volume()
    try:
        got, thread = _collect(source, n_good)

        def stream_good():
            for k in range(n_good):
                client.send_message(image_message(volume, SPACING, t=1.0 + k), wait=True)
                client.send_message(pyigtl.TransformMessage(np.eye(4), device_name="Tool"),
                                    wait=True)          # standard, not an image: ignored
                time.sleep(0.05)

        good = threading.Thread(target=stream_good, daemon=True)
        good.start()
        slow = threading.Thread(target=_slow_sender, daemon=True, args=(
            source.address, image_message(volume, SPACING).pack(), stop))
        slow.start()
        bad = [
            _raw(b"IMAGE", b"", body_size=1 << 20),               # over the limit, unread
            _raw(b"IMAGE", bytes(100), crc=1),                    # CRC mismatch
            _raw(b"FOO", bytes(4)),                               # not an OpenIGTLink type
            _image_with_scalar_type(4),                           # int16
            b"GET / HTTP/1.1\r\n\r\n" + bytes(64),                # not OpenIGTLink at all
        ]
        for packed in bad:
            with socket.create_connection(source.address) as s:
                s.sendall(packed)
                assert _closed_by_peer(s)
        slow.join(15)                                             # dropped by the deadline
        assert _wait_for(lambda: source.rejected == len(bad) + 1)
        good.join(30)
        thread.join(30)
        assert [f.t for f in got] == pytest.approx([1.0 + k for k in range(n_good)])
        assert all(np.array_equal(f.volume, volume) for f in got)
        assert _wait_for(lambda: source.ignored == n_good)
        assert source.rejected == len(bad) + 1
    finally:
        stop.set()
        client.stop()
        source.close()


@pytest.mark.network
def test_source_serves_a_limited_number_of_senders():
    source = IgtlSource("127.0.0.1", 0, max_connections=2).start()
    try:
        first = socket.create_connection(source.address)
        second = socket.create_connection(source.address)
        assert _wait_for(lambda: source.connections == 2)
        third = socket.create_connection(source.address)
        assert _closed_by_peer(third)
        assert source.refused_connections == 1
        first.close()                                 # a free slot is taken again
        assert _wait_for(lambda: source.n_connected == 1)
        fourth = socket.create_connection(source.address)
        assert _wait_for(lambda: source.connections == 3)
        for s in (second, third, fourth):
            s.close()
    finally:
        source.close()


@pytest.fixture
def pyigtl_server():
    """pyigtl's own server on a free loopback port (it installs SIGINT/SIGTERM handlers:
    they are put back afterwards)."""
    import signal

    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    try:
        yield server
    finally:
        server.stop()
        for sig, handler in saved.items():
            signal.signal(sig, handler)


@pytest.mark.network
def test_client_mode_reads_a_server_that_pushes_images(pyigtl_server):
    """``igtl-client:``: connect to a server (PlusServer's role), take what it pushes."""
    port = pyigtl_server.server_address[1]
    source = open_source(f"igtl-client:127.0.0.1:{port}", reconnect_s=0.1)
    try:
        assert source.connect and str(source) == f"igtl-client:127.0.0.1:{port}"
        got, thread = _collect(source, 2)
        assert _wait_for(lambda: source.n_connected == 1)
        volume = _indexed_volume(dtype=np.uint16)
        for k in range(2):
            pyigtl_server.send_message(image_message(volume, SPACING, t=20.0 + k), wait=True)
        thread.join(10)
        assert [f.t for f in got] == pytest.approx([20.0, 21.0])
        np.testing.assert_allclose(got[0].volume, volume / 65535.0, rtol=1e-6)
        assert got[0].spacing_mm == pytest.approx(SPACING, rel=1e-6)
    finally:
        source.close()


def test_specs_name_igtl():
    src = open_source("igtl::0")
    assert isinstance(src, IgtlSource) and src.host == "127.0.0.1"
    with pytest.raises(InputError, match="igtl:HOST:PORT"):
        open_source("igtl:localhost")
    with pytest.raises(InputError, match="did you mean 'igtl-client'"):
        open_source("igtl-clinet:localhost:1")
    with pytest.raises(InputError, match="permutation of 'ijk'"):
        IgtlSource(axes="kjj")
    with pytest.raises(InputError, match="igtl:HOST:PORT"):
        open_sink("igtl:nowhere")


# -- the sink ------------------------------------------------------------------------------
def _estimate(i, force=(0.001, -0.002, 0.05)):
    return {"t": 100.0 + 0.2 * i, "frame": i, "force_N": None if force is None else list(force),
            "std_N": [0.004, 0.005, 0.006], "raw_force_N": [0.0, 0.0, 0.05],
            "raw_std_N": None, "latency_ms": 12.5, "valid": force is not None,
            "reason": None if force is not None else "volume holds NaN or inf"}


def _read_messages(data: bytes):
    """Split a byte stream into pyigtl messages."""
    out = []
    while len(data) >= 58:
        fields = pyigtl.MessageBase.parse_header(data[:58])
        body = data[58:58 + fields["body_size"]]
        message = pyigtl.MessageBase.create_message(fields["message_type"])
        message.unpack(fields, body)
        out.append(message)
        data = data[58 + fields["body_size"]:]
    return out


def test_estimate_messages_carry_the_force_in_millinewtons_and_the_json():
    estimate = _estimate(3)
    transform, text = _read_messages(estimate_messages(estimate))
    assert transform.message_type == "TRANSFORM" and transform.device_name == "Force"
    np.testing.assert_allclose(transform.matrix[:3, 3], [1.0, -2.0, 50.0], rtol=1e-6)
    np.testing.assert_array_equal(transform.matrix[:3, :3], np.eye(3))
    assert transform.timestamp == pytest.approx(estimate["t"])
    assert text.message_type == "STRING" and text.device_name == "ForceEstimate"
    assert json.loads(text.string) == estimate
    # no estimate yet: the JSON alone
    (only,) = _read_messages(estimate_messages(_estimate(4, force=None)))
    assert only.message_type == "STRING" and json.loads(only.string)["force_N"] is None


@pytest.mark.network
def test_publisher_reaches_a_pyigtl_client_and_drops_a_stalled_receiver():
    pub = IgtlPublisher("127.0.0.1", 0)
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", pub.address[1])
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        assert _wait_for(lambda: pub.n_receivers == 1)
        stalled.connect(pub.address)                    # connects, never reads
        assert _wait_for(lambda: pub.n_receivers == 2)
        for i in range(20000):                          # at most ~10 MB
            pub.write(_estimate(i, force=(0.001 * (i % 7), 0.0, 0.02)))
            if pub.n_receivers == 1:
                break
        assert pub.n_receivers == 1                     # the stalled one is gone
        last = _estimate(7, force=(0.003, 0.004, 0.1))
        # the client keeps the newest message per device: write until it is the last one
        end = time.monotonic() + 10
        transform = text = None
        while time.monotonic() < end:
            pub.write(last)
            transform = client.wait_for_message("Force", timeout=0.2) or transform
            text = client.wait_for_message("ForceEstimate", timeout=0.2) or text
            if (transform is not None and text is not None
                    and json.loads(text.string) == last
                    and np.allclose(transform.matrix[:3, 3], [3.0, 4.0, 100.0], rtol=1e-6)):
                break
        else:
            pytest.fail("the last estimate never reached the pyigtl client")
        assert transform.timestamp == pytest.approx(last["t"])
    finally:
        stalled.close()
        client.stop()
        pub.close()


# -- end to end ----------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _send_sequence(port, data, sequence, offset_s):
    """Replay a dataset sequence as a PLUS-like sender: the reference first, each image with
    its spacing, timestamp and true force in the v2 metadata."""
    from hybridforce.data import load_dataset
    from hybridforce.stream import DatasetSource

    spacing = tuple(load_dataset(data).spacing_mm)
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    try:
        for frame in DatasetSource(data, sequence):
            client.send_message(image_message(frame.volume, spacing, t=offset_s + frame.t,
                                              device="OCT", reference=frame.reference,
                                              force_N=frame.force_N), wait=True)
        time.sleep(0.2)
    finally:
        client.stop()


@pytest.mark.network
@pytest.mark.slow
def test_cli_streams_from_an_igtl_sender(stream_study, tmp_path, capsys):
    """``hybridforce stream --source igtl:...`` estimates what the dataset replay does."""
    from hybridforce.data import load_dataset
    from hybridforce.stream import run_stream

    study_dir, data, sequence = stream_study
    n = int((load_dataset(data).sequences == sequence).sum())
    port = _free_port()
    sender = threading.Thread(target=_send_sequence, args=(port, data, sequence, 1000.0),
                              daemon=True)
    sender.start()
    out = tmp_path / "igtl.jsonl"
    code = main(["stream", "--model", str(study_dir), "--source", f"igtl:127.0.0.1:{port}",
                 "--out", str(out), "--max-frames", str(n + 1), "--idle-timeout", "30",
                 "--queue-size", str(n + 1)])
    err = capsys.readouterr().err
    assert code == 0, err
    sender.join(30)
    summary = json.loads(err.strip().splitlines()[-1])["summary"]
    assert summary["estimates"] == summary["valid"] == summary["n_truth"] == n
    assert summary["references"] == 1 and summary["rejected"] == summary["dropped"] == 0
    via_igtl = [json.loads(line) for line in open(out)]
    replay = tmp_path / "replay.jsonl"
    run_stream(study_dir, source=f"dataset:{data}:{sequence}", out=str(replay))
    via_dataset = [json.loads(line) for line in open(replay)]
    assert len(via_igtl) == len(via_dataset) == n
    for a, b in zip(via_igtl, via_dataset):
        assert a["t"] == pytest.approx(1000.0 + b["t"], abs=1e-6)
        np.testing.assert_allclose(a["raw_force_N"], b["raw_force_N"], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(a["force_N"], b["force_N"], rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(a["true_force_N"], b["true_force_N"])
