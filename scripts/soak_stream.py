"""Soak test of ``hybridforce stream`` on loopback: a good sender beside hostile ones.

Not part of the test suite (it runs for minutes). It

1. simulates a few ``sequence`` volumes at 64³ and fits a flow + GP + Kalman study on them
   (or reuses ``--model``);
2. starts ``hybridforce stream --source tcp:127.0.0.1:PORT --out FILE.jsonl`` as its own
   process;
3. sends the dataset's frames from one good client at the recording's volume rate for
   ``--duration`` seconds; for the second half, clients beside it send garbage, frames
   that announce 64 MiB, frames a byte per second, and open many idle connections;
4. samples the server's resident memory (``/proc/PID/status``) every second;

and prints one JSON object: the latency p50 / p95 of the good frames without and with the
bad clients and their ratio, the good frames sent and estimated (none may be lost), the
frames the server rejected, and the peak memory against the documented bound
(the memory before the bad clients plus :data:`hybridforce.limits.STREAM_BUFFER_BYTES`).

    python scripts/soak_stream.py --duration 600 --out reports/soak
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hybridforce.limits import STREAM_BUFFER_BYTES
from hybridforce.stream.protocol import MAGIC, encode_frame

STUDY = """name: soak
dataset:
  simulate: {{preset: sequence, n_pairs: 80, shape: [64, 64, 64], seed: 3}}
  cache_dir: {cache}
split: {{kind: sequence, ratios: [0.6, 0.2, 0.2], seed: 0}}
pipelines:
  - name: flow_gp_kalman
    features: [flow]
    estimator: gaussian_process
    smoother: kalman
