"""Fault family: study YAMLs that are well-formed but ask for values that cannot run — names
that are folders, parameters outside physics or outside the machine, seeds and repeats
without bounds. Each is refused by ``study validate`` (and so by ``study run``) in one line
of its problem block, before any work; a case is one line.
"""

from __future__ import annotations

import re

import pytest
import torch
from fault_checks import run_main

from hybridforce.environment import available_cpus
from hybridforce.study.validation import validate_study_file

HEAD = "name: s\ndataset: {path: d.h5}\n"


def _study(pipeline: str = "{name: p, features: [flow], estimator: ridge}", extra: str = "",
           head: str = HEAD) -> str:
    return f"{head}pipelines:\n  - {pipeline}\n{extra}"


def _cnn(params: str) -> str:
    return _study("{name: c, cnn: {architecture: siamcnn, " + params + "}}")


CASES = [
    ("pipeline_named_dot", _study("{name: '.', features: [flow], estimator: ridge}"),
     r"pipelines\[0\]\.name.*should match pattern"),
    ("pipeline_named_dotdot", _study("{name: '..', features: [flow], estimator: ridge}"),
     r"should match pattern"),
    ("pipeline_name_too_long", _study("{name: " + "p" * 300 + ", features: [flow], "
                                      "estimator: ridge}"), r"should match pattern"),
    ("study_named_dotdot", _study(head="name: '..'\ndataset: {path: d.h5}\n"),
     r"name.*should match pattern"),
    ("hidden_pipeline_name", _study("{name: .p, features: [flow], estimator: ridge}"),
     r"should match pattern"),
    ("flow_device_unknown", _study("{name: p, features: [{flow: {device: nope}}], "
                                   "estimator: ridge}"), r"device 'nope'"),
    ("flow_cache_dir_inside_a_file", _study("{name: p, features: [{flow: {cache_dir: "
                                            "d.h5/cache}}], estimator: ridge}"),
     r"cache_dir 'd.h5/cache'.*d\.h5 is not a writable folder"),
    ("inversion_modulus_zero", _study("{name: p, features: [{inversion: {modulus_pa: 0}}], "
                                      "estimator: ridge}"),
     r"'modulus_pa' must be a finite number in \(0, 1e\+12\]"),
    ("inversion_poisson_nan", _study("{name: p, features: [{inversion: {poisson: .nan}}], "
                                     "estimator: ridge}"), r"'poisson' must be a finite number"),
    ("inversion_poisson_above_half", _study("{name: p, features: [{inversion: {poisson: 0.7}}"
                                            "], estimator: ridge}"), r"'poisson'.*\[0, 0.5\]"),
    ("surface_threshold_nan", _study("{name: p, features: [{surface: {moved_threshold_vox: "
                                     ".nan}}], estimator: ridge}"), r"'moved_threshold_vox'"),
    ("negative_exclusion_radius", _study("{name: p, features: [{surface: "
                                         "{exclusion_radius_mm: -1}}], estimator: ridge}"),
     r"'exclusion_radius_mm'"),
    ("unknown_icp_kernel", _study("{name: p, features: [{surface: {kernel: l2}}], "
                                  "estimator: ridge}"), r"unknown ICP kernel 'l2'"),
    ("unknown_flow_method", _study("{name: p, features: [{flow: {flow_method: farneback}}], "
                                   "estimator: ridge}"), r"unknown flow method 'farneback'"),
    ("negative_split_seed", _study(extra="split: {seed: -5}\n"),
     r"split\.seed.*greater than or equal to 0"),
    ("negative_seed", _study(extra="seeds: [-1]\n"), r"greater than or equal to 0"),
    ("repeated_seed", _study(extra="seeds: [0, 0]\n"), r"seeds must be distinct"),
    ("a_billion_repeats", _study(extra="repeats: 1000000000\n"),
     r"repeats.*less than or equal to 1000"),
    ("gp_bounds_reversed", _study("{name: p, features: [flow], estimator: {gaussian_process: "
                                  "{length_scale_bounds: [1000, 0.01]}}}"),
     r"length_scale_bounds must be two numbers 0 < low < high"),
    ("estimator_feature_names", _study("{name: p, features: [flow], estimator: {ridge: "
                                       "{feature_names: [a]}}}"),
     r"parameter 'feature_names' is set by the study"),
    ("n_pairs_true", _study(head="name: s\ndataset: {simulate: {n_pairs: true}}\n"),
     r"n_pairs: expected a whole number, got true"),
    ("repeats_false", _study(extra="repeats: false\n"), r"expected a whole number, got false"),
    ("infinite_coverage_sigma", _study(extra="metrics: {coverage_sigma: .inf}\n"),
     r"coverage_sigma.*finite number"),
    ("scheduler_without_dask", _study(extra="executor: {kind: local, scheduler: "
                                             "'tcp://10.0.0.5:8786'}\n"),
     r"a scheduler needs kind: dask"),
    ("ridge_alpha_true", _study("{name: p, features: [flow], estimator: {ridge: {alpha: "
                                "true}}}"),
     r"parameter 'alpha' is a number \(default 1.0\), got true"),
    ("cnn_learning_rate_false", _cnn("learning_rate: false"), r"'learning_rate' is a number"),
    ("cnn_concat_after_beyond_blocks", _cnn("concat_after: 50"), r"'concat_after'"),
    ("cnn_device_unknown", _cnn("device: nope"), r"device 'nope'"),
    ("cnn_huge_width", _cnn("width: 100000"), r"weights \(at most 1e\+08"),
    ("cnn_hundred_blocks", _cnn("n_blocks: 100, concat_after: 5"), r"weights \(at most 1e\+08"),
    ("cnn_huge_input_shape", _cnn("input_shape: [1000, 1000, 1000]"),
     r"input_shape \(1000, 1000, 1000\): 1,000,000,000 voxels exceeds the limit"),
    ("train_sizes_true", _study(extra="train_sizes: [true, 10]\n"),
     r"train_sizes must be numbers of training pairs or 'all', got \['true', 10\]"),
    ("cnn_input_shape_beyond_the_grid",
     _study("{name: c, cnn: {architecture: siamcnn, input_shape: [32, 16, 16]}}",
            head="name: s\ndataset: {simulate: {preset: phantom, shape: [16, 16, 16]}}\n"),
     r"input_shape \[32, 16, 16\] exceeds the data's grid \[16, 16, 16\]"),
    ("std_calibration_without_a_validation_split",
     _study("{name: p, features: [flow], estimator: gaussian_process, std_calibration: "
            "validation}", extra="split: {ratios: [0.9, 0.0, 0.1]}\n"),
     r"std_calibration: 'validation' needs validation samples, but the split has none"),
]
if not torch.cuda.is_available():
    CASES.append(("cnn_cuda_on_a_cpu_machine", _cnn("device: cuda"),
                  r"CUDA is not available on this machine"))


