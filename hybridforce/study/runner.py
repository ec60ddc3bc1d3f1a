"""``run_study``: a study YAML in, an output folder of results, models and a report out.

Steps: validate the file; build or reuse the data set; split it; compute every distinct
feature configuration once per sample, in chunk cells; fit every pipeline × seed in its own
cell; gather the cells' entries into ``results.json``; build the report. Output folder::

    results.json            schema "hybridforce.results", version 1
    predictions/<run>.npz   index, split, y_true, y_pred [, y_std, time_s, sequence, y_smooth ...]
    models/<run>/           ForcePipeline.save (pipeline.json + estimator/)
    features/<stage>-<hash>/chunk-<k>.npz   the shared feature cache
    cells/<run>.json        done marker of each pipeline cell (spec hash + entry)
    config.yaml             the resolved configuration
    environment.json        versions, CPU, GPU (hybridforce.benchmarks.environment)
    study.log               the log of every run of this study
    report.pdf              hybridforce.report.build_report

``<run>`` is the pipeline name, suffixed ``.r<k>`` for repeat k > 0. Every file is written
atomically; with ``resume=True`` finished cells are kept (their spec hash must match) and
only the rest runs. Ctrl-C stops the cells, writes ``results.json`` of what finished
(``study.status = "interrupted"``) and re-raises.
"""

from __future__ import annotations

import logging
import os
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import yaml

from hybridforce.errors import InputError
from hybridforce.study.cells import atomic_write_json, feature_cell, pipeline_cell
from hybridforce.study.data import config_hash, prepare_dataset, split_indices
from hybridforce.study.executors import make_executor
from hybridforce.study.schema import StudyConfig
from hybridforce.study.validation import validate_study_file

__all__ = ["run_study", "RESULTS_SCHEMA", "RESULTS_SCHEMA_VERSION", "run_name"]

logger = logging.getLogger(__name__)

RESULTS_SCHEMA = "hybridforce.results"
RESULTS_SCHEMA_VERSION = 1
_SUBDIRS = ("predictions", "models", "features", "cells")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def run_name(pipeline: str, repeat: int) -> str:
    """File name of one run: the pipeline name, suffixed ``.r<k>`` for repeat k > 0."""
    return pipeline if repeat == 0 else f"{pipeline}.r{repeat}"


def _attach_log(out: Path):
    """Log into ``out/study.log``; returns a function that detaches it again.

    The file gets what the ``hybridforce`` logger lets through: INFO and up by default
    (also for library use with no logging configured), warnings only under ``-q``.
    """
    handler = logging.FileHandler(out / "study.log", encoding="utf-8")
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


