"""Faults of a stream: bad options, hostile senders, damaged files, clock jumps, Ctrl-C.

Each family is parametrised over cases, so that a new case is one line; each case states
the outcome: a one-line error with exit 2 before anything runs, a refused sender or file
that is counted while the stream goes on, or a recovery.
"""

import json
import socket
import time
import zipfile

import numpy as np
import pytest

from hybridforce.cli import main
from hybridforce.estimators import KalmanForceSmoother
from hybridforce.pipeline import InputContract
from hybridforce.stream import FolderSource, StreamEngine, TcpSource
from hybridforce.stream.engine import RESYNC_FRAMES
from hybridforce.stream.protocol import Frame, encode_frame

SHAPE = (4, 4, 4)


class _Model:
    def __init__(self):
        self.contract = InputContract(shape=SHAPE)
        self.last_timings_ms = {}

    def prepare_reference(self, reference):
        pass

    def estimate(self, reference, deformed):
        return deformed.reshape(-1)[:3].astype(float), np.full(3, 1e-3)


def _frame(t, index, reference=False, value=0.0):
    v = np.full(SHAPE, value, np.float32)
    return Frame(v, t=t, index=index, reference=reference, received=time.perf_counter())


def _exit_code(args) -> int:
    """The exit code of the command line (argparse exits, the library's errors return)."""
    try:
        return main(args)
    except SystemExit as exc:
        return int(exc.code)


