"""Published splits (``split: {kind: file, path: ...}``): JSON, YAML and CSV files of index
or name lists, every malformed file refused in one line, a study that uses exactly them."""

import json
import shutil

import h5py
import numpy as np
import pytest
import yaml

from hybridforce.cli import main
from hybridforce.data.splits import read_split_file
from hybridforce.errors import InputError
from hybridforce.results import load_study_results
from hybridforce.results.format import SPLIT_CODES
from hybridforce.study.data import dataset_cache_path, prepare_dataset, split_indices
from hybridforce.study.inputs import file_sha256
from hybridforce.study.schema import DatasetSpec, SimulateSpec, SplitSpec
from hybridforce.study.validation import validate_study_file

NAMES = [f"s{i:02d}" for i in range(10)]


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


def _lists(parts):
    return [p.tolist() for p in parts]


# -- formats ---------------------------------------------------------------------------------
def test_json_indices_keep_the_order_of_the_file(tmp_path):
    path = _write(tmp_path, "split.json", json.dumps({"test": [9, 2], "train": [5, 0, 7],
                                                      "val": [3]}))
    parts = read_split_file(path, 10)
    assert all(p.dtype == np.int64 for p in parts)
    assert _lists(parts) == [[5, 0, 7], [3], [9, 2]]


@pytest.mark.parametrize("val", ["", "val: []\n", "val: null\n", "val:\n"])
def test_yaml_names_with_val_missing_or_empty(tmp_path, val):
    path = _write(tmp_path, "split.yaml", f"train: [s04, s01]\n{val}test:\n  - s09\n")
    assert _lists(read_split_file(path, 10, NAMES)) == [[4, 1], [], [9]]


def test_yaml_mixes_indices_and_names(tmp_path):
    path = _write(tmp_path, "split.yml", "train: [0, s03, 5]\nval: [s07]\ntest: [8]\n")
    assert _lists(read_split_file(path, 10, NAMES)) == [[0, 3, 5], [7], [8]]


@pytest.mark.parametrize("text, names, expected", [
    ("sample,split\n3,train\n1,test\n0,train\n4,val\n", None, [[3, 0], [4], [1]]),
    ("split,index\ntrain,2\n\ntest,6\n", None, [[2], [], [6]]),          # either column order
    ("name,split\ns05,train\ns00,test\n", NAMES, [[5], [], [0]]),
    ("sample,split\ns05,train\n8,test\n", NAMES, [[5], [], [8]]),       # a number is an index
    ("\ufeffsample, split\r\n 1 , train \r\n2,test\r\n", None, [[1], [], [2]]),  # BOM, CRLF
], ids=["sample", "index", "name", "mixed", "spreadsheet"])
def test_csv_files(tmp_path, text, names, expected):
    path = _write(tmp_path, "split.csv", text)
    assert _lists(read_split_file(path, 10, names)) == expected


def test_a_csv_name_column_holds_names_that_look_like_numbers(tmp_path):
    path = _write(tmp_path, "split.csv", "name,split\n07,train\n3,test\n")
    assert _lists(read_split_file(path, 3, ["3", "x", "07"])) == [[2], [], [0]]


def test_a_sample_in_no_list_is_not_used(tmp_path):
    path = _write(tmp_path, "split.json", '{"train": [1], "test": [2]}')
    train, val, test = read_split_file(path, 1000)
    assert (train.tolist(), val.size, test.tolist()) == ([1], 0, [2])


