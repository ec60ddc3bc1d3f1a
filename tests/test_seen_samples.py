"""What a model saw of the samples ``predict`` and ``stream`` score, and their metrics apart."""

import json
import shutil

import numpy as np
import pytest
import yaml

from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.data.container import DatasetWriter
from hybridforce.metrics import force_metrics
from hybridforce.prediction import format_metrics, predict_dataset
from hybridforce.results import choose_run, load_study_results
from hybridforce.results.reader import StudyResults
from hybridforce.results.seen import (
    OTHER_DATASET,
    STUDY_DATASET,
    UNKNOWN_DATASET,
    SeenSamples,
    model_seen_samples,
    seen_samples,
    seen_statement,
)
from hybridforce.stream.summary import StreamSummary, format_summary

SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}


# -- the seen samples and their sentence ----------------------------------------------------
def test_codes_and_counts_of_the_seen_samples():
    seen = SeenSamples(STUDY_DATASET, train=np.array([0, 1, 2]), val=np.array([5]))
    np.testing.assert_array_equal(seen.codes([2, 5, 7, -1]), [0, 1, -1, -1])
    assert seen.counts([0, 5, 7, 8]) == {"dataset": "study", "n": 4, "n_train": 1,
                                         "n_val": 1, "n_unseen": 2}
    other = SeenSamples(OTHER_DATASET)
    assert other.counts([0, 1]) == {"dataset": "other", "n": 2, "n_train": 0, "n_val": 0,
                                    "n_unseen": 2}
    assert SeenSamples(UNKNOWN_DATASET).counts([0, 1]) == {"dataset": "unknown", "n": 2}
    assert not SeenSamples(UNKNOWN_DATASET).known


def test_the_statements():
    assert seen_statement({"dataset": "study", "n": 36, "n_train": 22, "n_val": 7}) == (
        "22 of the 36 labelled samples were in the model's training split and 7 in its "
        "validation split")
    assert seen_statement({"dataset": "study", "n": 7, "n_train": 0, "n_val": 0}) == (
        "none of the 7 labelled samples was in the model's training or validation split")
    assert seen_statement({"dataset": "other", "n": 4}, "frames") == (
        "none of the frames is from the model's data set")
    assert "may include training samples" in seen_statement({"dataset": "unknown", "n": 4})


# -- the stream summary -------------------------------------------------------------------------
def _summary(truth_dataset, truth_split):
    summary = StreamSummary()
    summary.truth_dataset, summary.truth_split = truth_dataset, truth_split
    rng = np.random.default_rng(0)
    for frame in range(1, 11):
        truth = rng.normal(0, 0.1, 3)
        error = 0.001 if frame <= 6 else 0.01      # frames 7..10 are off by 10 mN
        summary.add({"valid": True, "frame": frame, "latency_ms": 1.0,
                     "true_force_N": truth.tolist(), "raw_force_N": (truth + error).tolist(),
                     "raw_std_N": [0.01] * 3, "force_N": (truth + error).tolist(),
                     "std_N": [0.01] * 3})
    summary.wall_s = 1.0
    return summary.as_dict()


def test_the_summary_gives_the_unseen_frames_apart():
    # frames 1..4 were training samples, 5..6 validation ones, 7..10 neither
    out = _summary("study", lambda frames: np.select([frames <= 4, frames <= 6], [0, 1], -1))
    assert (out["n_truth"], out["n_truth_train"], out["n_truth_val"],
            out["n_truth_unseen"]) == (10, 4, 2, 4)
    assert out["mae_raw_mN_unseen"] == pytest.approx(10.0)
    assert out["mae_smoothed_mN_unseen"] == pytest.approx(10.0)
    assert out["mae_raw_mN"] == pytest.approx(4.6)
    assert out["coverage_2sigma_unseen"] == 1.0
    lines = format_summary(out).splitlines()
    assert lines[2] == ("4 of the 10 frames with ground truth were in the model's training "
                        "split and 2 in its validation split")
    assert lines[3].startswith("MAE raw 10.00 mN, smoothed 10.00 mN (ratio 1.00)")
    assert lines[3].endswith("over the 4 frames unseen in fitting")
    assert lines[4] == ("MAE of all 10 frames, including the 4 training and 2 validation "
                        "frames: raw 4.60 mN, smoothed 4.60 mN")