# -- options refused before anything runs ------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["--source", "tcp:127.0.0.1:99999"], "port must be a number in 0..65535"),
    (["--source", "igtl:127.0.0.1:70000"], "port must be a number in 0..65535"),
    (["--source", "folder:x", "--idle-timeout", "-5"], "expected a positive number"),
    (["--source", "folder:x", "--idle-timeout", "0"], "expected a positive number"),
    (["--source", "tcp:127.0.0.1:0", "--rate", "0"], "expected a positive number"),
    (["--source", "tcp:127.0.0.1:0", "--predict-to", "soon"], "predict_to must be"),
])
def test_bad_stream_options_are_one_line(stream_study, args, message, capsys):
    study_dir, _, _ = stream_study
    assert _exit_code(["stream", "--model", str(study_dir), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and message in err[-1], err
    assert not any("Traceback" in line for line in err)


def test_a_port_in_use_is_one_line(stream_study, capsys):
    study_dir, _, _ = stream_study
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        code = main(["stream", "--model", str(study_dir), "--source", f"tcp:127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err[-1].startswith(f"error: tcp:127.0.0.1:{port}: cannot listen")


@pytest.mark.parametrize("force, code", [(False, 2), (True, 0)])
def test_an_existing_recording_is_replaced_only_with_force(stream_study, tmp_path, capsys,
                                                           force, code):
    study_dir, data, sequence = stream_study
    out = tmp_path / "rec.jsonl"
    out.write_text("an earlier recording\n")
    args = ["stream", "--model", str(study_dir), "--source", f"dataset:{data}:{sequence}",
            "--out", str(out), "--max-frames", "3"] + (["--force"] if force else [])
    assert main(args) == code
    if not force:
        assert "exists; use --force" in capsys.readouterr().err
        assert out.read_text() == "an earlier recording\n"
    else:
        assert len(out.read_text().splitlines()) == 2    # 3 frames: a reference and 2 more


# -- clock faults: the stream recovers ---------------------------------------------------------
@pytest.mark.parametrize("times, valid, resyncs", [
    ([0.1, 0.2, 1e9, 0.3, 0.4, 0.5, 0.6], [1, 1, 1, 0, 0, 1, 1], 2),   # a far-future stamp
    ([0.1, 0.2, 0.3, 0.15, 0.4, 0.5], [1, 1, 1, 0, 1, 1], 0),          # one out of order
    ([5.0, 5.1, 0.0, 0.1, 0.2, 0.3], [1, 1, 0, 0, 1, 1], 1),           # the sender restarted
    ([0.1, 0.2, 500.0, 500.1], [1, 1, 1, 1], 1),                       # a long pause
])
def test_clock_faults_cost_at_most_a_few_frames(times, valid, resyncs):
    assert RESYNC_FRAMES == 3
    engine = StreamEngine(_Model(), KalmanForceSmoother())
    engine.process(_frame(0.0, 0, reference=True))
    got = [engine.process(_frame(t, k + 1, value=0.01)) for k, t in enumerate(times)]
    assert [int(e["valid"]) for e in got] == valid
    assert engine.summary.resyncs == resyncs


# -- hostile senders on the TCP source: refused and counted, good ones go on -------------------
def _reply(sock) -> bytes:
    """What the server said before it closed (a reset may swallow it: the refused payload
    was still on its way)."""
    sock.settimeout(5)
    data = b""
    try:
        for chunk in iter(lambda: sock.recv(4096), b""):
            data += chunk
    except ConnectionResetError:
        pass
    return data


@pytest.mark.network
def test_a_sender_over_the_connection_limit_is_refused():
    source = TcpSource("127.0.0.1", 0, max_connections=2).start()
    try:
        a = socket.create_connection(source.address)
        b = socket.create_connection(source.address)
        time.sleep(0.3)
        c = socket.create_connection(source.address)
        assert b"too many senders" in _reply(c)
        assert source.refused_connections == 1 and source.connections == 2
        for s in (a, b, c):
            s.close()
    finally:
        source.close()


@pytest.mark.network
def test_frames_beyond_the_buffer_budget_are_refused_and_the_budget_returns():
    volume = np.zeros((16, 16, 16), np.float32)              # 16 KiB + its float32 copy
    source = TcpSource("127.0.0.1", 0, max_buffered_bytes=40_000).start()
    try:
        first = socket.create_connection(source.address)
        first.sendall(encode_frame(volume, 0.0))             # held: nobody takes frames
        time.sleep(0.3)
        second = socket.create_connection(source.address)
        second.sendall(encode_frame(volume, 1.0))
        _reply(second)                                         # closed by the server
        assert source.rejected == 1 and source.budget.used == 2 * volume.nbytes
        frames = iter(source)
        assert next(frames).t == 0.0                          # taken: its bytes come back
        assert source.budget.used == 0
        first.close()
    finally:
        source.close()


# -- files in a watched folder that would not fit in memory -----------------------------------
def _huge_npy(path):
    """A .npy whose header announces 4 GiB (a sparse file: nothing is really written)."""
    header = {"descr": "<f4", "fortran_order": False, "shape": (1024, 1024, 1024)}
    with path.open("wb") as handle:
        np.lib.format.write_array_header_1_0(handle, header)
        handle.truncate(handle.tell() + 4 * 1024**3)


def _zip_bomb(path):
    """An .npz of a few hundred KiB that unpacks to 320 MiB."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("volume.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(
                member, {"descr": "<f4", "fortran_order": False, "shape": (320, 512, 512)})
            zeros = bytes(1 << 20)
            for _ in range(320):
                member.write(zeros)


@pytest.mark.parametrize("make", [_huge_npy, _zip_bomb])
def test_a_file_too_large_to_load_is_skipped_and_the_stream_goes_on(tmp_path, make):
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    make(tmp_path / ("b1.npy" if make is _huge_npy else "b1.npz"))
    np.savez(tmp_path / "c2.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.5)
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(source)
    assert summary["rejected"] == 1 and summary["valid"] == 1 and summary["references"] == 1


# -- Ctrl-C ----------------------------------------------------------------------------------
def test_ctrl_c_ends_the_stream_with_its_summary_and_the_estimates_so_far():
    written = []

    class Sink:
        def write(self, estimate):
            written.append(estimate)

        def close(self):
            pass

    def frames():
        yield _frame(0.0, 0, reference=True)
        for k in range(1, 4):
            yield _frame(0.1 * k, k, value=0.01)
        raise KeyboardInterrupt

    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(frames(), Sink())
    assert summary["interrupted"] is True and summary["valid"] == 3 == len(written)
    json.dumps(summary)
