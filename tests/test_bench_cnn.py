"""``hybridforce bench cnn`` records: names, metrics, units and the device field."""

import json

import pytest

from hybridforce.bench import run_benchmark
from hybridforce.estimators.nets import ARCHITECTURES, ForceResNet, count_parameters

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_cnn_benchmark_records_every_architecture_on_the_cpu():
    result = run_benchmark("cnn", sizes=[8], repeats=2, device="cpu")
    json.dumps(result)  # the CLI prints it as JSON
    records = result["records"]
    assert {r["name"] for r in records} == set(ARCHITECTURES)
    for name, arch in ARCHITECTURES.items():
        mine = {r["metric"]: r for r in records if r["name"] == name}
        assert set(mine) == {"params", "latency_ms_median", "latency_ms_p95",
                             "train_pairs_per_s"}
        assert all(r["device"] == "cpu" and r["size"] == 8 for r in mine.values())
        net = ForceResNet(arch.spatial_dims, arch.siamese)  # the paper layout is benchmarked
        assert mine["params"]["value"] == count_parameters(net)
        assert 0 < mine["latency_ms_median"]["value"] <= mine["latency_ms_p95"]["value"]
        assert mine["latency_ms_median"]["unit"] == "ms"
        assert mine["train_pairs_per_s"]["value"] > 0
