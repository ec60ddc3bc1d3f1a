"""The PDF report of a finished study folder: pages, text, figures, tables, errors.

The report reads the study folder only, so the fixture writes a small but realistic one:
``results.json`` (schema v1) whose metrics are computed with ``force_metrics`` from seeded
predictions, the predictions files, and an example pair.
"""

import csv
import json
import re

import numpy as np
import pypdf
import pytest

from hybridforce.cli import main
from hybridforce.errors import InputError
from hybridforce.metrics import force_metrics
from hybridforce.report import build_report

N_TRAIN, N_VAL, N_TEST = 48, 8, 24
N_FEATURES = 12
FRAMES_PER_SEQUENCE = 20


def _write_predictions(folder, name, y_true, y_pred, split, **extra):
    path = folder / "predictions" / f"{name}.npz"
    path.parent.mkdir(exist_ok=True)
    np.savez(path, index=np.arange(len(y_true)), split=split, y_true=y_true, y_pred=y_pred,
             **extra)
    return f"predictions/{name}.npz"


def _metrics(y_true, y_pred, split):
    return {part: force_metrics(y_true[split == code], y_pred[split == code])
            for part, code in (("train", 0), ("val", 1), ("test", 2))}


def make_study_folder(folder, *, full=True, seed=0):
    """Write a finished-study folder; ``full`` adds repeats, a failed run, interpretability,
    a streaming pipeline and an example pair."""
    rng = np.random.default_rng(seed)
    n = N_TRAIN + N_VAL + N_TEST
    split = np.repeat([0, 1, 2], [N_TRAIN, N_VAL, N_TEST])
    y_true = np.column_stack([rng.normal(0, 0.02, n), rng.normal(0, 0.02, n),
                              rng.uniform(0.0, 0.15, n)])
    feature_names = [f"flow_u{axis}_ring{ring}" for axis in "zyx" for ring in range(4)]
    specs = [  # name, kind, noise (N), repeats, interpretability
        ("flow_ridge", "hybrid", 0.008, 1, "linear"),
        ("flow_gp", "hybrid", 0.005, 3 if full else 1, "gp"),
        ("flow_inversion", "hybrid", 0.010, 1, "inversion"),
        ("siamcnn", "cnn", 0.012, 1, None),
    ] if full else [("flow_ridge", "hybrid", 0.008, 1, None)]
    entries = []
    for name, kind, noise, repeats, interpretation in specs:
        for repeat in range(repeats):
            run_name = name if repeats == 1 else f"{name}-r{repeat}"
            y_pred = y_true + rng.normal(0, noise, y_true.shape) * (1 + 0.5 * (split == 2))[:, None]
            extra = {}
            if interpretation == "gp":
                extra["y_std"] = np.full_like(y_true, noise)
            if interpretation == "inversion":
                extra["y_inversion"] = 0.8 * y_true + rng.normal(0, 0.015, y_true.shape)
            info = {}
            if full and interpretation:
                info["feature_names"] = feature_names
            if interpretation in ("linear", "inversion"):
                info["linear_coef"] = rng.normal(0, 0.01, (3, N_FEATURES)).tolist()
            if interpretation == "gp":
                info["gp_length_scales"] = [rng.uniform(0.3, 30, N_FEATURES).tolist()]
            if interpretation == "inversion":
                info["inversion"] = {"youngs_modulus_kPa": 24.6, "poisson_ratio": 0.45}
            entries.append({
                "name": name, "kind": kind, "description": f"{name} test pipeline",
                "features": ["flow"] if kind == "hybrid" else [],
                "estimator": "ridge" if kind == "hybrid" else name, "smoother": None,
                "repeat": repeat, "seed": 10 + repeat, "status": "done", "error": None,
                "train_time_s": float(rng.uniform(0.05, 3.0) * (100 if kind == "cnn" else 1)),
                "latency_ms_median": float(rng.uniform(0.5, 20)),
                "latency_ms_p95": float(rng.uniform(20, 30)),
                "metrics": _metrics(y_true, y_pred, split),
                "predictions": _write_predictions(folder, run_name, y_true, y_pred, split,
                                                  **extra),
                "model": f"models/{run_name}",
                "interpretability": info or None,
            })
    if full:
        entries.append({"name": "diffcnn_minus", "kind": "cnn", "description": "",
                        "features": [], "estimator": "diffcnn_minus", "smoother": None,
                        "repeat": 0, "seed": 10, "status": "failed",
                        "error": "RuntimeError: out of memory", "metrics": {},
                        "predictions": None, "model": None})
        y_pred = y_true + rng.normal(0, 0.009, y_true.shape)
        y_smooth = y_true + rng.normal(0, 0.004, y_true.shape)
        sequence = np.arange(n) // FRAMES_PER_SEQUENCE
        time_s = (np.arange(n) % FRAMES_PER_SEQUENCE) * 0.1
        metrics = _metrics(y_true, y_pred, split)
        metrics["test_smoothed"] = force_metrics(y_true[split == 2], y_smooth[split == 2])
        metrics["test_smoothed"]["coverage_2sigma"] = float(
            np.mean(np.abs(y_smooth - y_true)[split == 2] <= 2 * 0.004))
        entries.append({
            "name": "flow_gp_kalman", "kind": "hybrid", "description": "streaming",
            "features": ["flow"], "estimator": "gaussian_process", "smoother": "kalman",
            "repeat": 0, "seed": 10, "status": "done", "error": None,
            "train_time_s": 1.5, "latency_ms_median": 12.5, "latency_ms_p95": 18.25,
            "metrics": metrics,
            "predictions": _write_predictions(
                folder, "flow_gp_kalman", y_true, y_pred, split, time_s=time_s,
                sequence=sequence, y_smooth=y_smooth,
                y_smooth_std=np.full_like(y_true, 0.004)),
            "model": "models/flow_gp_kalman"})
        _write_example_pair(folder, rng)
    results = {
        "schema": "hybridforce.results", "schema_version": 1,
        "study": {"name": "report-fixture", "description": "A small study to test the report.",
                  "config_file": "pipelines/fixture.yaml", "started": "2026-12-14T09:00:00Z",
                  "finished": "2026-12-14T09:05:00Z"},
        "dataset": {"source": "simulated:phantom", "path": "data/phantom.h5", "n_samples": n,
                    "n_references": 8, "n_subjects": 1, "shape": [16, 16, 16],
                    "spacing_mm": [0.0417, 0.156, 0.156],
                    "force_mean_mN": (y_true.mean(0) * 1e3).tolist(),
                    "force_std_mN": (y_true.std(0) * 1e3).tolist(),
                    "force_min_mN": (y_true.min(0) * 1e3).tolist(),
                    "force_max_mN": (y_true.max(0) * 1e3).tolist(),
                    "has_sequences": full, "label_noise_mae_mN": 2.345},
        "split": {"kind": "random", "ratios": [0.6, 0.1, 0.3], "seed": 0, "n_train": N_TRAIN,
                  "n_val": N_VAL, "n_test": N_TEST, "test_subjects": []},
        "environment": {"python": "3.11", "packages": {"numpy": np.__version__},
                        "cpu": "test CPU", "gpu": None},
        "pipelines": entries,
    }
    (folder / "results.json").write_text(json.dumps(results, indent=1))
    return results


