"""Study YAMLs: the shipped files and the template validate; bad files give one error block."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from hybridforce.cli import main
from hybridforce.errors import InputError
from hybridforce.study import StudyConfig, validate_study_file, write_template
from hybridforce.study.template import TEMPLATE

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
SHIPPED = sorted(PIPELINES.glob("*.yaml"))


def test_the_four_studies_are_shipped():
    names = {p.stem for p in SHIPPED}
    assert {"quickstart", "paper_phantom", "tissue_subjects", "streaming"} <= names


NEEDLE_SAMPLE = PIPELINES.parent / "data" / "needle-poses-sample"


def _imported_dataset_paths():
    """Shipped studies that read a data set the user imports (not in the repository)."""
    paths = {}
    for path in SHIPPED:
        cfg = validate_study_file(path, check_data=False)
        if cfg.dataset.path is not None:
            paths[path.stem] = Path(cfg.dataset.path)
    return paths


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_shipped_study_validates(path, tmp_path, monkeypatch):
    cfg = validate_study_file(path, check_data=False)
    if cfg.dataset.path is not None:
        # The study reads an imported data set: import the repository's real sample where
        # the study expects it (relative to the working folder), then validate completely.
        from hybridforce.data.importers import import_needle_poses

        monkeypatch.chdir(tmp_path)
        target = Path(cfg.dataset.path)
        with pytest.raises(InputError, match="no such dataset file"):
            validate_study_file(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        import_needle_poses(sorted(NEEDLE_SAMPLE.glob("*.npz"))[:4], target)
    cfg = validate_study_file(path)
    assert isinstance(cfg, StudyConfig)
    assert cfg.name == path.stem


def test_only_the_real_data_studies_read_an_imported_data_set():
    assert _imported_dataset_paths() == {"needle_pose": Path("data/real/needle_poses.h5"),
                                         "needle_pose_sample": Path("data/needle-sample.h5")}


def test_shipped_studies_follow_their_protocols():
    quick = validate_study_file(PIPELINES / "quickstart.yaml")
    kinds = {p.name: p for p in quick.pipelines}
    assert quick.dataset.simulate.shape == (32, 32, 32)
    assert {p.cnn.architecture for p in quick.pipelines if p.cnn} == {"siamcnn",
                                                                      "diffcnn_minus"}
    assert all(p.cnn.params.get("max_train_time_s") for p in quick.pipelines if p.cnn)
    assert {"flow_ridge", "flow_gp", "flow_inversion", "surface_gp"} <= set(kinds)

    paper = validate_study_file(PIPELINES / "paper_phantom.yaml")
    assert paper.split.ratios == (0.8, 0.1, 0.1)
    assert paper.dataset.simulate.shape == (64, 64, 64)
    assert {p.cnn.architecture for p in paper.pipelines if p.cnn} == {
        "siamcnn", "diffcnn_minus", "diffcnn_plus", "surfcnn_mip", "surfcnn_depth"}

    tissue = validate_study_file(PIPELINES / "tissue_subjects.yaml")
    assert tissue.split.kind == "subject" and tissue.dataset.simulate.preset == "tissue"

    stream = validate_study_file(PIPELINES / "streaming.yaml")
    assert stream.split.kind == "sequence"
    assert all(p.smoother is not None for p in stream.pipelines)


def test_template_validates_and_is_commented(tmp_path):
    path = write_template(tmp_path / "study.yaml")
    cfg = validate_study_file(path)
    assert {p.kind for p in cfg.pipelines} == {"hybrid", "cnn"}
    assert sum(line.lstrip().startswith("#") for line in TEMPLATE.splitlines()) >= 5
    with pytest.raises(InputError, match="exists"):
        write_template(path)


def test_template_into_a_folder_or_an_unwritable_place_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="is a folder"):
        write_template(tmp_path, overwrite=True)
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(InputError, match=r"file/s\.yaml: cannot write the template"):
        write_template(blocker / "s.yaml")


def test_cli_init_then_validate(tmp_path, capsys):
    path = tmp_path / "s.yaml"
    assert main(["study", "init", str(path)]) == 0
    assert main(["study", "validate", str(path)]) == 0
    assert "valid (3 pipelines)" in capsys.readouterr().out


def _write(tmp_path, text):
    path = tmp_path / "study.yaml"
    path.write_text(text)
    return path


BASE = yaml.safe_load(TEMPLATE)


def _variant(tmp_path, edit):
    doc = yaml.safe_load(TEMPLATE)
    edit(doc)
    return _write(tmp_path, yaml.safe_dump(doc, sort_keys=False))


def _error(path) -> str:
    with pytest.raises(InputError) as exc:
        validate_study_file(path)
    return str(exc.value)


def test_misspelled_component_names_suggest_the_nearest(tmp_path):
    def edit(doc):
        doc["pipelines"][1]["estimator"] = "gausian_process"
        doc["pipelines"][0]["features"] = ["flwo"]
        doc["pipelines"][2]["cnn"]["architecture"] = "siamcn"
        doc["pipelines"][2]["cnn"]["widht"] = 4

    message = _error(_variant(tmp_path, edit))
    assert message.startswith(f"{tmp_path / 'study.yaml'}: 4 problems")
    assert "pipelines[1].estimator: unknown estimator 'gausian_process'; did you mean " \
           "'gaussian_process'?" in message
    assert "pipelines[0].features[0]: unknown feature 'flwo'; did you mean 'flow'?" in message
    assert "pipelines[2].cnn.architecture: unknown architecture 'siamcn'; did you mean " \
           "'siamcnn'?" in message
    assert "unknown parameter 'widht' of the CNN; did you mean 'width'?" in message


def test_misspelled_keys_and_parameters(tmp_path):
    def edit(doc):
        doc["splitt"] = doc.pop("split")
        doc["pipelines"][0]["estimator"] = {"ridge": {"alpah": 1.0}}

    message = _error(_variant(tmp_path, edit))
    assert "splitt: unknown key 'splitt'; did you mean 'split'?" in message
    # schema problems come first; component parameters are checked once the schema holds
    doc_fixed = yaml.safe_load(TEMPLATE)
    doc_fixed["pipelines"][0]["estimator"] = {"ridge": {"alpah": 1.0}}
    path = _write(tmp_path, yaml.safe_dump(doc_fixed))
    message = _error(path)
    assert "pipelines[0].estimator.ridge: unknown parameter 'alpah' of estimator 'ridge'; " \
           "did you mean 'alpha'?" in message


def test_out_of_range_parameters_are_caught_before_running(tmp_path):
    def edit(doc):
        doc["pipelines"][0]["estimator"] = {"ridge": {"alpha": -1.0}}
        doc["pipelines"][2]["cnn"]["width"] = 0

    message = _error(_variant(tmp_path, edit))
    assert "pipelines[0].estimator.ridge: estimator 'ridge': The 'alpha' parameter" in message
    assert "Got -1.0 instead" in message
    assert "The 'width' parameter of CNNForceEstimator must be an int in the range [1, inf)" \
        in message


def test_a_cnn_input_grid_validates_and_a_bad_one_is_caught(tmp_path):
    def grid(shape):
        def edit(doc):
            doc["pipelines"][2]["cnn"]["input_shape"] = shape
        return edit

    cfg = validate_study_file(_variant(tmp_path, grid([16, 16, 16])))
    assert cfg.pipelines[2].cnn.params["input_shape"] == [16, 16, 16]
    message = _error(_variant(tmp_path, grid([16, 0])))
    assert "The 'input_shape' parameter of CNNForceEstimator must be 3 positive ints" \
        in message


def test_bad_ratios_and_split_kind(tmp_path):
    def edit(doc):
        doc["split"]["ratios"] = [0.8, 0.1, 0.2]
        doc["split"]["kind"] = "subjects"

    message = _error(_variant(tmp_path, edit))
    assert "split.ratios: ratios [train, val, test] must sum to 1, got [0.8, 0.1, 0.2]" \
        in message
    assert "split.kind: unknown value 'subjects'; did you mean 'subject'?" in message
    assert "line " in message


def test_misspelled_preset_and_negative_seed_are_caught_before_running(tmp_path):
    def edit(doc):
        doc["dataset"]["simulate"]["preset"] = "phantm"
        doc["dataset"]["simulate"]["seed"] = -1

    message = _error(_variant(tmp_path, edit))
    assert "dataset.simulate.preset: unknown simulator preset 'phantm'; did you mean " \
           "'phantom'?" in message
    assert "dataset.simulate.seed: Input should be greater than or equal to 0" in message


def test_a_simulated_grid_below_four_voxels_is_caught_before_running(tmp_path):
    def edit(doc):
        doc["dataset"]["simulate"]["shape"] = [16, 2, 16]

    message = _error(_variant(tmp_path, edit))
    assert "dataset.simulate.shape: working grid (16, 2, 16) is too small: need at least 4 " \
           "voxels along every axis" in message


def test_binary_file_is_not_a_study(tmp_path):
    path = tmp_path / "data.h5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n\xff\xfe")
    assert f"{path}: not a text (UTF-8) study YAML" in _error(path)


def test_missing_data_file(tmp_path):
    def edit(doc):
        del doc["dataset"]["simulate"]
        doc["dataset"]["path"] = str(tmp_path / "nope.h5")

    message = _error(_variant(tmp_path, edit))
    assert "dataset.path: no such dataset file" in message and "nope.h5" in message


def test_yaml_syntax_error_names_the_line(tmp_path):
    path = _write(tmp_path, "name: x\npipelines:\n  - name: a\n   features: [flow]\n")
    assert "YAML syntax error at line 4" in _error(path)


def test_missing_study_file(tmp_path):
    assert "no such study file" in _error(tmp_path / "absent.yaml")


@pytest.mark.slow
def test_cli_reports_the_block_with_exit_2_and_no_traceback(tmp_path):
    def edit(doc):
        doc["pipelines"][1]["estimator"] = "gausian_process"

    path = _variant(tmp_path, edit)
    for command in (["study", "validate", str(path)], ["study", "run", str(path),
                                                       "--out", str(tmp_path / "out")]):
        proc = subprocess.run([sys.executable, "-m", "hybridforce", *command],
                              capture_output=True, text=True)
        assert proc.returncode == 2
        assert proc.stderr.startswith(f"error: {path}: 1 problem")
        assert "did you mean 'gaussian_process'?" in proc.stderr
        assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()


def test_the_command_line_fixes_every_cnn_memory_format(monkeypatch, tmp_path, capsys):
    from hybridforce.estimators.nets import layout_check
    from hybridforce.study.validation import with_cnn_params

    paper = validate_study_file(PIPELINES / "paper_phantom.yaml")
    fixed = with_cnn_params(paper, {"memory_format": "contiguous"})
    cnns = [p for p in fixed.pipelines if p.cnn]
    assert len(cnns) == 5 and all(p.cnn.params["memory_format"] == "contiguous" for p in cnns)
    assert [p.model_dump() for p in fixed.pipelines if not p.cnn] == \
        [p.model_dump() for p in paper.pipelines if not p.cnn]

    monkeypatch.setattr(layout_check, "channels_last_works", lambda dims: dims == 3)
    with pytest.raises(InputError, match=r"pipelines\[7\]\.cnn: the CNN: memory_format "
                       r"'channels_last': the 2D channels-last kernels failed this CPU's "
                       r"self-check"):
        with_cnn_params(paper, {"memory_format": "channels_last"})
    monkeypatch.chdir(tmp_path)
    code = main(["study", "run", str(PIPELINES / "paper_phantom.yaml"), "--out", "o",
                 "--cnn-memory-format", "channels_last"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert "error: the command line's CNN parameters: 2 problems" in err
    assert not (tmp_path / "o").exists()