# -- refusals: one line naming the file and the entry -------------------------------------
REFUSALS = [
    # (file name, content, names, message)
    ("a.json", '{"train": [0], "tset": [1]}', None,
     r"unknown key 'tset'; did you mean 'test'\?"),
    ("a.yaml", "train: [0]\ntest: [1]\nvalid: [2]\n", None, r"unknown key 'valid'"),
    ("a.json", '{"train": [0, 10], "test": [1]}', None,
     r"train\[1\]: index 10 is out of range \[0, 10\)"),
    ("a.json", '{"train": [0], "test": [-1]}', None, r"test\[0\]: index -1 is negative"),
    ("a.json", '{"train": [0, 1.5], "test": [2]}', None,
     r"train\[1\]: index 1.5 is not an integer"),
    ("a.json", '{"train": [0, 2.0], "test": [3]}', None,
     r"train\[1\]: index 2.0 is not an integer \(write 2\)"),
    ("a.json", '{"train": [true], "test": [1]}', None,
     r"train\[0\]: true is not a sample index or name"),
    ("a.yaml", "train: [0, [1, 2]]\ntest: [3]\n", None,
     r"train\[1\]: \[1, 2\] is not a sample index \(an integer\) or name"),
    ("a.yaml", "train: [0, null]\ntest: [3]\n", None,
     r"train\[1\]: an empty entry \(null\) is not a sample"),
    ("a.json", '{"train": 3, "test": [1]}', None,
     r"train: expected a list of sample indices or names, got 3"),
    ("a.json", '{"train": ["s01", "s1O"], "test": [0]}', NAMES,
     r"train\[1\]: unknown sample name 's1O'; did you mean 's01'\?"),
    ("a.json", '{"train": ["s01"], "test": [0]}', None,
     r"train\[0\]: sample name 's01' cannot be looked up: the data set stores no sample names"),
    ("a.json", '{"train": [1, 2, 1], "test": [0]}', None,
     r"train\[2\]: sample 1 is listed twice in train \(also at train\[0\]\)"),
    ("a.json", '{"train": [1, "s01"], "test": [0]}', NAMES,
     r"train\[1\]: sample 1 \('s01'\) is listed twice in train"),
    ("a.json", '{"train": [1, 2], "val": [3], "test": [0, 2]}', None,
     r"test\[1\]: sample 2 is in both train and test \(also at train\[1\]\); the lists must be "
     r"disjoint"),
    ("a.json", '{"train": [], "test": [0]}', None, r"the train list is empty or missing"),
    ("a.json", '{"train": [1]}', None, r"the test list is empty or missing"),
    ("a.yaml", "train: [1]\ntest:\n", None, r"the test list is empty or missing"),
    ("a.json", "", None, r"is not valid JSON: Expecting value \(line 1, column 1\)"),
    ("a.json", '{"train": [1], "test": [0]', None, r"is not valid JSON: .*\(line 1"),
    ("a.json", '{"train": [1], "train": [2], "test": [0]}', None,
     r"key 'train' is written twice"),
    ("a.json", '[[1], [], [0]]', None, r"a split file holds a mapping of 'train', 'val' and "
     r"'test' to lists of samples, got a list"),
    ("a.json", "[" * 100_000 + "]" * 100_000, None, r"nested too deeply"),
    ("a.yaml", "train: [1\ntest: [0]\n", None, r"YAML syntax error at line \d+, column \d+"),
    ("a.yaml", "train: [1]\ntest: [0]\ntrain: [2]\n", None,
     r"key 'train' is written twice, at line 1 and line 3"),
    ("a.yaml", "", None, r"the split file is empty"),
    ("a.yaml", "- 1\n- 2\n", None, r"got a list"),
    ("a.yaml", "train: !!python/object:os.system [1]\ntest: [0]\n", None,
     r"YAML syntax error"),
    ("a.json", b'{"train": [1], "test": ["\xff"]}', None, r"not UTF-8 text"),
    ("a.csv", "sample,split\n1,train\n0,tset\n", None,
     r"line 3: unknown split 'tset'; did you mean 'test'\?"),
    ("a.csv", "sample,split\n1,train\n0,test\n1,test\n", None,
     r"line 4 \(test\): sample 1 is in both train and test \(also at line 2 \(train\)\)"),
    ("a.csv", "sample,split\n1,train\n0,test\n0,test\n", None,
     r"line 4 \(test\): sample 0 is listed twice in test"),
    ("a.csv", "smaple,split\n1,train\n0,test\n", None,
     r"line 1: unknown column 'smaple'; did you mean 'sample'\?"),
    ("a.csv", "sample,split,note\n1,train,x\n", None, r"line 1: the header has 3 columns"),
    ("a.csv", "sample,sample\n1,train\n", None, r"needs one 'split' column"),
    ("a.csv", "sample,split\n1,train,extra\n0,test\n", None,
     r"line 2: 3 fields, expected 2"),
    ("a.csv", "index,split\n1,train\ns02,test\n", NAMES,
     r"line 3 \(test\): 's02' is not an integer index"),
    ("a.csv", "index,split\n1,train\n2.5,test\n", None,
     r"line 3 \(test\): index 2.5 is not an integer"),
    ("a.csv", "sample,split\n1,train\n-2,test\n", None, r"line 3 \(test\): index -2 is "
     r"negative"),
    ("a.csv", "sample,split\n1,train\n99,test\n", None, r"line 3 \(test\): index 99 is out of "
     r"range \[0, 10\)"),
    ("a.csv", "sample,split\n1,train\nzz,test\n", NAMES, r"line 3 \(test\): unknown sample "
     r"name 'zz'"),
    ("a.csv", "sample,split\n1,train\n", None, r"the test list is empty or missing"),
    ("a.csv", "\n\n", None, r"the split file is empty"),
    ("a.csv", 'sample,split\n1,train\n"0,test\n', None, r"malformed CSV|1 field, expected 2"),
    ("a.csv", "sample,split\n1,train\n0,te\0st\n", None, r"malformed CSV|unknown split"),
    ("a.txt", '{"train": [1], "test": [0]}', None,
     r"unknown split-file format '.txt'; expected a file ending in .json, .yaml, .yml, .csv"),
]