def _write_example_pair(folder, rng):
    z = np.arange(16)[:, None, None]
    y, x = np.mgrid[0:16, 0:16]
    dent = 2.0 * np.exp(-((y - 8) ** 2 + (x - 8) ** 2) / 8.0)
    surface = 4.0
    reference = np.clip((z > surface + 0 * dent) * (0.8 * np.exp(-(z - surface) / 8.0)), 0, 1)
    deformed = np.clip((z > surface + dent) * (0.8 * np.exp(-(z - surface - dent) / 8.0)), 0, 1)
    flow = np.zeros((3, 16, 16, 16), np.float32)
    flow[0] = dent * np.exp(-np.maximum(z - surface, 0) / 6.0)
    np.savez(folder / "example_pair.npz",
             reference=(reference + rng.normal(0, 0.02, reference.shape)).astype(np.float32),
             deformed=(deformed + rng.normal(0, 0.02, deformed.shape)).astype(np.float32),
             flow=flow, spacing_mm=np.array([0.0417, 0.156, 0.156]),
             force_N=np.array([0.001, -0.002, 0.08]), force_pred_N=np.array([0.0, -0.001, 0.07]),
             pipeline=np.array("flow_gp"))


def _pages_text(pdf_path):
    return [page.extract_text() for page in pypdf.PdfReader(pdf_path).pages]


@pytest.fixture(scope="module")
def full_report(tmp_path_factory):
    folder = tmp_path_factory.mktemp("study")
    results = make_study_folder(folder, full=True)
    pdf = build_report(folder)
    return folder, results, pdf, _pages_text(pdf)


EXPECTED_FULL_PAGES = [
    "Data set", "Results", "Results per run", "Per-sample MAE and training time",
    "Best 2 pipelines", "Error per component", "Interpretability: flow_gp",
    "Interpretability: flow_ridge", "Interpretability: flow_inversion", "Example pair",
    "Streaming: flow_gp_kalman",
]


def test_pdf_has_the_expected_pages(full_report):
    folder, _, pdf, pages = full_report
    assert pdf == folder / "report.pdf"
    assert len(pages) == len(EXPECTED_FULL_PAGES)
    for expected in EXPECTED_FULL_PAGES:
        assert sum(expected in text for text in pages) >= 1, expected
    assert "Gessert et al. 2018, phantom/porcine data — other data" in pages[1]
    assert "7.70 ± 4.3" in pages[1]
    assert "label noise (MAE vs noise-free) mN" in pages[0] and "2.35" in pages[0]


def _fmt(value, digits):
    return f"{value:.{digits}f}"


