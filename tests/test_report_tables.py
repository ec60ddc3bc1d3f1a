"""The report's tables: aggregation over repeats, best-of-column marks, ranking, failures."""

import json

import numpy as np
import pytest

from hybridforce.report import load_study_results
from hybridforce.report.tables import (
    PAPER_RESULTS,
    errors_table,
    failures,
    paper_table,
    results_table,
)


def _entry(name, repeat, mae, std, acc, time_s, status="done"):
    return {"name": name, "kind": "hybrid", "repeat": repeat, "seed": repeat, "status": status,
            "error": None if status == "done" else "ValueError: singular matrix\n  at fit",
            "train_time_s": time_s, "latency_ms_median": 1.0, "latency_ms_p95": 2.0,
            "metrics": {"test": {"mae_mN": mae, "mae_std_mN": std, "acc": acc, "rmae": 0.5,
                                 "r2": acc - 0.1, "mae_per_component_mN": [mae, mae, mae],
                                 "r_per_component": [acc, acc, acc],
                                 "magnitude_error_mN": mae, "angle_error_deg": 10.0,
                                 "rmse_mN": mae * 1.2},
                        "train": {"mae_mN": mae / 2, "mae_std_mN": std / 2}}
            if status == "done" else {}}


@pytest.fixture
def study(tmp_path):
    entries = [_entry("ridge", 0, 9.0, 3.0, 0.90, 0.5),
               _entry("gp", 0, 6.0, 2.0, 0.95, 2.0), _entry("gp", 1, 8.0, 2.5, 0.93, 3.0),
               _entry("cnn", 0, None, None, None, None, status="failed")]
    (tmp_path / "results.json").write_text(json.dumps(
        {"schema": "hybridforce.results", "schema_version": 1, "pipelines": entries}))
    return load_study_results(tmp_path)


def test_repeats_are_mean_and_sample_std_and_rows_ranked(study):
    table = results_table(study)
    assert [row[0] for row in table.rows] == ["gp", "ridge", "cnn"]
    column = table.header.index("Test MAE (mN)")
    assert table.rows[0][column] == f"7.00 ± {np.std([6.0, 8.0], ddof=1):.2f}"
    assert table.rows[1][column] == "9.00 ± 3.00"  # one run: std of its per-sample MAE
    assert table.rows[0][table.header.index("Runs")] == "2"
    assert table.rows[2][column] == "failed"


def test_best_of_each_column_is_marked(study):
    table = results_table(study)
    header = table.header
    assert (0, header.index("Test MAE (mN)")) in table.best  # lowest MAE: gp
    assert (0, header.index("aCC")) in table.best  # highest aCC: gp
    assert (1, header.index("Train time (s)")) in table.best  # fastest: ridge
    assert (1, header.index("Test MAE (mN)")) not in table.best
    assert not any(column == header.index("Train MAE (mN)") for _, column in table.best)
    assert all(row < 2 for row, _ in table.best)  # never the failed row
    errors = errors_table(study)
    assert (0, errors.header.index("MAE Fx (mN)")) in errors.best
    assert (1, errors.header.index("r Fx")) not in errors.best


def test_failures_are_listed_on_one_line(study):
    assert failures(study) == [("cnn", "ValueError: singular matrix at fit")]


def test_paper_table_holds_the_founding_numbers():
    table = paper_table()
    assert len(table.rows) == len(PAPER_RESULTS) == 7
    assert table.rows[0] == ["SIAMCNN", "phantom", "7.70 ± 4.3", "0.983"]
