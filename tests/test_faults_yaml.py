"""Fault family: hostile or broken study YAMLs — alias bombs, giant and deep files, recursive
aliases, duplicate keys, files that are not text.

Each case is one line: the file's text (or how to make the file), optional environment
(a lowered limit), and the one ``error:`` line expected from ``study validate``; every case
also checks that no traceback is printed, and the bombs that ``study run`` creates nothing.
"""

from __future__ import annotations

import pytest
from fault_checks import assert_one_line_error, run_main

from hybridforce.study.validation import validate_study_file

VALID = ("name: s\ndataset: {path: d.h5}\n"
         "pipelines: [{name: p, features: [flow], estimator: ridge}]\n")


def _laughs(template: str, indent: str = "") -> str:
    """A "billion laughs": nine levels of nine aliases each, 9^9 strings once expanded,
    written where ``template`` says ``ANCHORS``."""
    lines = ['x0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for k in range(1, 9):
        lines.append(f"x{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 9) + "]")
    return template.replace("ANCHORS", ("\n" + indent).join(lines))


def _laughs_nodes() -> int:
    """Nodes of the laughs once expanded, by recursion: a level-0 list is itself and 9
    strings, a level-k list itself and 9 level-(k - 1) lists; plus the mapping of the nine
    x-keys and the 16 nodes of :data:`VALID`."""
    sizes = [10]
    for _ in range(8):
        sizes.append(1 + 9 * sizes[-1])
    return 1 + 9 + sum(sizes) + 16


LAUGHS_IN_PARAMS = ("name: s\ndataset: {path: d.h5}\npipelines:\n  - name: p\n"
                    "    features: [flow]\n    estimator:\n      ridge:\n        ANCHORS\n")


def _sized(n_bytes: int):
    """A file of ``n_bytes`` (sparse: no time is spent writing it)."""
    def make(path):
        with open(path, "wb") as f:
            f.truncate(n_bytes)
    return make


# (id, text or maker, environment, expected error line)
CASES = [
    ("billion_laughs_top_level", _laughs("ANCHORS\n" + VALID), {},
     rf"s\.yaml: {_laughs_nodes():,} nodes exceeds the limit of 100,000 nodes \(nodes of a "
     r"study YAML with its aliases expanded\); raise it with HYBRIDFORCE_MAX_YAML_NODES=N"),
    ("billion_laughs_in_parameters", _laughs(LAUGHS_IN_PARAMS, " " * 8), {},
     r"nodes exceeds the limit of 100,000 nodes"),
    ("sixty_megabytes", _sized(60 << 20), {},
     r"s\.yaml: 60\.0 MiB exceeds the limit of 1\.0 MiB \(size of a study YAML file\); "
     r"raise it with HYBRIDFORCE_MAX_STUDY_FILE_BYTES=N"),
    ("deep_flow_nesting", "name: " + "[" * 5000 + "]" * 5000 + "\n", {},
     r"s\.yaml \(line 1\): 65 levels exceeds the limit of 64 levels \(nesting depth of a "
     r"study YAML\)"),
    # deeper than libyaml's own limit (1,000 levels): still our message, not the parser's
    ("deeper_than_the_parser_allows", "name: " + "{a: " * 1500 + "}" * 1500 + "\n", {},
     r"s\.yaml \(line 1\): 65 levels exceeds the limit of 64 levels"),
    ("deep_block_nesting", "".join("  " * k + f"k{k}:\n" for k in range(80)) + "  " * 80 + "v\n",
     {}, r"s\.yaml \(line 65\): 65 levels exceeds the limit of 64 levels"),
    ("many_nodes_as_written", "name: [" + ", ".join(["x"] * 120_000) + "]\n", {},
     r"120,00\d nodes exceeds the limit of 100,000 nodes"),
    ("recursive_alias", "name: &a [*a]\n", {},
     r"s\.yaml: the node at line 1 contains itself \(a recursive alias\); a study file must "
     r"be a tree"),
    ("duplicate_top_level_key", VALID + "name: t\n", {},
     r"s\.yaml: key 'name' of \(top level\) is written twice, at line 1 and line 4 "
     r"\(a key may appear once\)"),
    ("duplicate_nested_key", "name: s\ndataset: {path: d.h5}\npipelines:\n  - name: p\n"
     "    features: [flow]\n    estimator: {ridge: {alpha: 1, alpha: 2}}\n", {},
     r"key 'alpha' of pipelines\[0\]\.estimator\.ridge is written twice, at line 6 and line 6"),
    ("duplicate_in_second_pipeline", "name: s\ndataset: {path: d.h5}\npipelines:\n"
     "  - {name: p, features: [flow], estimator: ridge}\n  - name: q\n    features: [flow]\n"
     "    estimator: ridge\n    name: r\n", {},
     r"key 'name' of pipelines\[1\] is written twice, at line 5 and line 8"),
    ("two_duplicates_in_one_line", "name: s\nname: t\nsplit: {seed: 1, seed: 2}\n"
     "dataset: {path: d.h5}\npipelines: [{name: p, features: [flow], estimator: ridge}]\n", {},
     r"key 'name' of \(top level\) is written twice, at line 1 and line 2; key 'seed' of "
     r"split is written twice, at line 3 and line 3"),
    ("not_utf8", b"name: caf\xe9\n", {}, r"s\.yaml: not a text \(UTF-8\) study YAML"),
    ("binary", b"\x00\x01\x02PK\x03\x04", {}, r"s\.yaml: "),
    ("empty", "", {}, r"s\.yaml: a study file must be a mapping of keys .* got NoneType"),
    ("a_list", "- name: s\n", {}, r"a study file must be a mapping of keys .* got list"),
    ("tab_indentation", "name: s\n\tdataset: x\n", {}, r"s\.yaml: YAML syntax error at line 2"),
    ("python_tag", "name: !!python/object/apply:os.system [echo hi]\n", {},
     r"s\.yaml: YAML syntax error at line 1, column 7: .*python/object/apply:os\.system"),
    ("size_limit_lowered", VALID, {"HYBRIDFORCE_MAX_STUDY_FILE_BYTES": "50"},
     rf"s\.yaml: {len(VALID)} B exceeds the limit of 50 B"),
    ("node_limit_lowered", VALID, {"HYBRIDFORCE_MAX_YAML_NODES": "10"},
     r"s\.yaml: 1\d nodes exceeds the limit of 10 nodes"),
    ("depth_limit_lowered", VALID, {"HYBRIDFORCE_MAX_YAML_DEPTH": "2"},
     r"s\.yaml \(line 3\): 3 levels exceeds the limit of 2 levels"),
]


def _write(path, content):
    if callable(content):
        content(path)
    elif isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


@pytest.mark.parametrize("content, env, pattern", [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_a_hostile_or_broken_study_file_is_one_line(content, env, pattern, tmp_path, capsys,
                                                    monkeypatch):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    path = _write(tmp_path / "s.yaml", content)
    code, _, err = run_main(capsys, "study", "validate", path)
    assert_one_line_error(code, err, 2, pattern)


@pytest.mark.parametrize("case", ["billion_laughs_top_level", "sixty_megabytes",
                                  "duplicate_top_level_key"])
def test_study_run_refuses_them_before_creating_anything(case, tmp_path, capsys):
    content = dict((c[0], c[1]) for c in CASES)[case]
    path = _write(tmp_path / "s.yaml", content)
    code, _, err = run_main(capsys, "study", "run", path, "--out", tmp_path / "out")
    assert code == 2 and "Traceback" not in err
    assert not (tmp_path / "out").exists()


# -- what is still accepted: anchors and merge keys within the limits --------------------------
ACCEPTED = [
    ("anchors_and_merge_keys", "name: s\ndataset: {path: d.h5}\npipelines:\n"
     "  - &base {name: p, features: [flow], estimator: ridge}\n  - {<<: *base, name: q}\n"),
    ("the_same_key_in_two_mappings", VALID + "split: {seed: 1}\nmetrics: {}\n"),
    ("size_limit_raised", VALID + "description: '" + "x" * 2_000_000 + "'\n"),
]


@pytest.mark.parametrize("content", [c[1] for c in ACCEPTED], ids=[c[0] for c in ACCEPTED])
def test_files_within_the_limits_are_accepted(content, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HYBRIDFORCE_MAX_STUDY_FILE_BYTES", str(4 << 20))
    path = _write(tmp_path / "s.yaml", content)
    cfg = validate_study_file(path, check_data=False)
    assert cfg.name == "s"