def test_a_summary_with_no_seen_frame_only_says_so():
    plain = format_summary(_summary(None, None)).splitlines()
    lines = format_summary(_summary("study", lambda frames: np.full(len(frames), -1)))
    assert lines.splitlines() == [*plain[:3], "none of the 10 frames with ground truth was in "
                                  "the model's training or validation split", *plain[3:]]
    other = _summary("other", lambda frames: np.full(len(frames), -1))
    assert other["mae_raw_mN_unseen"] == other["mae_raw_mN"]
    assert "none of the frames with ground truth is from the model's data set" in \
        format_summary(other)
    unknown = _summary("unknown", None)
    assert unknown["truth_dataset"] == "unknown" and "n_truth_train" not in unknown
    assert "may include training samples" in format_summary(unknown)


# -- predict on a study's data set and on another -------------------------------------------------
@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A finished 36-pair study with a fast surface + ridge pipeline: (folder, data set)."""
    tmp = tmp_path_factory.mktemp("seen")
    doc = {"name": "seen",
           "dataset": {"simulate": SIM, "cache_dir": str(tmp / "cache")},
           "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
           "pipelines": [{"name": "surface_ridge", "features": ["surface"],
                          "estimator": "ridge"}],
           "metrics": {"latency_pairs": 2},
           "executor": {"kind": "local", "workers": 1}, "report": {"enabled": False}}
    path = tmp / "seen.yaml"
    path.write_text(yaml.safe_dump(doc))
    out = tmp / "out"
    assert main(["study", "run", str(path), "--out", str(out)]) == 0
    return out, json.loads((out / "results.json").read_text())["dataset"]["path"]


@pytest.mark.slow
def test_the_seen_samples_of_the_study_data_set_are_its_splits(study, tmp_path):
    out, dataset = study
    results = load_study_results(out)
    run = choose_run(results)
    copy = tmp_path / "copy.h5"
    shutil.copy(dataset, copy)
    with load_dataset(dataset) as ds, load_dataset(copy) as same:
        seen = seen_samples(results, run, ds)
        assert seen.dataset == STUDY_DATASET
        assert len(seen.train) == results.split.get("n_train")
        assert len(seen.val) == results.split.get("n_val")
        copied = model_seen_samples(out, None, same)     # a copy keeps the content
        assert copied.dataset == STUDY_DATASET
        np.testing.assert_array_equal(copied.train, seen.train)
        np.testing.assert_array_equal(copied.val, seen.val)
        unrecorded = StudyResults(out, {**results.results, "dataset": {}}, results.runs)
        assert seen_samples(unrecorded, run, ds).dataset == UNKNOWN_DATASET


@pytest.mark.slow
def test_predict_gives_the_metrics_of_the_unseen_samples_first(study, tmp_path, capsys):
    out, dataset = study
    results = load_study_results(out)
    split, test = results.split, choose_run(results).metric
    n_train, n_val, n_test = (split.get(k) for k in ("n_train", "n_val", "n_test"))
    assert main(["predict", dataset, "--model", str(out), "-o", str(tmp_path / "p.csv")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1] == (f"{n_train} of the 36 labelled samples were in the model's training "
                        f"split and {n_val} in its validation split; the metrics of the "
                        f"{n_test} others:")
    # on the study's data set the unseen samples are its test split: the study's test MAE
    assert lines[2].startswith(f"metrics: n {n_test}, mae_mN {test('test', 'mae_mN'):.4g}, ")
    assert lines[3].startswith(f"metrics of all 36, including the {n_train} training and "
                               f"{n_val} validation samples: n 36, mae_mN ")
    result = predict_dataset(out, dataset)
    assert result["seen"] == {"dataset": "study", "n": 36, "n_train": n_train,
                              "n_val": n_val, "n_unseen": n_test}
    assert result["metrics_unseen"]["mae_mN"] == pytest.approx(test("test", "mae_mN"),
                                                               abs=1e-3)
    assert result["metrics_unseen"]["n"] == n_test


@pytest.mark.slow
def test_predict_on_test_samples_only_says_none_was_seen(study):
    out, dataset = study
    with np.load(out / "predictions" / "surface_ridge.npz") as z:
        test = z["index"][z["split"] == 2]
    result = predict_dataset(out, dataset, indices=test)
    lines = format_metrics(result)
    assert lines[0].startswith(f"metrics: n {len(test)}, mae_mN ")
    assert lines[1:] == [f"none of the {len(test)} labelled samples was in the model's "
                         "training or validation split"]
    assert result["metrics_unseen"] == result["metrics"]


@pytest.mark.slow
def test_predict_on_another_data_set_says_none_is_from_the_model_s(study, tmp_path, capsys):
    out, dataset = study
    other = tmp_path / "other.h5"
    with load_dataset(dataset) as ds:
        with DatasetWriter(other, shape=tuple(ds.shape), spacing_mm=tuple(ds.spacing_mm),
                           n_references=1, n_samples=4) as w:      # a new file: a new uid
            w.write_reference(0, ds.reference(0))
            for i in range(4):
                w.write_sample(i, reference_index=0, deformed=ds.deformed(i),
                               force=ds.forces[i])
    assert main(["predict", str(other), "--model", str(out), "-o",
                 str(tmp_path / "p.csv")]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("metrics: n 4, mae_mN ")
    assert lines[2:] == ["none of the labelled samples is from the model's data set"]


# -- stream a sequence of the study's data set --------------------------------------------------
def _stream_study_copy(stream_study, tmp_path, *, fingerprint=None, test_samples=()):
    """The shared stream study (``tests/conftest.py``) with its data set's fingerprint
    recorded and its fitting samples marked as training ones (but ``test_samples``)."""
    study_dir, data, sequence = stream_study
    copy = tmp_path / "study"
    shutil.copytree(study_dir, copy)
    results = json.loads((copy / "results.json").read_text())
    with load_dataset(data) as ds:
        results["dataset"].update(fingerprint=fingerprint or ds.fingerprint, path=str(data))
    (copy / "results.json").write_text(json.dumps(results))
    path = copy / "predictions" / "flow_gp_kalman.npz"
    with np.load(path) as z:
        arrays = dict(z)
    arrays["split"] = np.where(np.isin(arrays["index"], test_samples), 2, 0)
    np.savez(path, **arrays)
    return copy


def _stream(study_dir, data, sequence, out, capsys):
    assert main(["stream", "--model", str(study_dir), "--source",
                 f"dataset:{data}:{sequence}", "--out", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    return json.loads(err[-1])["summary"], err


@pytest.mark.slow
def test_streaming_a_training_sequence_gives_the_unseen_frames_apart(stream_study, tmp_path,
                                                                     capsys):
    _, data, held_out = stream_study
    with load_dataset(data) as ds:
        fit_ids = sorted({int(s) for s in ds.sequences[ds.sequences >= 0]} - {held_out})
        sequence = fit_ids[0]
        samples = np.flatnonzero(ds.sequences == sequence)
        unseen = samples[np.argsort(ds.times_s[samples])][-5:]   # its last 5 frames
        times = {float(ds.times_s[i]) for i in unseen}
    study_dir = _stream_study_copy(stream_study, tmp_path, test_samples=unseen)
    out = tmp_path / "estimates.jsonl"
    summary, err = _stream(study_dir, data, sequence, out, capsys)
    n = len(samples)
    assert (summary["truth_dataset"], summary["n_truth"], summary["n_truth_train"],
            summary["n_truth_val"], summary["n_truth_unseen"]) == ("study", n, n - 5, 0, 5)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    rows = [r for r in rows if r["t"] in times]
    truth = np.array([r["true_force_N"] for r in rows])
    assert summary["mae_raw_mN_unseen"] == pytest.approx(force_metrics(
        truth, np.array([r["raw_force_N"] for r in rows]))["mae_mN"])
    assert summary["mae_smoothed_mN_unseen"] == pytest.approx(force_metrics(
        truth, np.array([r["force_N"] for r in rows]))["mae_mN"])
    assert (f"{n - 5} of the {n} frames with ground truth were in the model's training split "
            "and 0 in its validation split") in err
    assert any(line.startswith("MAE raw ") and line.endswith("over the 5 frames unseen in "
                                                              "fitting") for line in err)
    assert any(line.startswith(f"MAE of all {n} frames, including the {n - 5} training "
                               "frames: raw ") for line in err)


@pytest.mark.slow
def test_streaming_unseen_or_other_frames_only_says_so(stream_study, tmp_path, capsys):
    _, data, held_out = stream_study
    study_dir = _stream_study_copy(stream_study, tmp_path / "same")
    summary, err = _stream(study_dir, data, held_out, tmp_path / "a.jsonl", capsys)
    n = summary["n_truth"]
    assert (summary["n_truth_train"], summary["n_truth_val"], summary["n_truth_unseen"]) == \
        (0, 0, n)
    assert summary["mae_raw_mN_unseen"] == summary["mae_raw_mN"]
    assert (f"none of the {n} frames with ground truth was in the model's training or "
            "validation split") in err
    other = _stream_study_copy(stream_study, tmp_path / "other", fingerprint="another-120")
    summary, err = _stream(other, data, held_out, tmp_path / "b.jsonl", capsys)
    assert summary["truth_dataset"] == "other" and summary["n_truth_unseen"] == n
    assert "none of the frames with ground truth is from the model's data set" in err
