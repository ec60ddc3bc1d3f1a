"""The live force display: buffers, images, the event stream, and the page in headless Chromium."""

import http.client
import json
import os
import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hybridforce.stream.display import (
    DisplayedSource,
    EstimateBuffer,
    ForceDisplay,
    FrameStore,
    attach_display,
    slim_estimate,
)
from hybridforce.stream.display.images import to_png, view_extent_mm, view_image
from hybridforce.stream.protocol import Frame


def _estimate(i, valid=True, t=None):
    return {"t": 0.25 * i if t is None else t, "frame": i,
            "force_N": [0.001 * i, -0.002, 0.05], "std_N": [0.003, 0.004, 0.005],
            "raw_force_N": [0.001 * i, -0.002, 0.05] if valid else None, "raw_std_N": None,
            "latency_ms": 10.0 + i, "valid": valid,
            "reason": None if valid else "volume holds NaN or inf"}


def _wait_for(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


# -- buffers -------------------------------------------------------------------------------
def test_estimate_buffer_numbers_windows_and_forgets():
    buffer = EstimateBuffer(maxlen=5)
    for i in range(8):
        buffer.append(slim_estimate(_estimate(i, valid=i != 6)))
    assert buffer.seq == 8 and buffer.n_invalid == 1
    items, seq = buffer.since(0)
    assert [e["frame"] for e in items] == [3, 4, 5, 6, 7] and seq == 8   # the oldest forgotten
    assert [e["frame"] for e in buffer.since(6)[0]] == [6, 7]
    assert [e["frame"] for e in buffer.since(0, limit=2)[0]] == [6, 7]
    # t = 0.25 i: within 0.5 s of the newest (1.75 s) are frames 5, 6, 7
    assert [e["frame"] for e in buffer.window(0.5)[0]] == [5, 6, 7]
    assert not buffer.wait(8, timeout=0.01)
    buffer.close()
    assert buffer.wait(8, timeout=0.01)


def test_slim_estimate_is_strict_json():
    slim = slim_estimate({**_estimate(1), "force_N": [float("nan"), 0.0, float("inf")],
                          "latency_ms": float("nan")})
    assert slim["force_N"] == [None, 0.0, None] and slim["latency_ms"] is None
    assert slim["true_force_N"] is None
    json.dumps(slim, allow_nan=False)


def test_frame_store_keeps_the_last_frames_by_reference():
    store = FrameStore(maxlen=2)
    volumes = [np.full((2, 2, 2), i, np.float32) for i in range(3)]
    for i, v in enumerate(volumes):
        store.put(i, v, (0.1, 0.2, 0.3))
    assert store.get(2)[1] is volumes[2]
    assert store.get(0)[0] == 2                    # forgotten: the newest instead
    assert store.get(1)[0] == 1 and store.get()[0] == 2


# -- images --------------------------------------------------------------------------------
def test_views_put_a_bright_voxel_where_the_axes_say():
    import cv2

    volume = np.zeros((8, 6, 10), np.float32)
    volume[5, 2, 7] = 1.0                          # z, y, x
    volume[3, 3, 1] = 0.5                          # on the middle B-scan (y = 6 // 2)
    enface = view_image(volume, "enface")
    assert enface.shape == (6, 10) and enface[2, 7] == 1.0 and enface[3, 1] == 0.5
    bscan = view_image(volume, "bscan")
    assert bscan.shape == (8, 10) and bscan[3, 1] == 0.5 and bscan.max() == 0.5
    png = to_png(enface)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    grey = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert grey.shape == (6, 10) and grey[2, 7] == 255 and grey[0, 0] == 0
    assert view_extent_mm("enface", volume.shape, (0.04, 0.15, 0.2)) == pytest.approx((0.9, 2.0))
    assert view_extent_mm("bscan", volume.shape, (0.04, 0.15, 0.2)) == pytest.approx((0.32, 2.0))
    with pytest.raises(ValueError, match="unknown view"):
        view_image(volume, "sagittal")


def test_displayed_source_passes_frames_on_and_keeps_their_volumes():
    class Source:
        live, spacing_mm, shape, rejected = True, (0.1, 0.2, 0.3), (2, 2, 2), 3

        def __iter__(self):
            return iter([Frame(np.zeros((2, 2, 2), np.float32), t=0.5, index=4)])

        def close(self):
            self.closed = True

    display = ForceDisplay()                       # not started: no socket needed
    source = Source()
    tapped = display.tap(source)
    assert isinstance(tapped, DisplayedSource)
    assert (tapped.live, tapped.spacing_mm, tapped.shape, tapped.rejected) == (
        True, (0.1, 0.2, 0.3), (2, 2, 2), 3)
    frames = list(tapped)
    assert [f.index for f in frames] == [4]
    index, volume, spacing = display.frames.get(4)
    assert volume is frames[0].volume and spacing == (0.1, 0.2, 0.3)
    tapped.close()
    assert source.closed


# -- the server ----------------------------------------------------------------------------
def _get(display, path, host=None):
    conn = http.client.HTTPConnection(*display.address, timeout=10)
    try:
        conn.request("GET", path, headers={"Host": host} if host else {})
        response = conn.getresponse()
        return response.status, response.getheader("Content-Type"), response.read()
    finally:
        conn.close()


def _events(display, first_update: threading.Event | None = None, timeout=10,
            before_hang_up=None):
    """Read the event stream until ``end``; returns [(name, data)]. ``first_update`` is set
    once the first update (the history) has arrived; ``before_hang_up(events)`` is called
    after ``end``, with the connection still open."""
    out = []
    with socket.create_connection(display.address, timeout=timeout) as s:
        host = f"127.0.0.1:{display.address[1]}"
        s.sendall(f"GET /events HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        data = b""
        while b"\r\n\r\n" not in data:                 # the response's headers
            data += s.recv(65536)
        data = data.split(b"\r\n\r\n", 1)[1]
        while not out or out[-1][0] != "end":
            while b"\n\n" in data:
                block, data = data.split(b"\n\n", 1)
                lines = dict(line.split(": ", 1) for line in block.decode().splitlines()
                             if ": " in line)
                if "event" in lines:
                    out.append((lines["event"], json.loads(lines["data"])))
                    if lines["event"] == "update" and first_update is not None:
                        first_update.set()
            if out and out[-1][0] == "end":
                break
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        if before_hang_up is not None:
            before_hang_up(out)
    return out


@pytest.mark.network
def test_server_serves_the_page_state_images_and_refuses_strangers():
    display = ForceDisplay("127.0.0.1", 0, stats=lambda: {"dropped": 2, "rejected": 1}).start()
    try:
        assert display.url == f"http://127.0.0.1:{display.address[1]}/"
        for path, kind, needle in [("/", "text/html", b'id="fx"'),
                                   ("/app.js", "text/javascript", b"EventSource"),
                                   ("/app.css", "text/css", b"--fx")]:
            status, content_type, body = _get(display, path)
            assert status == 200 and content_type.startswith(kind) and needle in body
        assert _get(display, "/../setup.cfg")[0] == 404
        assert _get(display, "/image/enface.png")[0] == 404        # no volume yet
        assert _get(display, "/", host="attacker.example:80")[0] == 421
        display.offer_frame(0, np.random.default_rng(0).random((4, 6, 8)), (0.04, 0.15, 0.2))
        display.push(_estimate(0))
        display.push(_estimate(1, valid=False))
        status, _, body = _get(display, "/state.json")
        state = json.loads(body)
        assert state["latest"] == slim_estimate(_estimate(1, valid=False))
        assert state["stats"] == {"estimates": 2, "invalid": 1, "clients": 0, "dropped": 2,
                                  "rejected": 1}
        assert state["image"]["frame"] == 0 and state["image"]["bscan_mm"] == pytest.approx(
            [0.16, 1.6])
        status, content_type, png = _get(display, "/image/bscan.png?frame=0")
        assert status == 200 and content_type == "image/png" and png[:4] == b"\x89PNG"
    finally:
        display.close()


@pytest.mark.network
def test_event_stream_sends_history_then_news_then_the_end():
    display = ForceDisplay("127.0.0.1", 0, window_s=1.0, update_hz=50).start()
    try:
        for i in range(10):                       # t = 0 .. 2.25 s: the last second is 5..9
            display.push(_estimate(i))
        got, history_sent = {}, threading.Event()
        reader = threading.Thread(target=lambda: got.update(
            events=_events(display, history_sent)), daemon=True)
        reader.start()
        assert history_sent.wait(10)
        for i in range(10, 13):
            display.push(_estimate(i))
        display.close()
        reader.join(10)
    finally:
        display.close()
    events = got["events"]
    assert events[0][0] == "config" and events[0][1]["window_s"] == 1.0
    assert events[-1][0] == "end" and events[-1][1]["stats"]["estimates"] == 13
    frames = [e["frame"] for name, data in events if name == "update"
              for e in data["estimates"]]
    assert frames == list(range(5, 13))
    assert display.clients == 0


@pytest.mark.network
def test_the_display_stays_up_until_the_page_has_its_last_images():
    """After ``end`` the page still fetches the last announced images: closing the display
    waits for the page to hang up (a browser fetched them from a server already shut down)."""
    display = ForceDisplay("127.0.0.1", 0, send_timeout_s=5.0).start()
    got, announced = {}, threading.Event()

    def fetch_last_images(events):
        announced.set()
        time.sleep(0.3)                             # close() is running meanwhile
        frame = [d["image"]["frame"] for name, d in events if name == "update" and d["image"]]
        got["frame"] = frame[-1]
        got["status"] = [_get(display, f"/image/{view}.png?frame={frame[-1]}")[0]
                         for view in ("enface", "bscan")]

    try:
        display.offer_frame(7, np.random.default_rng(1).random((4, 6, 8)), (0.04, 0.15, 0.2))
        display.push(_estimate(7))
        reader = threading.Thread(target=lambda: got.update(
            events=_events(display, before_hang_up=fetch_last_images)), daemon=True)
        reader.start()
        time.sleep(0.3)
        started = time.monotonic()
        display.close(linger_s=5.0)
        waited = time.monotonic() - started
        reader.join(10)
    finally:
        display.close()
    assert announced.is_set() and got["events"][-1][0] == "end"
    assert got["frame"] == 7 and got["status"] == [200, 200]
    assert 0.3 <= waited < 5.0                      # waited for the hang-up, not the timeout


@pytest.mark.network
def test_a_stalled_browser_is_dropped_and_the_engine_never_waits():
    display = ForceDisplay("127.0.0.1", 0, send_timeout_s=0.3, max_clients=1).start()
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        stalled.connect(display.address)
        stalled.sendall(f"GET /events HTTP/1.1\r\nHost: 127.0.0.1:{display.address[1]}"
                        "\r\n\r\n".encode())                      # and never reads
        assert _wait_for(lambda: display.clients == 1)
        assert _get(display, "/events")[0] == 503                  # max_clients
        # push until the stalled browser is dropped: by time, not by count, so that a fast
        # machine does not run out of pushes before the browser's buffers fill up
        pushed, deadline = 0, time.monotonic() + 30
        while display.dropped_clients == 0 and time.monotonic() < deadline:
            display.push(_estimate(pushed))                        # returns at once
            pushed += 1
        assert _wait_for(lambda: display.dropped_clients == 1 and display.clients == 0)
        assert display.buffer.seq == pushed
        # a browser that reads gets the newest estimates
        got = {}
        reader = threading.Thread(target=lambda: got.update(events=_events(display)),
                                  daemon=True)
        reader.start()
        assert _wait_for(lambda: display.clients == 1)
        display.close()
        reader.join(10)
        last = [data for name, data in got["events"] if name == "update"][-1]
        assert last["estimates"][-1]["frame"] == pushed - 1
    finally:
        stalled.close()
        display.close()


class _SlowVoxelModel:
    """Reads its force from the first three voxels, slowly (so a live source drops frames)."""

    def __init__(self):
        from hybridforce.pipeline import InputContract

        self.contract = InputContract(shape=(4, 4, 4), spacing_mm=(0.04, 0.15, 0.15))
        self.last_timings_ms = {}

    def prepare_reference(self, reference):
        pass

    def estimate(self, reference, deformed):
        time.sleep(0.02)
        return deformed.reshape(-1)[:3] - reference.reshape(-1)[:3], np.full(3, 0.01)


class _BurstSource:
    """A live source that delivers all its frames at once, the last with a NaN."""

    live, spacing_mm, shape, rejected = True, None, (4, 4, 4), 0

    def __iter__(self):
        yield Frame(np.zeros((4, 4, 4), np.float32), t=0.0, index=0, reference=True)
        for i in range(1, 31):
            volume = np.zeros((4, 4, 4), np.float32)
            volume.reshape(-1)[:3] = [0.0, 0.0, 0.01 * i]
            if i == 30:                      # the newest frame is never dropped
                volume[3, 3, 3] = np.nan
            yield Frame(volume, t=0.01 * i, index=i, received=time.perf_counter())

    def close(self):
        pass


@pytest.mark.network
def test_attached_display_counts_what_the_engine_counts():
    from hybridforce.stream import StreamEngine

    engine = StreamEngine(_SlowVoxelModel(), queue_size=2)
    display, tapped = attach_display(engine, _BurstSource(), 0)
    try:
        summary = engine.run(tapped, on_estimate=display.push)
        state = json.loads(_get(display, "/state.json")[2])
    finally:
        display.close()
    assert summary["dropped"] > 0 and summary["invalid"] == 1
    assert state["stats"]["dropped"] == summary["dropped"]
    assert state["stats"]["invalid"] == summary["invalid"]
    assert state["stats"]["estimates"] == summary["estimates"]
    assert state["latest"]["frame"] == 30
    assert state["image"]["frame"] == 30 and state["image"]["enface_mm"] == pytest.approx(
        [0.6, 0.6])


# -- the page in a real browser ------------------------------------------------------------
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """Headless Debian Chromium driven through its own chromedriver (nothing downloaded)."""
    # 'bash install.sh test' installs both; a missing browser is a broken install and fails,
    # unless a developer opts out explicitly
    opted_out = os.environ.get("HYBRIDFORCE_SKIP_BROWSER_TEST") == "1"
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        message = ("Chromium and chromedriver are not installed (Debian packages chromium "
                   "and chromium-driver; 'bash install.sh test' installs them; "
                   "HYBRIDFORCE_SKIP_BROWSER_TEST=1 skips this test)")
        if opted_out:
            pytest.skip(message)
        pytest.fail(message)
    try:
        from selenium import webdriver
    except ImportError:
        pytest.fail("selenium is not installed (the test extra: 'bash install.sh test')")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1400,1000",
                 f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()


class _OneFrameBroken:
    """A live source whose ``broken``-th deformed volume holds a NaN (an invalid frame)."""

    def __init__(self, source, broken: int):
        self.source, self.broken = source, broken
        self.live, self.spacing_mm, self.shape = source.live, source.spacing_mm, source.shape

    @property
    def rejected(self):
        return self.source.rejected

    def __iter__(self):
        deformed = 0
        for frame in self.source:
            if not frame.reference:
                if deformed == self.broken:
                    frame.volume = frame.volume.copy()
                    frame.volume[0, 0, 0] = np.nan
                deformed += 1
            yield frame

    def close(self):
        self.source.close()


def _shown(driver, element_id) -> str:
    return driver.find_element("id", element_id).text


def _page_values(driver) -> dict:
    ids = ["frame", "fx", "fy", "fz", "fmag", "fx-2sigma", "fy-2sigma", "fz-2sigma",
           "fmag-2sigma", "latency", "dropped", "invalid", "rejected", "estimates", "status"]
    return {i: _shown(driver, i) for i in ids}


@pytest.mark.network
@pytest.mark.slow
def test_page_shows_the_last_estimate_live(stream_study, browser, tmp_path):
    """A simulated sequence streamed with the display on: the page's numbers are the last
    estimate's (to the shown precision), its images load, and it looks like a display."""
    import cv2
    from selenium.webdriver.support.ui import WebDriverWait

    from hybridforce.results import load_pipeline
    from hybridforce.stream import DatasetSource, PipelineModel, StreamEngine

    study_dir, data, sequence = stream_study
    pipe = load_pipeline(study_dir)
    # a queue long enough that the broken frame is not dropped (the page's dropped count
    # against the engine's is checked where drops are certain, below)
    engine = StreamEngine(PipelineModel(pipe), pipe.smoother, queue_size=100)
    source = _OneFrameBroken(DatasetSource(data, sequence, realtime=True, speed=4.0), 3)
    display, tapped = attach_display(engine, source, 0, title=pipe.name)
    estimates = []
    try:
        browser.get(display.url)
        WebDriverWait(browser, 30).until(lambda d: _shown(d, "status") == "live")
        summary = engine.run(tapped, max_frames=25,
                             on_estimate=lambda e: (display.push(e), estimates.append(e)))
    finally:
        display.close()
    last = estimates[-1]
    WebDriverWait(browser, 30).until(lambda d: _shown(d, "status") == "stream ended")
    shown = _page_values(browser)
    assert shown["frame"] == str(last["frame"])
    force_mN = 1e3 * np.asarray(last["force_N"])
    std_mN = 1e3 * np.asarray(last["std_N"])
    magnitude = np.linalg.norm(force_mN)
    magnitude_std = np.sqrt(np.sum((force_mN / magnitude) ** 2 * std_mN ** 2))
    for key, value in [("fx", force_mN[0]), ("fy", force_mN[1]), ("fz", force_mN[2]),
                       ("fmag", magnitude), ("fx-2sigma", 2 * std_mN[0]),
                       ("fy-2sigma", 2 * std_mN[1]), ("fz-2sigma", 2 * std_mN[2]),
                       ("fmag-2sigma", 2 * magnitude_std)]:
        assert float(shown[key]) == pytest.approx(value, abs=0.005 + 1e-9), key
    assert float(shown["latency"]) == pytest.approx(last["latency_ms"], abs=0.05 + 1e-9)
    assert int(shown["estimates"]) == summary["estimates"] == len(estimates)
    assert int(shown["invalid"]) == summary["invalid"] == 1
    assert int(shown["dropped"]) == summary["dropped"]
    assert int(shown["rejected"]) == summary["rejected"] == 0
    # both images came from the server, one pixel per voxel of the 16³ grid
    for view, size in [("enface", (16, 16)), ("bscan", (16, 16))]:
        natural = browser.execute_script(
            f"const i = document.getElementById('{view}'); "
            "return [i.complete, i.naturalHeight, i.naturalWidth];")
        assert natural == [True, *size], view
        src = browser.execute_script(f"return document.getElementById('{view}').src;")
        assert src.endswith(f"/image/{view}.png?frame={last['frame']}")   # the same frame
    path = tmp_path / "display.png"
    assert browser.save_screenshot(str(path))
    png = path.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape[0] >= 600 and image.shape[1] >= 1000
    colours = np.unique(image.reshape(-1, 3) // 16, axis=0)
    assert len(colours) > 50 and image.std() > 10                # drawn, not blank


@pytest.mark.network
@pytest.mark.slow
def test_cli_serves_the_display_while_streaming(stream_study, tmp_path, capsys):
    from hybridforce.cli import main

    study_dir, data, sequence = stream_study
    code = main(["stream", "--model", str(study_dir), "--source", f"dataset:{data}:{sequence}",
                 "--out", str(tmp_path / "estimates.jsonl"), "--max-frames", "4", "--display"])
    err = capsys.readouterr().err
    assert code == 0, err
    summary = json.loads(err.strip().splitlines()[-1])["summary"]
    url = summary["display_url"]
    assert url.startswith("http://127.0.0.1:") and f"force display on {url}" in err
    assert summary["estimates"] == 3
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    with pytest.raises(OSError):                       # closed with the stream
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    with pytest.raises(SystemExit):
        main(["stream", "--model", str(study_dir), "--source", "folder:.", "--display",
              "70000"])
    assert "expected a port in 0..65535" in capsys.readouterr().err
