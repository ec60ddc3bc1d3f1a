"""``run_study``: a study YAML in, an output folder of results, models and a report out.

Steps (one function each): validate the file; build or reuse the data set; split it;
compute every distinct feature configuration once per sample, in chunk cells; fit every
pipeline × seed in its own cell; gather the cells' entries into ``results.json``; build the
report. The folder layout is :mod:`hybridforce.results.format`'s.

Every file is written atomically; with ``resume=True`` finished cells are kept (their spec
hash must match and their outputs must be there and readable) and only the rest runs; a
damaged feature chunk is recomputed. Ctrl-C stops the cells, writes ``results.json`` of what
finished (``study.status = "interrupted"``) and re-raises.

One run at a time writes a folder (:mod:`hybridforce.study.lock`). The data set file is
identified when the study starts (:mod:`hybridforce.study.inputs`, recorded in
``inputs.json``); if it changed since the previous run of the folder, or changes while the
study runs, the study stops with a :class:`~hybridforce.study.inputs.DatasetChangedError`
rather than mix two data sets.
"""

from __future__ import annotations

import itertools
import logging
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import yaml

from hybridforce.atomic import atomic_write_json, atomic_write_text
from hybridforce.errors import InputError
from hybridforce.jsonfile import read_json_file
from hybridforce.metrics import mean_absolute_error
from hybridforce.results import entries
from hybridforce.results.format import (
    CELLS_DIR,
    CONFIG_FILE,
    ENVIRONMENT_FILE,
    FEATURES_DIR,
    INPUTS_FILE,
    LOCK_FILE,
    LOG_FILE,
    MODELS_DIR,
    PREDICTIONS_DIR,
    run_name,
)
from hybridforce.serialization import config_hash
from hybridforce.study.cells import (
    feature_cell,
    feature_chunk_problem,
    pipeline_cell,
    saved_outputs_problem,
    target_values,
)
from hybridforce.study.data import prepare_dataset, split_indices
from hybridforce.study.executors import CellDiedError, make_executor
from hybridforce.study.inputs import (
    check_dataset_unchanged,
    dataset_identity,
    stat_unchanged,
)
from hybridforce.study.lock import study_lock
from hybridforce.study.schema import StudyConfig
from hybridforce.study.validation import validate_study_file, with_cnn_params

__all__ = ["run_study", "label_noise_mae_mN"]

logger = logging.getLogger(__name__)

_SUBDIRS = (PREDICTIONS_DIR, MODELS_DIR, FEATURES_DIR, CELLS_DIR)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


@dataclass
class _Study:
    """One study run in progress: configuration, data, split and the results so far."""

    cfg: StudyConfig
    file: Path
    out: Path
    started: str
    ds_path: Path | None = None
    ds: object = None
    contract: object = None
    split: dict = field(default_factory=dict)
    train_order: np.ndarray | None = None
    sections: dict = field(default_factory=dict)
    specs: list = field(default_factory=list)
    entries: dict = field(default_factory=dict)
    identity: dict = field(default_factory=dict)
    #: feature chunk file -> why its cell's worker died (pipelines using it fail)
    lost_features: dict = field(default_factory=dict)