report: {{enabled: false}}
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _model(out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    study = out / "soak.yaml"
    study.write_text(STUDY.format(cache=out / "cache"))
    subprocess.run([sys.executable, "-m", "hybridforce", "-q", "study", "run", str(study),
                    "--out", str(out / "study"), "--resume"], check=True)
    results = json.loads((out / "study" / "results.json").read_text())
    return out / "study", Path(results["dataset"]["path"])


def _connect(port: int) -> socket.socket:
    for _ in range(100):
        try:
            return socket.create_connection(("127.0.0.1", port), timeout=5)
        except OSError:
            time.sleep(0.1)
    raise RuntimeError("the stream never listened")


def _good_sender(port, ds, stop, sent):
    """The dataset's frames in time order at their recorded rate, over and over."""
    idx = np.argsort(ds.times_s)
    rate = 1.0 / float(np.median(np.diff(np.sort(ds.times_s[ds.sequences == 0]))))
    with _connect(port) as sock:
        sock.sendall(encode_frame(ds.reference(int(ds.reference_index[idx[0]])), 0.0,
                                  reference=True, spacing_mm=ds.spacing_mm))
        t, k = 0.0, 0
        while not stop.is_set():
            i = int(idx[k % len(idx)])
            t += 1.0 / rate
            sock.sendall(encode_frame(ds.deformed(i), t, spacing_mm=ds.spacing_mm))
            sent.append((t, time.perf_counter()))
            k += 1
            time.sleep(1.0 / rate)


def _frame_start(shape) -> bytes:
    """The first 4 KiB of a float32 frame of ``shape`` (its header announces the whole)."""
    small = encode_frame(np.zeros((4, 4, 4), np.float32), 0.0)
    header = small[8:8 + int.from_bytes(small[4:8], "big")].replace(
        b"[4, 4, 4]", str(list(shape)).encode())
    return (MAGIC + len(header).to_bytes(4, "big") + header + bytes(4096))[:4096]


def _bad_senders(port, stop):
    """Garbage, oversized announcements, slow bytes and idle connections, in a loop."""
    idle = []
    payloads = (b"GET / HTTP/1.1\r\n\r\n" * 50,                 # not the protocol
                MAGIC + (2**31).to_bytes(4, "big"),                # a 2 GiB header
                _frame_start((512, 512, 512)),                    # 512 MiB: over the limit
                _frame_start((256, 256, 256)))                    # 64 MiB, then silence
    while not stop.is_set():
        for payload in payloads:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
                    s.sendall(payload)
            except OSError:
                pass
        try:
            slow = socket.create_connection(("127.0.0.1", port), timeout=2)
            for byte in encode_frame(np.zeros((8, 8, 8), np.float32), 0.0)[:20]:
                slow.send(bytes([byte]))
                time.sleep(0.05)
            slow.close()
        except OSError:
            pass
        if len(idle) < 20:
            try:
                idle.append(socket.create_connection(("127.0.0.1", port), timeout=2))
            except OSError:
                pass
        time.sleep(0.2)
    for s in idle:
        s.close()


def _latencies(path: Path, t_from: float, t_to: float) -> list[float]:
    out = []
    for line in path.read_text().splitlines():
        e = json.loads(line)
        if e["valid"] and t_from <= e["t"] < t_to and e["latency_ms"] is not None:
            out.append(e["latency_ms"])
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="seconds (default 600)")
    parser.add_argument("--out", default="reports/soak", help="working folder")
    args = parser.parse_args(argv)
    from hybridforce.data import load_dataset

    out = Path(args.out)
    model, data = _model(out)
    port = _free_port()
    record = out / "stream.jsonl"
    server = subprocess.Popen([sys.executable, "-m", "hybridforce", "-q", "stream",
                               "--model", str(model), "--source", f"tcp:127.0.0.1:{port}",
                               "--out", str(record), "--force", "--idle-timeout", "30",
                               # room for the frames that arrive while the first estimate
                               # warms up, so that only the bad clients could cost a frame
                               "--queue-size", "16"])
    stop_good, stop_bad = threading.Event(), threading.Event()
    sent: list[tuple[float, float]] = []
    memory: list[tuple[float, int]] = []
    with load_dataset(data) as ds:
        good = threading.Thread(target=_good_sender, args=(port, ds, stop_good, sent))
        good.start()
        started = time.perf_counter()
        bad = None
        while time.perf_counter() - started < args.duration:
            memory.append((time.perf_counter() - started, _rss_bytes(server.pid)))
            if bad is None and time.perf_counter() - started > args.duration / 2:
                t_bad = sent[-1][0] if sent else 0.0
                rss_before = max(m for _, m in memory)
                bad = threading.Thread(target=_bad_senders, args=(port, stop_bad))
                bad.start()
            time.sleep(1.0)
        stop_bad.set()
        stop_good.set()
        good.join()
        if bad is not None:
            bad.join()
    server.wait(timeout=120)
    quiet = _latencies(record, 5.0, t_bad)            # after the warm-up
    loud = _latencies(record, t_bad, float("inf"))
    estimated = sum(1 for line in record.read_text().splitlines() if json.loads(line)["valid"])
    peak = max(m for _, m in memory)
    report = {
        "duration_s": args.duration, "good_frames_sent": len(sent),
        "good_frames_estimated": estimated, "lost": len(sent) - estimated,
        "latency_ms_p50_quiet": float(np.percentile(quiet, 50)),
        "latency_ms_p95_quiet": float(np.percentile(quiet, 95)),
        "latency_ms_p50_with_bad_clients": float(np.percentile(loud, 50)),
        "latency_ms_p95_with_bad_clients": float(np.percentile(loud, 95)),
        "p95_ratio": float(np.percentile(loud, 95) / np.percentile(quiet, 95)),
        "rss_mib_before_bad_clients": rss_before / 2**20, "rss_mib_peak": peak / 2**20,
        "rss_bound_mib": (rss_before + STREAM_BUFFER_BYTES.value()) / 2**20,
        "server_exit": server.returncode,
    }
    print(json.dumps(report, indent=1))
    (out / "soak.json").write_text(json.dumps(report, indent=1))
    return 0 if report["lost"] == 0 and report["p95_ratio"] <= 1.5 else 1


if __name__ == "__main__":
    raise SystemExit(main())
