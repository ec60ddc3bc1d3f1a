"""``hybridforce bench cnn`` records: names, metrics, units and the device field."""

import json

import pytest
import torch

from hybridforce.bench import run_benchmark
from hybridforce.estimators.nets import ARCHITECTURES, ForceResNet, count_parameters, runtime

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_cnn_benchmark_records_every_architecture_on_the_cpu():
    result = run_benchmark("cnn", sizes=[8], repeats=2, device="cpu")
    json.dumps(result)  # the CLI prints it as JSON
    records = result["records"]
    assert {r["name"] for r in records} == set(ARCHITECTURES)
    cpu = torch.device("cpu")
    for name, arch in ARCHITECTURES.items():
        mine = [r for r in records if r["name"] == name]
        assert all(r["device"] == "cpu" and r["size"] == 8 for r in mine)
        one = {r["metric"]: r for r in mine if r["metric"] != "train_pairs_per_s"}
        assert set(one) == {"params", "latency_ms_median", "latency_ms_p95"}
        net = ForceResNet(arch.spatial_dims, arch.siamese)  # the paper layout is benchmarked
        assert one["params"]["value"] == count_parameters(net)
        assert 0 < one["latency_ms_median"]["value"] <= one["latency_ms_p95"]["value"]
        assert one["latency_ms_median"]["unit"] == "ms"
        # the float32 reference, then the path fit() takes where it differs
        training = [r for r in mine if r["metric"] == "train_pairs_per_s"]
        fit_precision = runtime.resolve_precision("auto", cpu, name)
        fit_layout = runtime.memory_format_name(runtime.training_memory_format(
            name, arch.spatial_dims, cpu, fit_precision))
        expected = [("float32", "contiguous")]
        if (fit_precision, fit_layout) != expected[0]:
            expected.append((fit_precision, fit_layout))
        assert [(r["precision"], r["memory_format"]) for r in training] == expected
        assert all(r["value"] > 0 and r["unit"] == "pairs/s" for r in training)
