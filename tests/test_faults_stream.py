"""Faults of a stream: bad options, hostile senders, damaged files, clock jumps, Ctrl-C.

Each family is parametrised over cases, so that a new case is one line; each case states
the outcome: a one-line error with exit 2 before anything runs, a refused sender or file
that is counted while the stream goes on, or a recovery.
"""

import errno
import io
import json
import os
import socket
import struct
import threading
import time
import zipfile

import numpy as np
import pytest
from fault_checks import assert_one_line_error, run_main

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
    (["--source", "tcp:127.0.0.1:0", "--predict-to", "1e200"], "predict_to must be"),
    (["--source", "tcp:127.0.0.1:0", "--predict-to", "1e30"], "predict_to must be"),
    (["--source", "tcp:127.0.0.1:0", "--rate", "1e-12"], "publishing rate must be in"),
    (["--source", "tcp:127.0.0.1:0", "--queue-size", "100000000"], "queue size must be"),
    (["--source", "tcp:127.0.0.1:0", "--out", "tcp:127.0.0.1:99999"],
     "port must be a number in 0..65535"),
    (["--source", "tcp:127.0.0.1:0", "--out", "igtl:127.0.0.1:99999"],
     "port must be a number in 0..65535"),
    (["--source", "igtl-client:127.0.0.1:0"], "port must be a number in 1..65535"),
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


def _raw_frame(header: bytes, payload: bytes = b"") -> bytes:
    return struct.pack(">4sI", b"HFV1", len(header)) + header + payload


_GOOD_HEAD = b'"shape": [4, 4, 4], "dtype": "float32"'
_PAYLOAD = bytes(4 * 64)


@pytest.mark.network
@pytest.mark.parametrize("header, message", [
    (b"{" + _GOOD_HEAD + b', "t": 0.2, "force_N": [' + b"9" * 400 + b", 0, 0]}",
     b"'force_N' is beyond the range of a float"),
    (b"{" + _GOOD_HEAD + b', "t": ' + b"9" * 400 + b"}", b"'t' is beyond the range of a float"),
    (b"[" * 60000, b"nested too deeply"),
    (b"{" + _GOOD_HEAD + b', "t": 0.2, "spacing_mm": [' + b"9" * 400 + b", 1, 1]}",
     b"spacing_mm' must be three finite positive numbers"),
    (b"{" + _GOOD_HEAD + b', "t": 0.2, "reference": "false"}',
     b"'reference' must be true or false"),
    (b"{" + _GOOD_HEAD + b', "t": true}', b"'t' must be a number"),
    (b'{"shape": [' + b"1, " * 20000 + b'1], "dtype": "float32", "t": 0}',
     b"'shape' must be three positive ints"),
])
def test_a_hostile_header_ends_its_sender_only(header, message):
    """Refused with a reason, counted, its bytes given back; the next sender streams."""
    source = TcpSource("127.0.0.1", 0).start()
    try:
        with socket.create_connection(source.address) as bad:
            bad.sendall(_raw_frame(header, _PAYLOAD))
            reply = _reply(bad)
        assert message in reply and len(reply) < 1000, reply
        with socket.create_connection(source.address) as good:
            good.sendall(encode_frame(np.zeros(SHAPE, np.float32), 1.0))
        frame = next(iter(source))
        assert frame.t == 1.0 and source.rejected == 1 and source.budget.used == 0
    finally:
        source.close()


@pytest.mark.network
def test_the_estimate_publisher_serves_a_bounded_number_of_subscribers():
    from hybridforce.stream.sinks import TcpPublisher

    publisher = TcpPublisher("127.0.0.1", 0, max_subscribers=2)
    try:
        kept = [socket.create_connection(publisher.address) for _ in range(2)]
        deadline = time.monotonic() + 5
        while publisher.n_subscribers < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        with socket.create_connection(publisher.address) as extra:
            assert b"too many subscribers" in _reply(extra)
        publisher.write({"t": 0.0, "frame": 1, "force_N": [0.0, 0.0, 0.01]})
        for conn in kept:
            conn.settimeout(5)
            assert json.loads(conn.recv(4096).decode())["frame"] == 1
            conn.close()
        assert publisher.refused == 1
    finally:
        publisher.close()


