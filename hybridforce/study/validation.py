"""Read and check a study YAML, reporting every problem in one block.

A bad file raises one :class:`~hybridforce.errors.InputError` whose message names the file
and, per problem, the line, the key path (``pipelines[2].estimator``), the bad value, the
valid choices and the nearest one::

    pipelines/demo.yaml: 2 problems
      line 12, pipelines[2].estimator: unknown estimator 'gausian_process'; did you mean
        'gaussian_process'? (valid: 'gaussian_process', 'linear', 'ridge')
      line 3, split.ratios: ratios [train, val, test] must sum to 1, got [0.8, 0.1, 0.2]

YAML is read by :func:`~hybridforce.study.yaml_file.read_study_yaml`: the safe loader (no
tags, no code, no import paths), bounded size, depth and alias expansion, no duplicate keys.
"""

from __future__ import annotations

import os
import re
import typing
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from hybridforce.errors import InputError, nearest_name
from hybridforce.pipeline import registry
from hybridforce.study.schema import StudyConfig
from hybridforce.study.yaml_file import read_study_yaml

__all__ = ["load_study_config", "validate_study_file", "check_components", "format_key"]


def format_key(loc: tuple) -> str:
    """``("pipelines", 2, "estimator")`` -> ``"pipelines[2].estimator"``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "(top level)"


def _models_in(annotation) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    found = []
    for arg in typing.get_args(annotation):
        found.extend(_models_in(arg))
    return found


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The schema model that holds the key at ``loc[-1]``."""
    model: type[BaseModel] | None = StudyConfig
    for part in loc[:-1]:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return None
        models = _models_in(field.annotation)
        model = models[0] if models else None
    return model


def _line_of(root, loc: tuple) -> int | None:
    """1-based line of the YAML node at key path ``loc`` (or of its nearest parent)."""
    node = root
    line = None
    for part in loc:
        if node is None:
            break
        line = node.start_mark.line + 1
        child = None
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                if getattr(key, "value", None) == part:
                    line = key.start_mark.line + 1
                    child = value
                    break
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            if part < len(node.value):
                child = node.value[part]
                line = child.start_mark.line + 1
        node = child
    return line


def _describe(error: dict) -> str:
    loc = tuple(error["loc"])
    kind = error["type"]
    value = error.get("input")
    if kind == "extra_forbidden":
        model = _model_at(loc)
        valid = sorted(model.model_fields) if model is not None else []
        hint = nearest_name(str(loc[-1]), valid)
        did = f"; did you mean {hint!r}?" if hint else ""
        return f"unknown key {loc[-1]!r}{did} (valid: {', '.join(valid)})"
    message = re.sub(r"^(Value|Assertion) error, ", "", error["msg"])
    if kind == "literal_error":
        choices = re.findall(r"'([^']*)'", error.get("ctx", {}).get("expected", ""))
        hint = nearest_name(str(value), choices)
        did = f"; did you mean {hint!r}?" if hint else ""
        return f"unknown value {value!r}{did} (valid: {', '.join(map(repr, choices))})"
    if kind == "missing":
        return "required key is missing"
    if (isinstance(value, (dict, list)) and len(repr(value)) > 60) or \
            str(value) in message or repr(value) in message:
        return message
    return f"{message} (got {value!r})"


def _problem_block(path, problems: list[tuple[int | None, str, str]]) -> InputError:
    head = f"{path}: {len(problems)} problem{'s' if len(problems) != 1 else ''}"
    lines = [head]
    for line, key, text in sorted(problems, key=lambda p: (p[0] is None, p[0] or 0)):
        where = f"line {line}, {key}" if line else key
        lines.append(f"  {where}: {text}")
    return InputError("\n".join(lines))