@pytest.mark.parametrize("name, text, names, message", REFUSALS,
                         ids=[f"{i}-{r[0]}" for i, r in enumerate(REFUSALS)])
def test_refusals_are_one_line_naming_the_file(tmp_path, name, text, names, message):
    path = _write(tmp_path, name, text)
    with pytest.raises(InputError, match=message) as info:
        read_split_file(path, 10, names)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and "\n" not in text


def test_duplicate_names_in_the_data_set_are_ambiguous(tmp_path):
    path = _write(tmp_path, "a.json", '{"train": ["x"], "test": ["y"]}')
    with pytest.raises(InputError, match=r"train\[0\]: sample name 'x' belongs to 2 samples "
                       r"of the data set \(indices \[0, 2\]\); list them by index"):
        read_split_file(path, 3, ["x", "y", "x"])


def test_missing_file_folder_and_size_limit(tmp_path, monkeypatch):
    with pytest.raises(InputError, match=r"nope\.json: no such split file$"):
        read_split_file(tmp_path / "nope.json", 10)
    (tmp_path / "d.json").mkdir()
    with pytest.raises(InputError, match=r"d\.json: is not a file"):
        read_split_file(tmp_path / "d.json", 10)
    path = _write(tmp_path, "big.json", json.dumps({"train": list(range(1, 500)),
                                                    "test": [0]}))
    monkeypatch.setenv("HYBRIDFORCE_MAX_JSON_BYTES", "100")
    with pytest.raises(InputError, match=r"big\.json: .* exceeds the limit of 100 B .*"
                       "HYBRIDFORCE_MAX_JSON_BYTES"):
        read_split_file(path, 1000)


# -- the study schema, validation and split_indices ----------------------------------------
def test_the_schema_needs_a_path_for_kind_file_only():
    assert SplitSpec(kind="file", path="s.json").path == "s.json"
    with pytest.raises(ValueError, match="kind: file needs 'path'"):
        SplitSpec(kind="file")
    with pytest.raises(ValueError, match="a split 'path' needs kind: file"):
        SplitSpec(kind="random", path="s.json")


class _FakeDataset:
    def __init__(self, n, names=None):
        self.n, self.names = n, names

    def __len__(self):
        return self.n


def test_split_indices_reads_the_file_relative_to_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _write(tmp_path, "s.yaml", "train: [s02, 0]\ntest: [s09]\n")
    parts = split_indices(_FakeDataset(10, NAMES), SplitSpec(kind="file", path="s.yaml"))
    assert _lists(parts) == [[2, 0], [], [9]]
    with pytest.raises(InputError, match=r"^split.path: no such split file 'other.json' "
                       r"\(relative to .*\)$"):
        split_indices(_FakeDataset(10), SplitSpec(kind="file", path="other.json"))


SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}
RIDGE = {"name": "surface_ridge", "features": ["surface"],
         "estimator": {"ridge": {"alpha": 1.0}}}


def _study_file(tmp_path, dataset, split_path, name="published"):
    doc = {"name": name, "dataset": dataset,
           "split": {"kind": "file", "path": str(split_path)},
           "pipelines": [RIDGE], "metrics": {"latency_pairs": 2},
           "executor": {"kind": "local", "workers": 1, "isolate": False},
           "report": {"enabled": False}}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_study_validate_reports_a_missing_or_malformed_split_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    dataset = {"simulate": SIM, "cache_dir": str(tmp_path / "cache")}
    study = _study_file(tmp_path, dataset, "splits/paper.json")
    with pytest.raises(InputError, match=r"line \d+, split.path: no such split file "
                       r"'splits/paper.json' \(relative to "):
        validate_study_file(study)
    assert validate_study_file(study, check_data=False).split.kind == "file"
    _write(tmp_path, "bad.csv", "sample,split\n1,tarin\n")
    study = _study_file(tmp_path, dataset, "bad.csv")
    with pytest.raises(InputError, match=r"split.path: bad.csv: line 2: unknown split 'tarin'"
                       r"; did you mean 'train'\?"):
        validate_study_file(study)
    assert main(["study", "validate", str(study)]) == 2


# -- end to end ----------------------------------------------------------------------------
def _used_parts(out, run):
    """The sample indices of train, val and test in the predictions the study wrote."""
    study = load_study_results(out)
    arrays = next(r for r in study.runs if r.name == run).predictions
    return {part: arrays["index"][arrays["split"] == code].tolist()
            for part, code in SPLIT_CODES.items()}, study


@pytest.mark.slow
def test_a_study_uses_exactly_the_listed_samples(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cache = tmp_path / "cache"
    listed = {"train": [30, 2, 17, 5, 11, 23, 0, 8, 14, 26, 20, 33, 6, 29, 9],
              "val": [1, 12, 24], "test": [35, 4, 19, 27, 15, 10]}   # 12 samples unused
    split = _write(tmp_path, "paper.json", json.dumps(listed))
    out = tmp_path / "out"
    study_yaml = _study_file(tmp_path, {"simulate": SIM, "cache_dir": str(cache)}, "paper.json")
    assert main(["study", "run", str(study_yaml), "--out", str(out)]) == 0
    used, study = _used_parts(out, "surface_ridge")
    assert used == {part: sorted(idx) for part, idx in listed.items()}
    section = study.results["split"]
    assert section["kind"] == "file" and section["file"] == "paper.json"
    assert section["file_sha256"] == file_sha256(split)
    assert (section["n_train"], section["n_val"], section["n_test"]) == (15, 3, 6)
    assert [r.done for r in study.runs] == [True]

    # the same split by sample name, from a CSV, on a copy of the data set that stores names
    named = tmp_path / "named.h5"
    shutil.copy(prepare_dataset(DatasetSpec(simulate=SimulateSpec(**SIM),
                                            cache_dir=str(cache))), named)
    assert dataset_cache_path(SimulateSpec(**SIM), cache).is_file()
    with h5py.File(named, "a") as f:
        f["samples"].create_dataset("name", data=[f"pair-{i:03d}" for i in range(36)],
                                    dtype=h5py.string_dtype())
    rows = ["name,split"] + [f"pair-{i:03d},{part}" for part, idx in listed.items()
                             for i in idx]
    _write(tmp_path, "paper.csv", "\n".join(rows) + "\n")
    out_named = tmp_path / "out_named"
    study_yaml = _study_file(tmp_path, {"path": "named.h5"}, "paper.csv", name="named")
    assert main(["study", "run", str(study_yaml), "--out", str(out_named)]) == 0
    used_named, _ = _used_parts(out_named, "surface_ridge")
    assert used_named == used