@pytest.mark.network
def test_igtl_source_limits_are_the_named_stream_limits(monkeypatch):
    from hybridforce.stream.igtl import IgtlSource
    from hybridforce.stream.igtl.wire import MESSAGE_OVERHEAD_BYTES

    monkeypatch.setenv("HYBRIDFORCE_MAX_STREAM_CONNECTIONS", "1")
    monkeypatch.setenv("HYBRIDFORCE_MAX_STREAM_FRAME_BYTES", "1000")
    monkeypatch.setenv("HYBRIDFORCE_MAX_STREAM_FRAME_SECONDS", "3")
    monkeypatch.setenv("HYBRIDFORCE_MAX_STREAM_BUFFER_BYTES", "5000")
    source = IgtlSource("127.0.0.1", 0)
    assert (source.max_connections, source.max_message_bytes, source.message_timeout_s,
            source.budget.capacity) == (1, 1000 + MESSAGE_OVERHEAD_BYTES, 3.0, 5000)


# -- files in a watched folder: odd contents, a folder that changes under the stream ------------
@pytest.mark.parametrize("extras", [
    {"t": np.array([0.1])}, {"t": np.array([0.1, 0.2])}, {"t": np.array(1 + 2j)},
    {"t": np.array(True)}, {"t": np.array("0.1")}, {"reference": np.array("false")},
    {"reference": np.array([True, False])}, {"force_N": np.array([1.0, 2.0])},
    {"force_N": np.array(["a", "b", "c"])},
])
def test_an_npz_with_an_ill_typed_key_is_skipped_and_the_stream_goes_on(tmp_path, extras):
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    np.savez(tmp_path / "b1.npz", volume=np.full(SHAPE, 0.01, np.float32), **extras)
    np.savez(tmp_path / "c2.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.5)
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(source)
    assert (summary["rejected"], summary["valid"], summary["references"]) == (1, 1, 1)
    assert summary["source_error"] is None


def test_a_watched_folder_that_vanishes_ends_the_stream_with_its_summary(tmp_path):
    folder = tmp_path / "incoming"
    folder.mkdir()
    np.savez(folder / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    np.savez(folder / "b1.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)

    def remove_the_folder(estimate):
        for path in folder.iterdir():
            path.unlink()
        folder.rmdir()

    source = FolderSource(folder, poll_s=0.01, idle_timeout_s=30)
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(
        source, on_estimate=remove_the_folder)
    assert summary["valid"] == 1 and "can no longer be read" in summary["source_error"]


def test_the_command_line_says_so_and_exits_1_when_the_folder_vanishes(stream_study, tmp_path,
                                                                        capsys):
    study_dir, _, _ = stream_study
    folder = tmp_path / "incoming"
    folder.mkdir()
    timer = threading.Timer(1.5, folder.rmdir)
    timer.start()
    try:
        code, _, err = run_main(capsys, "stream", "--model", study_dir, "--source",
                                f"folder:{folder}", "--idle-timeout", "30")
    finally:
        timer.cancel()
    assert_one_line_error(code, err, 1, "the watched folder can no longer be read")
    assert '"summary"' in err


def test_a_symlink_loop_and_a_file_gone_before_its_stat_are_passed_over(tmp_path):
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    (tmp_path / "loop.npy").symlink_to(tmp_path / "loop.npy")
    np.savez(tmp_path / "b1.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.5)
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(source)
    assert (summary["valid"], summary["references"], summary["source_error"]) == (1, 1, None)


def test_a_name_replaced_by_new_volumes_is_read_each_time(tmp_path):
    """A writer that replaces latest.npz for every volume loses none of them."""
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=1.0)
    got = []

    def write_next(estimate_or_none=None):
        k = len(got) + 1
        if k <= 3:
            np.savez(tmp_path / ".next.npz", volume=np.full(SHAPE, 0.01 * k, np.float32),
                     t=float(k))
            os.replace(tmp_path / ".next.npz", tmp_path / "latest.npz")

    engine = StreamEngine(_Model(), KalmanForceSmoother())
    write_next()
    summary = engine.run(source, on_estimate=lambda e: (got.append(e["t"]), write_next()))
    assert got == [1.0, 2.0, 3.0] and summary["rejected"] == 0


def test_a_file_read_while_still_written_is_not_counted_as_rejected(tmp_path):
    """Read too early it fails; once whole it is read, and the early failure no longer
    counts."""
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    np.savez(tmp_path / ".whole.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)
    whole = (tmp_path / ".whole.npz").read_bytes()
    (tmp_path / "b1.npz").write_bytes(whole[: len(whole) // 2])
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=1.0)
    seen_refused = []

    def complete_once_refused():
        deadline = time.monotonic() + 10
        while source.rejected == 0 and time.monotonic() < deadline:
            time.sleep(0.005)
        seen_refused.append(source.rejected)
        (tmp_path / "b1.npz").write_bytes(whole)

    writer = threading.Thread(target=complete_once_refused, daemon=True)
    writer.start()
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(source)
    writer.join(5)
    assert seen_refused == [1]
    assert (summary["valid"], summary["rejected"]) == (1, 0)


def test_a_tiny_idle_timeout_still_reads_the_files_already_there(tmp_path):
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    np.savez(tmp_path / "b1.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=1e-300)
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(source)
    assert (summary["references"], summary["valid"]) == (1, 1)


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


# -- a model folder carried to another machine or edited by hand ------------------------------
def _edited_study(study_dir, tmp_path, edit):
    import shutil

    copy = tmp_path / "study"
    shutil.copytree(study_dir, copy)
    path = copy / "models" / "flow_gp_kalman" / "pipeline.json"
    doc = json.loads(path.read_text())
    edit(doc["features"][0]["params"])
    path.write_text(json.dumps(doc))
    return copy


@pytest.mark.parametrize("edit, code, message", [
    (lambda p: p["flow_params"].update(iterations=-5), 2, "iterations"),
    (lambda p: p["flow_params"].update(levels=100), 2, "cannot estimate a volume of its grid"),
    (lambda p: p.update(flow_method="farneback"), 2, "unknown flow method 'farneback'"),
    (lambda p: p.update(device="cuda:7"), 0, None),           # computed on this machine's
    (lambda p: p.update(cache_dir="/nonexistent/cache"), 0, None),   # a cache left behind
])
def test_a_model_that_cannot_run_here_is_refused_before_the_stream(stream_study, tmp_path,
                                                                    capsys, edit, code,
                                                                    message):
    study_dir, data, sequence = stream_study
    edited = _edited_study(study_dir, tmp_path, edit)
    got, _, err = run_main(capsys, "stream", "--model", edited, "--source",
                           f"dataset:{data}:{sequence}", "--max-frames", "3", "--out",
                           tmp_path / "e.jsonl")
    if message is None:
        assert got == 0, err
        assert len((tmp_path / "e.jsonl").read_text().splitlines()) == 2
    else:
        assert_one_line_error(got, err, code, message)
        assert not (tmp_path / "e.jsonl").exists()


def test_sigterm_ends_a_stream_with_its_summary_and_its_recording(stream_study, tmp_path):
    import signal
    import subprocess
    import sys

    from fault_checks import ROOT

    study_dir, _, _ = stream_study
    folder = tmp_path / "incoming"
    folder.mkdir()
    out = tmp_path / "e.jsonl"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT),
                                                        os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "hybridforce", "stream", "--model",
                             str(study_dir), "--source", f"folder:{folder}", "--out",
                             str(out)], env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not out.exists() and time.monotonic() < deadline:   # the sink is open
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err and '"summary"' in err
    assert err.strip().splitlines()[-1].startswith("error: terminated by SIGTERM")


@pytest.mark.network
def test_the_display_refuses_a_frame_number_that_is_not_one():
    import http.client

    from hybridforce.stream.display import ForceDisplay

    display = ForceDisplay("127.0.0.1", 0).start()
    try:
        for query, status in [("9" * 5000, 400), ("abc", 400), ("--1", 400),
                              ("%C2%B2", 400), ("%D9%A3", 400), ("12", 404), ("-3", 404)]:
            conn = http.client.HTTPConnection(*display.address, timeout=10)
            conn.request("GET", f"/image/enface.png?frame={query}")
            assert conn.getresponse().status == status, query
            conn.close()
    finally:
        display.close()


@pytest.mark.network
@pytest.mark.parametrize("metadata", [{"force_N": "[" * 100000},
                                      {"force_N": "[" + "9" * 400 + ", 0, 0]"}])
def test_igtl_metadata_that_breaks_the_parser_is_rejected_and_counted(metadata):
    from hybridforce.stream.igtl import IgtlSource
    from hybridforce.stream.igtl.image import image_message

    source = IgtlSource("127.0.0.1", 0, message_timeout_s=5.0).start()
    try:
        message = image_message(np.zeros((4, 4, 4), np.float32), (0.04, 0.1, 0.1), t=1.0)
        message.header_version = 2
        message.metadata = dict(metadata)
        with socket.create_connection(source.address) as s:
            s.sendall(message.pack())
            s.settimeout(5)
            assert s.recv(1) == b""                      # closed by the source
        assert source.rejected == 1
    finally:
        source.close()


def test_a_model_folder_mixing_two_pipelines_is_refused_when_loaded(stream_study, tmp_path):
    """Another pipeline's estimator (fitted on other features) copied into the folder."""
    import shutil

    from hybridforce.errors import InputError
    from hybridforce.estimators import LinearForceEstimator, save_estimator
    from hybridforce.results import load_pipeline

    study_dir, _, _ = stream_study
    copy = tmp_path / "study"
    shutil.copytree(study_dir, copy)
    rng = np.random.default_rng(0)
    other = LinearForceEstimator().fit(rng.normal(size=(20, 80)), rng.normal(size=(20, 3)))
    estimator_dir = copy / "models" / "flow_gp_kalman" / "estimator"
    shutil.rmtree(estimator_dir)
    save_estimator(other, estimator_dir)
    with pytest.raises(InputError, match="fitted on 80 features but pipeline.json describes"):
        load_pipeline(copy)


# -- second round: time stamps, absurd truths, failing sinks, the display's queries -----------
def test_igtl_estimates_of_a_clock_in_milliseconds_are_still_sent():
    """An OpenIGTLink header holds seconds as a uint32: a time beyond it is stamped now."""
    from hybridforce.stream.igtl.sink import estimate_messages

    before = time.time()
    for t in (1.7e12, 1e300, 2.0 ** 32):
        packed = estimate_messages({"t": t, "frame": 1, "force_N": [0.0, 0.0, 0.01],
                                    "valid": True})
        seconds = struct.unpack(">I", packed[34:38])[0]
        assert before - 1 <= seconds <= time.time() + 1, t


def test_an_absurd_true_force_is_left_out_of_the_accuracy_and_the_summary_prints():
    from hybridforce.stream.summary import StreamSummary, format_summary

    summary = StreamSummary()
    for k, truth in enumerate([[0.0, 0.0, 0.01], [1e307, 0.0, 0.0], [0.0, 0.0, 0.02]]):
        summary.add({"t": 0.1 * k, "frame": k, "valid": True, "latency_ms": 1.0,
                     "force_N": [0.0, 0.0, 0.015], "std_N": [0.01] * 3,
                     "raw_force_N": [0.0, 0.0, 0.015], "raw_std_N": [0.01] * 3,
                     "true_force_N": truth})
    out = summary.as_dict()
    assert out["n_truth"] == 2 and out["mae_raw_mN"] == pytest.approx(5.0 / 3)
    assert "MAE raw 1.67 mN" in format_summary(out)


class _FullDisk:
    def __init__(self, after: int):
        self.after, self.written = after, 0

    def write(self, estimate):
        if self.written >= self.after:
            raise OSError(28, "No space left on device")
        self.written += 1

    def close(self):
        pass


def test_a_sink_that_fails_ends_the_stream_with_its_summary():
    frames = [_frame(0.0, 0, reference=True)] + [_frame(0.1 * k, k, value=0.01)
                                                 for k in range(1, 6)]
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(frames, _FullDisk(after=2))
    assert summary["valid"] == 3 and "No space left on device" in summary["sink_error"]


class _FullDiskFile(io.StringIO):
    """A recording file on a disk that has just filled up."""

    def write(self, text):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_the_command_line_keeps_the_summary_when_the_disk_is_full(stream_study, tmp_path,
                                                                  capsys, monkeypatch):
    from hybridforce.stream import sinks

    study_dir, data, sequence = stream_study
    monkeypatch.setattr(sinks, "open_in_place", lambda path, newline=None: _FullDiskFile())
    code, _, err = run_main(capsys, "stream", "--model", study_dir, "--source",
                            f"dataset:{data}:{sequence}", "--max-frames", "4", "--out",
                            tmp_path / "full.jsonl")
    assert_one_line_error(code, err, 1, r"the estimates could not be written \(No space left")
    assert '"summary"' in err


def test_an_existing_recording_is_refused_before_the_source_is_bound(stream_study, tmp_path,
                                                                     capsys):
    study_dir, _, _ = stream_study
    (tmp_path / "e.jsonl").write_text("kept\n")
    with socket.create_server(("127.0.0.1", 0)) as busy:      # binding would fail too
        port = busy.getsockname()[1]
        code, _, err = run_main(capsys, "stream", "--model", study_dir, "--source",
                                f"tcp:127.0.0.1:{port}", "--out", tmp_path / "e.jsonl")
    assert_one_line_error(code, err, 2, r"e\.jsonl: exists; use --force")
    assert (tmp_path / "e.jsonl").read_text() == "kept\n"


def test_a_fixed_rate_sink_that_never_takes_a_record_is_an_error():
    from hybridforce.stream.fixed_rate import FixedRatePublisher

    class Broken:
        def write(self, record):
            raise ValueError("cannot pack this")

    class Engine:
        def source_time(self, wall=None):
            return 1.0

        def forecast_at(self, t):
            return np.zeros(3), np.ones(3), 0.0

    publisher = FixedRatePublisher(Engine(), Broken(), 200.0).start()
    time.sleep(0.2)
    publisher.stop()
    assert publisher.sent == 0 and publisher.failed > 5
    assert "cannot pack this" in publisher.last_error


# -- review mends: links, empty leftovers, the display's wrapper, background jobs -------------
def test_a_linked_volume_in_a_watched_folder_is_read_once(tmp_path):
    store = tmp_path / "store"
    store.mkdir()
    watched = tmp_path / "watched"
    watched.mkdir()
    np.savez(store / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    np.savez(store / "b1.npz", volume=np.full(SHAPE, 0.01, np.float32), t=1.0)
    for name in ("a0.npz", "b1.npz"):
        (watched / name).symlink_to(store / name)
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(
        FolderSource(watched, poll_s=0.01, idle_timeout_s=0.5))
    assert (summary["references"], summary["valid"], summary["frames"]) == (1, 1, 2)


def test_an_empty_leftover_file_does_not_keep_a_folder_stream_from_idling(tmp_path):
    np.savez(tmp_path / "a0.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    (tmp_path / "crashed.npy").write_bytes(b"")
    started = time.monotonic()
    summary = StreamEngine(_Model(), KalmanForceSmoother()).run(
        FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.3))
    assert summary["references"] == 1 and time.monotonic() - started < 5


def test_the_display_wrapper_passes_the_source_error_on(tmp_path):
    from hybridforce.stream.display.tap import DisplayedSource

    class Display:
        def offer_frame(self, index, volume, spacing_mm):
            pass

    folder = tmp_path / "incoming"
    folder.mkdir()
    source = FolderSource(folder, poll_s=0.01, idle_timeout_s=30)
    folder.rmdir()
    wrapped = DisplayedSource(source, Display())
    assert list(wrapped) == [] and "can no longer be read" in wrapped.error


def test_a_background_job_that_ignores_ctrl_c_keeps_ignoring_it():
    import signal

    from hybridforce.interrupts import interrupted, recording_interrupts

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with recording_interrupts():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        assert not interrupted()
    finally:
        signal.signal(signal.SIGINT, previous)


def test_the_recording_goes_through_the_checks_of_every_writer(stream_study, tmp_path, capsys):
    """A link is replaced, never written through; a FIFO is refused (it would hang); the
    study folder being read and the data set being streamed are never written over."""
    study_dir, data, sequence = stream_study
    source = ["--source", f"dataset:{data}:{sequence}", "--max-frames", "3"]
    kept = tmp_path / "kept.h5"
    kept.write_bytes(b"a data set")
    link = tmp_path / "link.jsonl"
    link.symlink_to(kept)
    code, _, err = run_main(capsys, "stream", "--model", study_dir, *source, "--out", link,
                            "--force")
    assert code == 0, err
    assert kept.read_bytes() == b"a data set" and not link.is_symlink()
    assert link.read_text().count("\n") == 2                 # the estimates, in a new file

    fifo = tmp_path / "pipe.jsonl"
    os.mkfifo(fifo)
    started = time.monotonic()
    code, _, err = run_main(capsys, "stream", "--model", study_dir, *source, "--out", fifo,
                            "--force")
    assert_one_line_error(code, err, 2, r"pipe\.jsonl: is a named pipe")
    assert time.monotonic() - started < 30

    results = study_dir / "results.json"
    before = results.read_bytes()
    code, _, err = run_main(capsys, "stream", "--model", study_dir, *source, "--out",
                            results, "--force")
    assert_one_line_error(code, err, 2, r"results\.json: lies in the study folder whose model "
                          r"runs .*; write the recording elsewhere")
    assert results.read_bytes() == before