@pytest.mark.parametrize("content, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_value_that_cannot_run_is_refused_by_validate(content, pattern, tmp_path, capsys,
                                                        monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "d.h5").write_bytes(b"")               # validate checks that it exists
    (tmp_path / "s.yaml").write_text(content)
    code, _, err = run_main(capsys, "study", "validate", "s.yaml")
    # the problem block: one error line, then one indented line per problem
    assert code == 2 and "Traceback" not in err, err
    assert [line for line in err.splitlines() if line.startswith("error:")] == \
        ["error: s.yaml: 1 problem"], err
    assert re.search(pattern, err), (pattern, err)


def test_thread_counts_beyond_the_cpus_are_capped(tmp_path, monkeypatch):
    """100,000 threads per worker crash torch and OpenMP; they become one per CPU."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "d.h5").write_bytes(b"")
    (tmp_path / "s.yaml").write_text(_study(extra="executor: {threads_per_worker: 100000}\n"))
    cfg = validate_study_file(tmp_path / "s.yaml")
    assert cfg.executor.threads_per_worker == available_cpus()


def test_cnn_threads_beyond_the_cpus_are_capped():
    from hybridforce.estimators.nets import runtime

    before = torch.get_num_threads()
    with runtime.num_threads(100_000):
        assert torch.get_num_threads() <= available_cpus()
    assert torch.get_num_threads() == before
