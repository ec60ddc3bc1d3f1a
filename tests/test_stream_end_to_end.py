"""End to end: a simulated sequence streamed through a fitted flow + GP + Kalman pipeline."""

import csv
import json

import numpy as np
import pytest

from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.errors import InputError
from hybridforce.stream import run_stream


@pytest.fixture
def study(stream_study):
    """The shared small study folder (``tests/conftest.py``), with one pipeline."""
    return stream_study


def test_cli_streams_a_simulated_sequence_to_csv(study, tmp_path, capsys):
    study_dir, data, sequence = study
    out = tmp_path / "estimates.csv"
    code = main(["stream", "--model", str(study_dir), "--source", f"dataset:{data}:{sequence}",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    summary = json.loads(err.strip().splitlines()[-1])["summary"]
    n = int((load_dataset(data).sequences == sequence).sum())
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == summary["estimates"] == summary["valid"] == n
    assert summary["references"] == 1 and summary["invalid"] == summary["dropped"] == 0
    assert summary["n_truth"] == n
    # the calibration the saved smoother carries (fitted on the out-of-fold estimates)
    calibration = summary["calibration"]
    assert len(calibration["model_error_std_N"]) == 3
    assert calibration["coverage_2sigma"] == pytest.approx(0.9545, abs=0.05)
    assert all(np.isfinite(float(r["force_N_z"])) for r in rows)
    assert summary["latency_ms_p50"] > 0
    # the smoother can only average the estimator's errors, not create new ones
    assert summary["mae_smoothed_mN"] <= 1.2 * summary["mae_raw_mN"]
    assert 0.5 <= summary["coverage_2sigma"] <= 1.0
    assert "MAE raw" in err and "latency ms" in err


def test_stream_from_a_folder_with_bad_frames(study, tmp_path):
    """Frames written to a watched folder while it runs, with NaN and out-of-order ones."""
    import threading
    import time

    study_dir, data, sequence = study
    ds = load_dataset(data)
    idx = np.flatnonzero(ds.sequences == sequence)[:6]
    folder = tmp_path / "incoming"
    folder.mkdir()
    result = {}
    thread = threading.Thread(target=lambda: result.update(run_stream(
        study_dir, source=f"folder:{folder}", out=str(tmp_path / "out.jsonl"),
        idle_timeout_s=3.0, queue_size=50)), daemon=True)
    thread.start()
    np.savez(folder / "f000.npz", volume=ds.reference(ds.reference_index[idx[0]]), t=0.0,
             reference=True)
    for k, i in enumerate(idx):
        volume = ds.deformed(i)
        t = float(ds.times_s[i])
        if k == 2:
            volume[0, 0, 0] = np.nan
        if k == 4:
            t = 0.0  # out of order
        np.savez(folder / f".f{k + 1:03d}.npz", volume=volume, t=t, force_N=ds.forces[i])
        (folder / f".f{k + 1:03d}.npz").rename(folder / f"f{k + 1:03d}.npz")
        time.sleep(0.05)
    thread.join(60)
    assert not thread.is_alive()
    lines = [json.loads(line) for line in open(tmp_path / "out.jsonl")]
    assert [e["valid"] for e in lines] == [True, True, False, True, False, True]
    assert result["invalid"] == 2 and result["references"] == 1


def test_cli_user_errors_are_one_line(tmp_path, capsys):
    assert main(["stream", "--model", str(tmp_path), "--source", "folder:."]) == 2
    assert "results.json not found" in capsys.readouterr().err


def test_cli_bad_source_spec(study, capsys):
    study_dir, _, _ = study
    assert main(["stream", "--model", str(study_dir), "--source", "udp:1.2.3.4:5"]) == 2
    assert "unknown source kind 'udp'" in capsys.readouterr().err


def test_dataset_source_replays_at_the_recorded_rate(study):
    import time

    from hybridforce.stream import DatasetSource

    _, data, sequence = study
    speed = 20.0
    source = DatasetSource(data, sequence, realtime=True, speed=speed)
    assert source.live
    t0 = time.perf_counter()
    frames = list(source)
    elapsed = time.perf_counter() - t0
    times = [f.t for f in frames if not f.reference]
    assert frames[0].reference and len(times) == len(source)
    assert elapsed >= (times[-1] - times[0]) / speed
    assert all(f.force_N is not None for f in frames if not f.reference)
    with pytest.raises(InputError, match="no sequence 999"):
        DatasetSource(data, 999)


def test_cli_refuses_a_dataset_of_another_voxel_spacing(study, tmp_path, capsys):
    """The pipeline's features are in mm: a data set of another spacing is a user error."""
    from hybridforce.data.container import DatasetWriter
    from hybridforce.results import load_pipeline

    study_dir, data, sequence = study
    ds = load_dataset(data)
    trained = tuple(ds.spacing_mm)
    assert load_pipeline(study_dir).contract.spacing_mm == pytest.approx(trained)
    idx = np.flatnonzero(ds.sequences == sequence)[:2]
    other = (2 * trained[0], trained[1], trained[2])
    path = tmp_path / "deeper.h5"
    with DatasetWriter(path, shape=ds.shape, spacing_mm=other, n_references=1,
                       n_samples=len(idx)) as writer:
        writer.write_reference(0, ds.reference(ds.reference_index[idx[0]]))
        for k, i in enumerate(idx):
            writer.write_sample(k, reference_index=0, deformed=ds.deformed(i),
                                force=ds.forces[i], sequence=0, time_s=float(ds.times_s[i]))
    out = tmp_path / "estimates.csv"
    code = main(["stream", "--model", str(study_dir), "--source", f"dataset:{path}",
                 "--out", str(out)])
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ")
    err = err[0]
    fmt = "(" + ", ".join(f"{v:.5g}" for v in other) + ") mm"
    assert f"voxel spacing {fmt}" in err
    assert "trained on (" + ", ".join(f"{v:.5g}" for v in trained) + ") mm" in err
    assert not out.exists()                                  # refused before any work
