"""``hybridforce bench estimators`` records: names, metrics, units, and what they show."""

import pytest

from hybridforce.bench.estimators import run


@pytest.mark.slow
def test_benchmark_records_fit_latency_and_accuracy():
    result = run(samples=[200], repeats=1)
    records = {(r["name"], r["metric"]): r for r in result}
    assert set(records) == {(name, metric) for name in ("linear", "gp")
                            for metric in ("fit_s", "predict_ms_per_sample", "test_mae_mN")}
    assert all(r["size"] is None and r["n_train"] == 200 and r["n_features"] == 30
               for r in result)
    assert records["gp", "fit_s"]["unit"] == "s"
    assert records["gp", "predict_ms_per_sample"]["unit"] == "ms"
    assert all(r["value"] > 0 for r in result)
    # the synthetic force map is non-linear in 5 of 30 features: the GP must beat ridge
    assert records["gp", "test_mae_mN"]["value"] < 0.5 * records["linear", "test_mae_mN"]["value"]