def _read_yaml(path: Path):
    data, root = read_study_yaml(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: a study file must be a mapping of keys (name, dataset, "
                         f"split, pipelines, ...), got {type(data).__name__}")
    return data, root


def _load(path: Path) -> tuple[StudyConfig, yaml.Node]:
    data, root = _read_yaml(path)
    try:
        return StudyConfig.model_validate(data), root
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            loc = tuple(err["loc"])
            problems.append((_line_of(root, loc), format_key(loc), _describe(err)))
        raise _problem_block(path, problems) from None


def load_study_config(path: str | os.PathLike) -> StudyConfig:
    """Parse a study YAML against the schema (no registry or data checks).

    Raises
    ------
    InputError
        Missing file, YAML syntax error, a file over the limits of
        :mod:`~hybridforce.study.yaml_file`, or schema violations (all in one block).
    """
    return _load(Path(path))[0]


def _check_component(kind: str, name: str, params: dict, key: str, problems: list,
                     lines: dict) -> None:
    try:
        registry.entry(kind, name)
    except InputError as exc:
        problems.append((lines.get(key), key, str(exc)))
        return
    for text in registry.check_params(kind, name, params, f"{kind} {name!r}"):
        problems.append((lines.get(key), f"{key}.{name}", text))


def check_components(cfg: StudyConfig, *, lines: dict | None = None) -> list:
    """Problems with the component names and parameters of ``cfg`` against the registry.

    Returns a list of ``(line or None, key path, message)``.
    """
    lines = lines or {}
    problems: list = []
    for i, p in enumerate(cfg.pipelines):
        base = f"pipelines[{i}]"
        if p.cnn is not None:
            key = f"{base}.cnn.architecture"
            architecture = p.cnn.architecture
            try:
                registry.entry("architecture", architecture)
            except InputError as exc:
                problems.append((lines.get(key), key, str(exc)))
                architecture = registry.names("architecture")[0]  # one estimator class
            for text in registry.check_params("architecture", architecture, p.cnn.params,
                                              "the CNN"):
                problems.append((lines.get(f"{base}.cnn"), f"{base}.cnn", text))
            continue
        for j, stage in enumerate(p.features or []):
            _check_component("feature", stage.name, stage.params, f"{base}.features[{j}]",
                             problems, lines)
        _check_component("estimator", p.estimator.name, p.estimator.params,
                         f"{base}.estimator", problems, lines)
        if p.smoother is not None:
            _check_component("smoother", p.smoother.name, p.smoother.params,
                             f"{base}.smoother", problems, lines)
    return problems


def _key_lines(root, cfg: StudyConfig) -> dict[str, int]:
    lines = {}
    for i, p in enumerate(cfg.pipelines):
        for key in ("estimator", "smoother", "cnn", "features"):
            loc = ("pipelines", i, key)
            lines[format_key(loc)] = _line_of(root, loc)
        for j in range(len(p.features or [])):
            loc = ("pipelines", i, "features", j)
            lines[format_key(loc)] = _line_of(root, loc)
        lines[format_key(("pipelines", i, "cnn", "architecture"))] = _line_of(
            root, ("pipelines", i, "cnn", "architecture"))
    lines["dataset.path"] = _line_of(root, ("dataset", "path"))
    lines["split.path"] = _line_of(root, ("split", "path"))
    return lines


def _split_file_problems(split_path: str, line: int | None) -> list:
    """``split.path`` missing, or not a readable split file (its form only: the indices and
    names are checked against the data set when the study runs)."""
    from hybridforce.data.splits import load_split_file

    if not Path(split_path).exists():
        return [(line, "split.path", f"no such split file {split_path!r} (relative to "
                 f"{Path.cwd()})")]
    try:
        load_split_file(split_path)
    except InputError as exc:
        return [(line, "split.path", str(exc))]
    return []


def _study_grid(cfg: StudyConfig) -> tuple[int, ...] | None:
    """The data set's grid (Z, Y, X) where it is known before the run: the simulation's
    shape, or the shape of an existing data set file."""
    if cfg.dataset.simulate is not None:
        return tuple(int(v) for v in cfg.dataset.simulate.shape)
    if cfg.dataset.path is not None and Path(cfg.dataset.path).is_file():
        from hybridforce.data import load_dataset

        try:
            with load_dataset(cfg.dataset.path) as ds:
                return tuple(int(v) for v in ds.shape)
        except InputError:
            return None              # the run reports the data set's own problem
    return None


def _has_validation_split(cfg: StudyConfig) -> bool | None:
    """Whether the split gives validation samples (None: unknown before the run)."""
    if cfg.split.kind != "file":
        return cfg.split.ratios[1] > 0
    if cfg.split.path is None or not Path(cfg.split.path).exists():
        return None
    from hybridforce.data.splits import load_split_file

    try:
        return bool(load_split_file(cfg.split.path).get("val"))
    except InputError:
        return None


def data_problems(cfg: StudyConfig, lines: dict | None = None) -> list:
    """What cannot run on this study's data and split, found before the run: a CNN's
    ``input_shape`` beyond the grid (area averaging does not upsample), and
    ``std_calibration: validation`` without a validation split (it would be skipped while
    the model said it was applied)."""
    lines = lines or {}
    problems = []
    grid = _study_grid(cfg)
    has_val = _has_validation_split(cfg)
    for i, p in enumerate(cfg.pipelines):
        shape = (p.cnn.params.get("input_shape") if p.cnn is not None else None)
        if grid is not None and isinstance(shape, (list, tuple)) and len(shape) == 3 and \
                any(isinstance(m, int) and m > n for m, n in zip(shape, grid)):
            problems.append((lines.get(f"pipelines[{i}].cnn"), f"pipelines[{i}].cnn",
                             f"input_shape {list(shape)} exceeds the data's grid "
                             f"{list(grid)} along an axis (area averaging does not upsample)"))
        if p.std_calibration == "validation" and has_val is False:
            problems.append((None, f"pipelines[{i}].std_calibration",
                             "'validation' needs validation samples, but the split has none "
                             "(give split.ratios a validation share, or a 'val' list)"))
    return problems


def validate_study_file(path: str | os.PathLike, *, check_data: bool = True) -> StudyConfig:
    """Check a study YAML completely: syntax, schema, component names and parameters, data.

    Parameters
    ----------
    path : str or Path
        The study YAML.
    check_data : bool
        Also require that ``dataset.path`` (when given) exists, and that ``split.path``
        (kind ``file``) is a readable split file.

    Returns
    -------
    StudyConfig

    Raises
    ------
    InputError
        One block listing every problem (file, line, key path, value, choices, nearest).
    """
    path = Path(path)
    cfg, root = _load(path)
    lines = _key_lines(root, cfg)
    problems = check_components(cfg, lines=lines)
    if check_data and cfg.dataset.path is not None and not Path(cfg.dataset.path).is_file():
        problems.append((lines.get("dataset.path"), "dataset.path",
                         f"no such dataset file {cfg.dataset.path!r} (relative to "
                         f"{Path.cwd()})"))
    if check_data and cfg.split.path is not None:
        problems.extend(_split_file_problems(cfg.split.path, lines.get("split.path")))
    problems.extend(data_problems(cfg, lines))
    if problems:
        raise _problem_block(path, problems)
    return cfg


def config_from_dict(data: dict[str, Any], *, source: str = "<dict>") -> StudyConfig:
    """Validate an in-memory configuration (schema and components) like a file."""
    try:
        cfg = StudyConfig.model_validate(data)
    except ValidationError as exc:
        problems = [(None, format_key(tuple(e["loc"])), _describe(e)) for e in exc.errors()]
        raise _problem_block(source, problems) from None
    problems = check_components(cfg) + data_problems(cfg)
    if problems:
        raise _problem_block(source, problems)
    return cfg


def with_cnn_params(cfg: StudyConfig, params: dict[str, Any], *,
                    source: str = "the command line's CNN parameters") -> StudyConfig:
    """``cfg`` with ``params`` set in every CNN pipeline (a command-line override such as
    ``--cnn-memory-format``), checked like the YAML's own parameters.

    Raises
    ------
    InputError
        A value that the CNN estimator refuses on this machine.
    """
    if not params or not any(p.cnn is not None for p in cfg.pipelines):
        return cfg
    doc = cfg.model_dump(mode="json")
    for pipeline in doc["pipelines"]:
        if pipeline.get("cnn") is not None:
            pipeline["cnn"].update(params)
    return config_from_dict(doc, source=source)