def _prepare_out(out: Path, resume: bool) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: --out names a file, not a folder")
    if out.exists() and not resume and any(out.iterdir()):
        raise InputError(f"{out}: output folder exists and is not empty; rerun with --resume "
                         "to continue it or choose another --out")
    try:
        for sub in _SUBDIRS:
            (out / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{out}: cannot create the output folder ({exc.strerror})") from None


def label_noise_mae_mN(ds) -> float | None:
    """MAE (mN) of the labels against the noise-free forces, where the data set has both.

    The floor that no estimator scored against the labels can beat (sensor noise,
    quantisation, drift); None for data without noise-free forces (real recordings).
    """
    clean = ds.forces_clean
    known = np.isfinite(clean).all(axis=1) & np.isfinite(ds.forces).all(axis=1)
    if not known.any():
        return None
    return float(np.abs(ds.forces[known] - clean[known]).mean() * 1e3)


def _dataset_summary(ds, path: Path, cfg: StudyConfig) -> dict:
    f = ds.forces * 1e3
    return {
        "source": ds.source or ("simulator:" + cfg.dataset.simulate.preset
                                if cfg.dataset.simulate else "file"),
        "path": str(path),
        "n_samples": len(ds),
        "n_references": ds.n_references,
        "n_subjects": int(len(np.unique(ds.subjects))),
        "shape": list(ds.shape),
        "spacing_mm": list(ds.spacing_mm),
        "force_mean_mN": f.mean(axis=0).tolist(),
        "force_std_mN": f.std(axis=0).tolist(),
        "force_min_mN": f.min(axis=0).tolist(),
        "force_max_mN": f.max(axis=0).tolist(),
        "has_sequences": bool(np.any(ds.sequences >= 0)),
        "label_noise_mae_mN": label_noise_mae_mN(ds),
    }


def _feature_jobs(cfg, ds, ds_path, out, chunk):
    """Chunk specs of every distinct feature stage, and each stage's chunk files."""
    stages = {}
    for p in cfg.pipelines:
        for s in p.features or []:
            stages[_stage_key(s, ds)] = {"name": s.name, "params": s.params}
    n = len(ds)
    jobs, files = [], {}
    for key, stage in stages.items():
        files[key] = []
        for c, start in enumerate(range(0, n, chunk)):
            file = out / "features" / key / f"chunk-{c:04d}.npz"
            files[key].append(str(file))
            if not file.is_file():
                jobs.append({"dataset": str(ds_path), "indices": list(range(start,
                             min(start + chunk, n))), "stage": stage,
                             "spacing_mm": list(ds.spacing_mm), "file": str(file)})
    return stages, jobs, files


def _stage_key(stage_spec, ds) -> str:
    stage = {"name": stage_spec.name, "params": stage_spec.params}
    from hybridforce.features.cache import FEATURES_VERSION

    key = config_hash([stage, ds.fingerprint, list(ds.spacing_mm), FEATURES_VERSION])
    return f"{stage_spec.name}-{key}"


def _pipeline_jobs(cfg, ds, ds_path, out, split, files, resume):
    """Specs of every pipeline × seed, the ones still to run, and the finished entries."""
    import json

    streaming = bool(np.any(ds.sequences >= 0))
    specs, todo, done = [], [], {}
    for p in cfg.pipelines:
        for repeat, seed in enumerate(cfg.run_seeds):
            run = run_name(p.name, repeat)
            entry = {
                "name": p.name, "run": run, "kind": p.kind, "description": p.description,
                "features": [s.name for s in p.features or []],
                "estimator": (p.estimator.name if p.estimator is not None
                              else f"cnn:{p.cnn.architecture}"),
                "smoother": p.smoother.name if p.smoother is not None else None,
                "repeat": repeat, "seed": seed,
                "predictions": f"predictions/{run}.npz", "model": f"models/{run}",
            }
            spec = {
                "run": run, "out": str(out), "dataset": str(ds_path),
                "pipeline": p.model_dump(mode="json"), "seed": seed,
                "split": {k: v.tolist() for k, v in split.items()},
                "feature_files": [files[_stage_key(s, ds)] for s in p.features or []],
                "latency_pairs": cfg.metrics.latency_pairs,
                "coverage_sigma": cfg.metrics.coverage_sigma,
                "streaming": streaming, "entry": entry,
                "marker": str(out / "cells" / f"{run}.json"),
            }
            spec["key"] = config_hash({k: spec[k] for k in ("pipeline", "seed", "split",
                                       "latency_pairs", "coverage_sigma", "dataset")}
                                      | {"fingerprint": ds.fingerprint})
            specs.append(spec)
            marker = Path(spec["marker"])
            if resume and marker.is_file():
                try:
                    cell = json.loads(marker.read_text())
                except (OSError, json.JSONDecodeError):
                    cell = {}
                if cell.get("key") == spec["key"] and cell.get("entry", {}).get("status") \
                        == "done":
                    done[run] = cell["entry"]
                    continue
                logger.info("%s: configuration changed or run failed; refitting", run)
            todo.append(spec)
    # the longest cells (CNN training) first, so the others fill the remaining workers
    todo.sort(key=lambda s: s["entry"]["kind"] != "cnn")
    return specs, todo, done


def _write_results(out, cfg, file, started, finished, status, dataset, split_info, env,
                   specs, entries) -> Path:
    pipelines = [entries[s["run"]] for s in specs if s["run"] in entries]
    doc = {
        "schema": RESULTS_SCHEMA,
        "schema_version": RESULTS_SCHEMA_VERSION,
        "study": {"name": cfg.name, "description": cfg.description,
                  "config_file": str(file), "started": started, "finished": finished,
                  "status": status, "metrics_table": list(cfg.metrics.table)},
        "dataset": dataset,
        "split": split_info,
        "environment": env,
        "pipelines": pipelines,
    }
    path = out / "results.json"
    atomic_write_json(path, doc)
    return path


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


def run_study(file: str | os.PathLike, out: str | os.PathLike | None = None, resume: bool = False,
              executor: str | None = None, scheduler: str | None = None) -> Path:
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

    Raises
    ------
    InputError
        Bad study file, missing data, or an existing output folder without ``resume``.
    """
    from hybridforce.benchmarks import environment
    from hybridforce.data import load_dataset

    file = Path(file)
    cfg = validate_study_file(file)
    out = Path(out) if out is not None else Path("reports") / cfg.name
    _prepare_out(out, resume)
    detach_log = _attach_log(out)
    started = _now()
    try:
        logger.info("study %s: %d pipelines x %d repeats -> %s", cfg.name, len(cfg.pipelines),
                    len(cfg.run_seeds), out)
        ds_path = prepare_dataset(cfg.dataset)
        ds = load_dataset(ds_path)
        unlabelled = int(np.isnan(ds.forces).any(axis=1).sum())
        if unlabelled:
            raise InputError(f"{ds_path}: {unlabelled} of {len(ds)} samples have no force "
                             "label (NaN); a study needs every sample labelled")
        train, val, test = split_indices(ds, cfg.split)
        split = {"train": train, "val": val, "test": test}
        split_info = {
            "kind": cfg.split.kind, "ratios": list(cfg.split.ratios), "seed": cfg.split.seed,
            "n_train": int(train.size), "n_val": int(val.size), "n_test": int(test.size),
            "test_subjects": sorted(int(s) for s in np.unique(ds.subjects[test])),
        }
        dataset = _dataset_summary(ds, ds_path, cfg)
        env = environment()
        atomic_write_json(out / "environment.json", env)
        with make_executor(cfg.executor, kind=executor, scheduler=scheduler) as pool:
            env["executor"] = pool.describe()
            tmp = out / ".config.yaml.tmp"
            tmp.write_text(_resolved_config(cfg, file, ds_path, pool))
            os.replace(tmp, out / "config.yaml")

            _, feature_jobs, files = _feature_jobs(cfg, ds, ds_path, out,
                                                   cfg.executor.feature_chunk)
            logger.info("features: %d chunk cells to compute", len(feature_jobs))
            for _, result in pool.run(feature_cell, feature_jobs, desc="features"):
                logger.debug("feature chunk %s: %d pairs in %.2f s", result["file"],
                             result["n"], result["time_s"])

            specs, todo, entries = _pipeline_jobs(cfg, ds, ds_path, out, split, files,
                                                  resume)
            logger.info("pipelines: %d cells to run, %d already finished", len(todo),
                        len(entries))
            try:
                for i, entry in pool.run(pipeline_cell, todo, desc="pipelines"):
                    entries[todo[i]["run"]] = entry
                    _log_entry(entry)
            except KeyboardInterrupt:
                logger.warning("interrupted: writing the results of %d finished runs",
                               len(entries))
                _write_results(out, cfg, file, started, None, "interrupted", dataset,
                               split_info, env, specs, entries)
                raise
        path = _write_results(out, cfg, file, started, _now(), "complete", dataset,
                              split_info, env, specs, entries)
        logger.info("wrote %s", path)
        logger.info("\n%s", format_results_table(path))
        if cfg.report.enabled:
            try:
                _write_example_pair(out, ds, test, specs, entries)
            except Exception as exc:  # noqa: BLE001 - an illustration must not fail a study
                logger.warning("no example pair for the report: %s: %s",
                               type(exc).__name__, exc)
            _build_report(out)
    finally:
        detach_log()
    return out


def _log_entry(entry: dict) -> None:
    if entry["status"] != "done":
        logger.error("%s failed: %s", entry["run"], entry.get("error"))
        return
    test = (entry.get("metrics") or {}).get("test") or {}
    logger.info("%s: test MAE %s mN, aCC %s, trained in %.1f s", entry["run"],
                _fmt(test.get("mae_mN")), _fmt(test.get("acc"), 3), entry["train_time_s"])


def _fmt(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_results_table(results_path: str | os.PathLike) -> str:
    """A plain-text table of a results.json: one row per run, test metrics."""
    import json

    doc = json.loads(Path(results_path).read_text())
    header = (f"{'pipeline':<30} {'MAE (mN)':>16} {'aCC':>6} {'rMAE':>6} {'R2':>6} "
              f"{'train s':>8} {'lat ms':>8}")
    lines = [header, "-" * len(header)]
    for p in doc["pipelines"]:
        if p.get("status") != "done":
            lines.append(f"{p['run']:<30} failed: {p.get('error')}")
            continue
        for key in ("test", "test_smoothed"):
            m = (p.get("metrics") or {}).get(key)
            if not m:
                continue
            label = p["run"] if key == "test" else f"  {p['run']} (smoothed)"
            mae = f"{_fmt(m['mae_mN'])} ± {_fmt(m['mae_std_mN'])}"
            lines.append(f"{label:<30} {mae:>16} {_fmt(m['acc'], 3):>6} "
                         f"{_fmt(m['rmae'], 3):>6} {_fmt(m['r2'], 3):>6} "
                         f"{_fmt(p['train_time_s'], 1):>8} "
                         f"{_fmt(p.get('latency_ms_median'), 1):>8}")
    floor = (doc.get("dataset") or {}).get("label_noise_mae_mN")
    if floor is not None:
        lines.append(f"label noise (labels vs noise-free forces): MAE {floor:.2f} mN, "
                     "the floor of every MAE above")
    return "\n".join(lines)


def failed_runs(results_path: str | os.PathLike) -> list[str]:
    """Names of the runs of a results.json that did not finish (``status != "done"``)."""
    import json

    doc = json.loads(Path(results_path).read_text())
    return [p["run"] for p in doc["pipelines"] if p.get("status") != "done"]


def _write_example_pair(out: Path, ds, test: np.ndarray, specs, entries) -> None:
    """``example_pair.npz`` for the report: the first test pair, its flow and estimate."""
    if test.size == 0 or (out / "example_pair.npz").is_file():
        return
    try:
        from hybridforce.features import optical_flow_3d
        from hybridforce.features.surfaces import surface_depth_map
    except ImportError as exc:
        logger.warning("no example pair for the report: %s", exc)
        return
    i = int(test[0])
    pair = ds[i]
    arrays = {"reference": pair.reference, "deformed": pair.deformed,
              "flow": np.asarray(optical_flow_3d(pair.reference, pair.deformed), np.float32),
              "spacing_mm": np.asarray(ds.spacing_mm), "force_N": pair.force,
              "depth_reference": surface_depth_map(pair.reference),
              "depth_deformed": surface_depth_map(pair.deformed)}
    done = [entries[s["run"]] for s in specs if entries.get(s["run"], {}).get("status") == "done"]
    if done:
        best = min(done, key=lambda e: e["metrics"]["test"]["mae_mN"])
        with np.load(out / best["predictions"]) as z:
            row = np.flatnonzero(z["index"] == i)
            if row.size:
                arrays["force_pred_N"] = z["y_pred"][row[0]]
                arrays["pipeline"] = np.asarray(best["run"])
    from hybridforce.study.cells import atomic_savez

    atomic_savez(out / "example_pair.npz", **arrays)


def _build_report(out: Path) -> None:
    try:
        from hybridforce.report import build_report

        logger.info("wrote %s", build_report(out))
    except Exception as exc:  # noqa: BLE001 - the report must never lose the results
        logger.error("report failed (results are kept; rebuild with 'hybridforce report "
                     "%s'): %s: %s", out, type(exc).__name__, exc)