def _attach_log(out: Path):
    """Log into ``out/study.log``; returns a function that detaches it again.

    The file gets what the ``hybridforce`` logger lets through: INFO and up by default
    (also for library use with no logging configured), warnings only under ``-q``.
    """
    handler = logging.FileHandler(out / LOG_FILE, encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("hybridforce")
    level = root.level
    root.addHandler(handler)
    if level == logging.NOTSET:
        root.setLevel(logging.INFO)

    def detach():
        root.removeHandler(handler)
        root.setLevel(level)
        handler.close()

    return detach


def _create_out(out: Path) -> None:
    """The output folder exists (to hold the lock) or an InputError says why it cannot."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out names a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None


def _prepare_out(out: Path, resume: bool, name: str) -> None:
    """Under the folder's lock: refuse a used folder without ``resume``, and one that holds
    another study (by its name) with it; make the subfolders."""
    if not resume and any(p.name != LOCK_FILE for p in out.iterdir()):
        raise InputError(f"{out}: output folder exists and is not empty; rerun with --resume "
                         "to continue it or choose another --out")
    earlier = _earlier_study_name(out)
    if resume and earlier is not None and earlier != name:
        raise InputError(f"{out}: holds the study {earlier!r}, not {name!r}; --resume "
                         "continues the same study (choose another --out)")
    try:
        for sub in _SUBDIRS:
            (out / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None


def _earlier_study_name(out: Path) -> str | None:
    """The name in the folder's resolved configuration, or None (none there, unreadable;
    read with the study files' limits)."""
    from hybridforce.study.yaml_file import read_study_yaml

    if not (out / CONFIG_FILE).is_file():
        return None
    try:
        doc, _ = read_study_yaml(out / CONFIG_FILE)
    except InputError:
        return None
    return str(doc["name"]) if isinstance(doc, dict) and "name" in doc else None


def label_noise_mae_mN(ds) -> float | None:
    """MAE (mN) of the labels against the noise-free forces, where the data set has both.

    The floor that no estimator scored against the labels can beat (sensor noise,
    quantisation, drift); None for data without noise-free forces (real recordings).
    """
    mae = mean_absolute_error(ds.forces_clean, ds.forces)
    return None if mae is None else 1e3 * mae


# -- step 1: data and split ------------------------------------------------------------------
def _load_data(study: _Study) -> None:
    from hybridforce.data import load_dataset
    from hybridforce.pipeline import InputContract

    cfg = study.cfg
    study.ds_path = prepare_dataset(cfg.dataset)
    ds = study.ds = load_dataset(study.ds_path)
    study.identity = _recorded_identity(study.out, study.ds_path, ds.fingerprint)
    study.contract = InputContract.of_dataset(ds, cfg.target)
    y = target_values(ds, study.contract.target)
    unlabelled = int(np.isnan(y).any(axis=1).sum())
    if unlabelled:
        raise InputError(f"{study.ds_path}: {unlabelled} of {len(ds)} samples have no "
                         f"{cfg.target} label (NaN); a study needs every sample labelled")
    train, val, test = split_indices(ds, cfg.split)
    study.split = {"train": train, "val": val, "test": test}
    # nested training subsets (data efficiency): prefixes of one fixed shuffle
    study.train_order = np.random.default_rng(cfg.split.seed).permutation(train)
    study.sections["split"] = {
        "kind": cfg.split.kind, "ratios": list(cfg.split.ratios), "seed": cfg.split.seed,
        "n_train": int(train.size), "n_val": int(val.size), "n_test": int(test.size),
        "test_subjects": sorted(int(s) for s in np.unique(ds.subjects[test])),
        "file": None, "file_sha256": None,
    }
    if cfg.split.kind == "file":  # a published split: which file, byte for byte
        from hybridforce.study.inputs import file_sha256

        study.sections["split"].update(ratios=None, file=cfg.split.path,
                                       file_sha256=file_sha256(cfg.split.path))
    study.sections["dataset"] = _dataset_section(study, y)
    study.sections["target"] = study.contract.target.describe()


def _recorded_identity(out: Path, ds_path: Path, fingerprint: str) -> dict:
    """The identity of the data set file (:mod:`~hybridforce.study.inputs`), compared with
    the one an earlier run of this folder read, then recorded in ``inputs.json``.

    The file is hashed unless the earlier record of the same path still matches its size and
    modification time.

    Raises
    ------
    DatasetChangedError
        The same file as in the earlier run, but changed since (size or content).
    """
    path = out / INPUTS_FILE
    earlier = None
    if path.is_file():
        try:
            earlier = read_json_file(path, what="record of the study's inputs").get("dataset")
        except (InputError, AttributeError) as exc:
            logger.warning("%s is unreadable (%s); recording the data set anew", path, exc)
    identity = None
    if isinstance(earlier, dict) and earlier.get("path") == str(ds_path):
        check_dataset_unchanged(earlier, when=f"since the previous run of {out}")
        identity = earlier if stat_unchanged(earlier) else None
    elif isinstance(earlier, dict):
        logger.info("the data set is now %s (was %s)", ds_path, earlier.get("path"))
    identity = identity or dataset_identity(ds_path, fingerprint)
    atomic_write_json(path, {"dataset": identity})
    return identity


def _dataset_section(study: _Study, y: np.ndarray) -> dict:
    ds, cfg, target = study.ds, study.cfg, study.contract.target
    f = ds.forces * 1e3
    scales = np.array([target.report_scale(k) for k in range(target.n_columns)])
    source = ds.source or ("simulator:" + cfg.dataset.simulate.preset
                           if cfg.dataset.simulate else "file")
    return {
        "source": source, "path": str(study.ds_path), "fingerprint": ds.fingerprint,
        "n_samples": len(ds), "n_references": ds.n_references,
        "n_subjects": int(len(np.unique(ds.subjects))),
        "shape": list(ds.shape), "spacing_mm": list(ds.spacing_mm),
        "force_mean_mN": np.nanmean(f, axis=0).tolist() if np.isfinite(f).any() else None,
        "force_std_mN": np.nanstd(f, axis=0).tolist() if np.isfinite(f).any() else None,
        "force_min_mN": np.nanmin(f, axis=0).tolist() if np.isfinite(f).any() else None,
        "force_max_mN": np.nanmax(f, axis=0).tolist() if np.isfinite(f).any() else None,
        "target_mean": (y.mean(axis=0) * scales).tolist(),
        "target_std": (y.std(axis=0) * scales).tolist(),
        "has_sequences": bool(np.any(ds.sequences >= 0)),
        "label_noise_mae_mN": label_noise_mae_mN(ds),
    }


# -- step 2: features ------------------------------------------------------------------------
def _stage_key(stage_spec, study: _Study) -> str:
    """The feature stage's chunk-file key: its parameters and the data set's content (the
    file's SHA-256: a copy whose volumes were edited keeps the HDF5 file's uid)."""
    from hybridforce.features.cache import FEATURES_VERSION

    stage = {"name": stage_spec.name, "params": stage_spec.params}
    key = config_hash([stage, study.ds.fingerprint, study.identity.get("sha256"),
                       list(study.ds.spacing_mm), FEATURES_VERSION])
    return f"{stage_spec.name}-{key}"


def _feature_jobs(study: _Study) -> tuple[list[dict], dict[str, list[str]]]:
    """Chunk specs still to compute, and every stage's chunk files."""
    cfg, ds, chunk = study.cfg, study.ds, study.cfg.executor.feature_chunk
    stages = {_stage_key(s, study): {"name": s.name, "params": s.params}
              for p in cfg.pipelines for s in p.features or []}
    n = len(ds)
    jobs, files = [], {}
    for key, stage in stages.items():
        files[key] = []
        for c, start in enumerate(range(0, n, chunk)):
            file = study.out / FEATURES_DIR / key / f"chunk-{c:04d}.npz"
            files[key].append(str(file))
            indices = list(range(start, min(start + chunk, n)))
            if file.is_file():
                problem = feature_chunk_problem(file, indices)
                if problem is None:
                    continue
                logger.warning("%s: %s; recomputing it", file, problem)
                file.unlink()
            jobs.append({"dataset": str(study.ds_path), "dataset_identity": study.identity,
                         "indices": indices, "stage": stage,
                         "spacing_mm": list(ds.spacing_mm), "file": str(file)})
    return jobs, files


def _feature_died(spec: dict, reason: str) -> dict:
    """The result of a feature cell whose worker died: its chunk is missing."""
    return {"file": spec["file"], "died": reason}


def _compute_features(study: _Study, pool) -> dict[str, list[str]]:
    jobs, files = _feature_jobs(study)
    logger.info("features: %d chunk cells to compute", len(jobs))
    for _, result in pool.run(feature_cell, jobs, desc="features", on_death=_feature_died):
        if "died" in result:
            logger.error("feature chunk %s lost: %s", result["file"], result["died"])
            study.lost_features[result["file"]] = result["died"]
            continue
        logger.debug("feature chunk %s: %d pairs in %.2f s", result["file"], result["n"],
                     result["time_s"])
    return files


# -- step 3: pipeline cells ------------------------------------------------------------------
def _cell_spec(study: _Study, p, repeat: int, seed: int, files, subset=None) -> dict:
    """The spec of one pipeline cell; ``subset``: the training pairs of a data-efficiency
    run (the first ``subset`` of a fixed shuffle of the training split: nested sets)."""
    cfg, ds = study.cfg, study.ds
    description = p.model_dump(mode="json")
    run = run_name(p.name, repeat, subset)
    split = {k: v.tolist() for k, v in study.split.items()}
    if subset is not None:
        split["train"] = study.train_order[:subset].tolist()
    spec = {
        "run": run, "out": str(study.out), "dataset": str(study.ds_path),
        "dataset_identity": study.identity, "pipeline": description, "seed": seed,
        "contract": study.contract.to_dict(),
        "split": split,
        "feature_files": [files[_stage_key(s, study)] for s in p.features or []],
        "latency_pairs": cfg.metrics.latency_pairs,
        "coverage_sigma": cfg.metrics.coverage_sigma,
        "streaming": bool(np.any(ds.sequences >= 0)),
        "entry": {**entries.entry_head(description, repeat, seed, subset),
                  "components": _component_sources(description)},
        "marker": str(study.out / CELLS_DIR / f"{run}.json"),
    }
    spec["key"] = config_hash({k: spec[k] for k in ("pipeline", "seed", "split", "contract",
                                                    "latency_pairs", "coverage_sigma",
                                                    "dataset")}
                              | {"fingerprint": ds.fingerprint,
                                 "content_sha256": study.identity.get("sha256")})
    return spec


def _component_sources(description: dict) -> list[dict]:
    """Kind, name, package and version of every component of a pipeline description."""
    from hybridforce.pipeline import registry

    named = [("feature", s["name"]) for s in description.get("features") or []]
    named += [(kind, description[kind]["name"]) for kind in ("estimator", "smoother")
              if description.get(kind)]
    if description.get("cnn"):
        named.append(("architecture", description["cnn"]["architecture"]))
    out = []
    for kind, name in named:
        item = registry.entry(kind, name)
        out.append({"kind": kind, "name": name, "package": item.package,
                    "version": item.version})
    return out


def _subset_sizes(study: _Study) -> list[int]:
    """Training-set sizes of the data-efficiency runs, below the whole split, ascending."""
    n_train = int(study.split["train"].size)
    sizes = {n_train if s == "all" else int(s) for s in study.cfg.train_sizes or []}
    too_big = sorted(s for s in sizes if s > n_train)
    if too_big:
        logger.warning("train_sizes %s exceed the %d training pairs; fitting on all of them",
                       too_big, n_train)
    return sorted(s for s in sizes if s < n_train)


def _finished_entry(spec: dict, out: Path) -> dict | None:
    """The entry of a cell finished earlier with this spec and outputs intact, else None."""
    marker = Path(spec["marker"])
    if not marker.is_file():
        return None
    try:
        cell = read_json_file(marker, what="done marker")
    except InputError as exc:
        logger.warning("%s; refitting %s", exc, spec["run"])
        return None
    cell = cell if isinstance(cell, dict) else {}
    entry = cell.get("entry") if isinstance(cell, dict) else None
    if cell.get("key") != spec["key"] or not isinstance(entry, dict) \
            or entry.get("status") != "done":
        logger.info("%s: configuration changed or run failed; refitting", spec["run"])
        return None
    problem = saved_outputs_problem(out, entry)
    if problem:
        logger.warning("%s: finished earlier, but %s; refitting", spec["run"], problem)
        return None
    return entry


def _pipeline_jobs(study: _Study, files, resume: bool) -> list[dict]:
    """Specs of every pipeline × seed (kept on ``study``); returns those still to run."""
    todo = []
    sizes = [None, *_subset_sizes(study)]
    for p in study.cfg.pipelines:
        for (repeat, seed), subset in itertools.product(enumerate(study.cfg.run_seeds), sizes):
            spec = _cell_spec(study, p, repeat, seed, files, subset)
            study.specs.append(spec)
            entry = _finished_entry(spec, study.out) if resume else None
            if entry is not None:
                study.entries[spec["run"]] = entry
            else:
                todo.append(spec)
    # the longest cells (CNN training) first, so the others fill the remaining workers
    todo.sort(key=lambda s: s["entry"]["kind"] != "cnn")
    return todo


def _failed_cell(spec: dict, reason: str) -> dict:
    """Record a pipeline cell that could not finish (its worker died, or a feature chunk it
    reads was lost) as failed, with its marker, so that ``--resume`` runs it again."""
    entry = entries.failed_entry(spec["entry"], CellDiedError(reason))
    atomic_write_json(Path(spec["marker"]), {"key": spec["key"], "entry": entry})
    return entry


def _fit_pipelines(study: _Study, pool, files, resume: bool) -> None:
    todo = _pipeline_jobs(study, files, resume)
    logger.info("pipelines: %d cells to run, %d already finished", len(todo),
                len(study.entries))
    runnable = []
    for spec in todo:
        lost = [study.lost_features[f] for group in spec["feature_files"] for f in group
                if f in study.lost_features]
        if lost:
            entry = _failed_cell(spec, f"a feature cell it needs was lost: {lost[0]}")
            study.entries[spec["run"]] = entry
            _log_entry(entry)
        else:
            runnable.append(spec)
    todo = runnable
    try:
        for i, entry in pool.run(pipeline_cell, todo, desc="pipelines",
                                 on_death=_failed_cell):
            study.entries[todo[i]["run"]] = entry
            _log_entry(entry)
    except KeyboardInterrupt:
        logger.warning("interrupted: writing the results of %d finished runs",
                       len(study.entries))
        _write_results(study, None, "interrupted")
        raise


# -- step 4: results and report --------------------------------------------------------------
def _verdict_groups(study: _Study) -> tuple[np.ndarray | None, str]:
    """Group label of every sample for the grouped bootstrap: the unit the split dealt out
    whole (subjects, sequences, references), else None (samples resampled alone)."""
    kind = study.cfg.split.kind
    labels = {"subject": "subjects", "sequence": "sequences",
              "reference": "reference_index"}.get(kind)
    if labels is None or study.ds is None:
        return None, "samples"
    return np.asarray(getattr(study.ds, labels)), kind


def _verdicts(study: _Study) -> dict | None:
    """The study's verdicts (:mod:`hybridforce.results.comparison`), or None if they
    cannot be computed (logged; the results are kept either way)."""
    from hybridforce.results import load_study_results
    from hybridforce.results.comparison import study_verdicts

    groups, resampling = _verdict_groups(study)
    try:
        return study_verdicts(load_study_results(study.out), groups=groups,
                              resampling=resampling, seed=int(study.cfg.split.seed))
    except (InputError, ValueError) as exc:
        logger.warning("no verdicts: %s", exc)
        return None


def _write_results(study: _Study, finished: str | None, status: str,
                   verdicts: dict | None = None) -> Path:
    cfg = study.cfg
    study_section = {"name": cfg.name, "description": cfg.description,
                     "config_file": str(study.file), "started": study.started,
                     "finished": finished, "status": status,
                     "metrics_table": list(cfg.metrics.table)}
    pipelines = [study.entries[s["run"]] for s in study.specs if s["run"] in study.entries]
    document = entries.results_document(
        study=study_section, dataset=study.sections["dataset"],
        target=study.sections["target"], split=study.sections["split"],
        environment=study.sections["environment"], pipelines=pipelines, verdicts=verdicts)
    return entries.write_results(study.out, document)


def _resolved_config(cfg: StudyConfig, file: Path, ds_path: Path, executor) -> str:
    """The configuration as run, every default filled in; a valid study file itself."""
    doc = cfg.model_dump(mode="json")
    described = executor.describe()
    doc["executor"]["kind"] = described["kind"]
    if described.get("scheduler"):
        doc["executor"]["scheduler"] = described["scheduler"]
    header = (f"# Resolved configuration of {file} ({_now()})\n"
              f"# data set file: {ds_path}\n")
    return header + yaml.safe_dump(doc, sort_keys=False)


def _finish(study: _Study) -> Path:
    from hybridforce.results import format_results, load_study_results

    _write_results(study, _now(), "complete")
    path = _write_results(study, _now(), "complete", _verdicts(study))
    logger.info("wrote %s", path)
    logger.info("\n%s", format_results(load_study_results(study.out)))
    if study.cfg.report.enabled:
        try:
            _write_example_pair(study)
        except Exception as exc:  # noqa: BLE001 - an illustration must not fail a study
            logger.warning("no example pair for the report: %s: %s", type(exc).__name__, exc)
        _build_report(study.out)
    return path


def run_study(file: str | os.PathLike, out: str | os.PathLike | None = None, resume: bool = False,
              executor: str | None = None, scheduler: str | None = None,
              cnn_params: dict | None = None) -> Path:
    """Run the study described by a YAML file; returns the output folder.

    Parameters
    ----------
    file : str or Path
        Study YAML (see :mod:`hybridforce.study.schema`, ``hybridforce study init``).
    out : str or Path, optional
        Output folder (default ``reports/<name>``).
    resume : bool
        Continue a previous run in ``out``: finished cells are not recomputed.
    executor : {"local", "dask"}, optional
        Override the YAML's ``executor.kind``.
    scheduler : str, optional
        Dask scheduler address (implies ``executor="dask"``).
    cnn_params : dict, optional
        Parameters set in every CNN pipeline over the YAML's (``{"memory_format":
        "contiguous"}``: ``--cnn-memory-format``).

    Raises
    ------
    InputError
        Bad study file, missing data, or an existing output folder without ``resume``.
    """
    file = Path(file)
    cfg = with_cnn_params(validate_study_file(file), cnn_params or {})
    return run_config(cfg, file, out=out, resume=resume, executor=executor,
                      scheduler=scheduler)


def run_config(cfg: StudyConfig, source: str | os.PathLike, *,
               out: str | os.PathLike | None = None, resume: bool = False,
               executor: str | None = None, scheduler: str | None = None) -> Path:
    """Run a validated configuration (:func:`run_study` without the file); ``source`` names
    where it came from (a YAML file, ``"<python>"``) in the results and the log."""
    out = Path(out) if out is not None else Path("reports") / cfg.name
    _create_out(out)
    with study_lock(out):
        _prepare_out(out, resume, cfg.name)
        _run_locked(_Study(cfg=cfg, file=Path(source), out=out, started=_now()), resume,
                    executor, scheduler)
    return out


def _run_locked(study: _Study, resume: bool, executor: str | None,
                scheduler: str | None) -> None:
    """The steps of :func:`run_study`, holding the output folder's lock."""
    from hybridforce.environment import environment

    cfg, out = study.cfg, study.out
    detach_log = _attach_log(out)
    try:
        logger.info("study %s: %d pipelines x %d repeats -> %s", cfg.name, len(cfg.pipelines),
                    len(cfg.run_seeds), out)
        _load_data(study)
        env = study.sections["environment"] = environment()
        atomic_write_json(out / ENVIRONMENT_FILE, env)
        with make_executor(cfg.executor, kind=executor, scheduler=scheduler) as pool:
            env["executor"] = pool.describe()
            atomic_write_text(out / CONFIG_FILE, _resolved_config(cfg, study.file,
                                                                  study.ds_path, pool))
            files = _compute_features(study, pool)
            check_dataset_unchanged(study.identity, when="while the study ran")
            _fit_pipelines(study, pool, files, resume)
        check_dataset_unchanged(study.identity, when="while the study ran")
        _finish(study)
    finally:
        if study.ds is not None:
            study.ds.close()
        detach_log()


def _log_entry(entry: dict) -> None:
    if entry["status"] != "done":
        logger.error("%s failed: %s", entry["run"], entry.get("error"))
        return
    test = (entry.get("metrics") or {}).get("test") or {}
    errors = [f"MAE {value:.2f} {key[4:]}" for key, value in test.items()
              if key.startswith("mae_") and not key.startswith(("mae_std", "mae_per"))
              and value is not None]
    acc = test.get("acc")
    logger.info("%s: test %s, aCC %s, trained in %.1f s", entry["run"],
                ", ".join(errors) or "-", "-" if acc is None else f"{acc:.3f}",
                entry["train_time_s"])


def _flow_stage(study: _Study, done: list[dict]):
    """``(run, stage)``: the feature stage of the best finished pipeline that computes a
    3D optical flow, loaded from its saved model (its spacing and flow parameters), or
    None when no pipeline computes one."""
    from hybridforce.pipeline import ForcePipeline

    hybrids = [e for e in done if e["kind"] == "hybrid" and e.get("model")]
    for entry in sorted(hybrids, key=lambda e: e["metrics"]["test"].get(
            study.contract.target.headline) or np.inf):
        if not entry.get("features"):
            continue
        pipe = ForcePipeline.load(study.out / entry["model"], contract=study.contract)
        for stage in pipe.features:
            if getattr(stage, "computes_flow", False):
                return entry["run"], stage
    return None


def _write_example_pair(study: _Study) -> None:
    """``example_pair.npz`` for the report: the first test pair, the flow of the best
    pipeline that computes one (by that pipeline's own feature stage: its spacing and flow
    parameters, so the page shows what a pipeline saw) and the best estimate."""
    from hybridforce.atomic import atomic_savez
    from hybridforce.features.surfaces import surface_depth_map
    from hybridforce.results.format import EXAMPLE_PAIR_FILE

    out, ds, test = study.out, study.ds, study.split["test"]
    if test.size == 0 or (out / EXAMPLE_PAIR_FILE).is_file() or study.contract.target.name \
            != "force":
        return
    done = [study.entries[s["run"]] for s in study.specs
            if study.entries.get(s["run"], {}).get("status") == "done"]
    found = _flow_stage(study, done)
    if found is None:
        logger.info("no pipeline computes an optical flow: the report shows no example flow")
        return
    flow_run, stage = found
    i = int(test[0])
    pair = ds[i]
    flow, _ = stage.displacement(pair.reference, pair.deformed)
    arrays = {"reference": pair.reference, "deformed": pair.deformed, "flow": flow,
              "flow_pipeline": np.asarray(flow_run),
              "spacing_mm": np.asarray(ds.spacing_mm), "force_N": pair.force,
              "depth_reference": surface_depth_map(pair.reference),
              "depth_deformed": surface_depth_map(pair.deformed)}
    if done:
        best = min(done, key=lambda e: e["metrics"]["test"]["mae_mN"])
        with np.load(out / best["predictions"]) as z:
            row = np.flatnonzero(z["index"] == i)
            if row.size:
                arrays["force_pred_N"] = z["y_pred"][row[0]]
                arrays["pipeline"] = np.asarray(best["run"])
    atomic_savez(out / EXAMPLE_PAIR_FILE, **arrays)


def _build_report(out: Path) -> None:
    try:
        from hybridforce.report import build_report

        logger.info("wrote %s", build_report(out))
    except Exception as exc:  # noqa: BLE001 - the report must never lose the results
        logger.error("report failed (results are kept; rebuild with 'hybridforce report "
                     "%s'): %s: %s", out, type(exc).__name__, exc)