def test_text_names_every_pipeline_and_its_metrics(full_report):
    _, results, _, pages = full_report
    text = "\n".join(pages)
    by_name = {}
    for entry in results["pipelines"]:
        assert entry["name"] in text
        by_name.setdefault(entry["name"], []).append(entry)
    assert "Failed: diffcnn_minus: RuntimeError: out of memory" in pages[1]
    for name, entries in by_name.items():
        done = [e for e in entries if e["status"] == "done"]
        for entry in done:  # every run's values, as printed (results or per-run page)
            test = entry["metrics"]["test"]
            for snippet in (f"{_fmt(test['mae_mN'], 2)} ± {_fmt(test['mae_std_mN'], 2)}",
                            _fmt(test["acc"], 3), _fmt(test["rmae"], 3), _fmt(test["r2"], 3),
                            _fmt(entry["train_time_s"], 2),
                            f"{_fmt(entry['latency_ms_median'], 2)} / "
                            f"{_fmt(entry['latency_ms_p95'], 2)}"):
                assert snippet in text, (name, snippet)
        if len(done) > 1:  # repeats: mean ± sample std over the runs on the results page
            mae = [e["metrics"]["test"]["mae_mN"] for e in done]
            acc = [e["metrics"]["test"]["acc"] for e in done]
            assert (f"{_fmt(np.mean(mae), 2)} ± {_fmt(np.std(mae, ddof=1), 2)}"
                    in pages[1])
            assert f"{_fmt(np.mean(acc), 3)} ± {_fmt(np.std(acc, ddof=1), 3)}" in pages[1]
    smoothed = by_name["flow_gp_kalman"][0]["metrics"]["test_smoothed"]["mae_mN"]
    assert f"smoothed {_fmt(smoothed, 2)} mN" in pages[-1]
    coverage = by_name["flow_gp_kalman"][0]["metrics"]["test_smoothed"]["coverage_2sigma"]
    assert f"±2σ band: {100 * coverage:.0f} %" in pages[-1]


def test_every_page_is_a_png_and_every_table_a_csv(full_report):
    folder, results, _, pages = full_report
    pngs = sorted((folder / "report").glob("fig_*.png"))
    assert len(pngs) == len(pages)
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)
    with (folder / "report" / "table_results.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    names = {e["name"] for e in results["pipelines"]}
    smoothed = {f"{e['name']} (smoothed)" for e in results["pipelines"]
                if e["metrics"].get("test_smoothed")}
    assert {row["Pipeline"] for row in rows} == names | smoothed
    ridge = next(e for e in results["pipelines"] if e["name"] == "flow_ridge")
    row = next(r for r in rows if r["Pipeline"] == "flow_ridge")
    assert row["R²"] == _fmt(ridge["metrics"]["test"]["r2"], 3)
    # best first: the rows are sorted by test MAE
    maes = [float(re.match(r"[\d.]+", r["Test MAE (mN)"]).group()) for r in rows
            if not r["Test MAE (mN)"].startswith("failed")
            and not r["Pipeline"].endswith("(smoothed)")]
    assert maes == sorted(maes)
    for name in ("errors", "paper_gessert2018", "results_per_run"):
        assert (folder / "report" / f"table_{name}.csv").is_file()


def test_pages_without_data_are_left_out(tmp_path, capsys):
    make_study_folder(tmp_path, full=False)
    assert main(["report", str(tmp_path)]) == 0  # the CLI builds the same report
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'report.pdf'}"
    pages = _pages_text(tmp_path / "report.pdf")
    assert len(pages) == 5
    text = "\n".join(pages)
    for absent in ("Results per run", "Interpretability", "Example pair", "Streaming"):
        assert absent not in text
    assert "Best 1 pipeline" in text


def test_missing_results_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(InputError, match="results.json not found"):
        build_report(tmp_path)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "results.json" in err and err.count("\n") == 1


@pytest.mark.parametrize("change, message", [
    ({"schema_version": 4}, "schema_version 4 is not supported"),
    ({"schema": "other.results"}, "schema 'other.results' is not 'hybridforce.results'"),
])
def test_other_schema_is_a_clear_error(tmp_path, change, message):
    (tmp_path / "results.json").write_text(json.dumps(
        {"schema": "hybridforce.results", "schema_version": 1, "pipelines": [], **change}))
    with pytest.raises(InputError, match=message):
        build_report(tmp_path)


def test_results_that_are_not_json_are_a_clear_error(tmp_path):
    (tmp_path / "results.json").write_text("{\"schema\": \"hybridforce.results\",")
    with pytest.raises(InputError, match="results.json is not valid JSON"):
        build_report(tmp_path)


def test_an_unwritable_report_folder_is_a_clear_error(tmp_path):
    make_study_folder(tmp_path, full=False)
    (tmp_path / "report").write_text("")          # a file stands where the folder goes
    with pytest.raises(InputError, match=r"report: cannot write the report's figures"):
        build_report(tmp_path)


def test_a_file_given_as_the_study_folder_is_a_clear_error(tmp_path):
    (tmp_path / "results.json").write_text("{}")
    with pytest.raises(InputError, match=r"results\.json is a file, not a study folder"):
        build_report(tmp_path / "results.json")
