"""The ``hybridforce`` command line: argparse subcommands that only parse and call the library.

Every command exits 0 on success and 2 with a one-line ``error: ...`` for bad input
(an :class:`~hybridforce.errors.HybridforceError`); ``study run`` exits 1 when some of its
runs failed (their results and the report are still written), any command exits 1 with one
line when memory or disk space ran out, and quietly with 141 (128 + SIGPIPE) when the reader
of its output went away. Heavy imports happen inside the command.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import logging
import os
import signal
import sys
import textwrap
import threading

from hybridforce import __version__
from hybridforce.errors import HybridforceError

__all__ = ["main", "build_parser"]

logger = logging.getLogger("hybridforce")


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose usage errors are one line: ``error: ...`` and exit 2."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message}\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


#: Bounds of the benchmark options: timing repeats, and training sets of the estimators
#: benchmark (10^6 samples of 64 features are 0.5 GB; the GP's own sparse basis caps its
#: cost).
MAX_BENCH_REPEATS = 10_000
MAX_BENCH_SAMPLES = 1_000_000


def _bounded_int(low: int, high: int):
    """An argparse type: a whole number in ``low..high``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"expected a whole number in {low:,}..{high:,}, "
                                             f"got {text!r}")
        return value
    return parse


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port in 0..65535, got {text!r}")
    return value


def _grid_edge(text: str) -> int:
    """The edge of a cubic working grid: a positive integer whose cube is within
    :data:`~hybridforce.limits.GRID_VOXELS`."""
    from hybridforce.errors import InputError
    from hybridforce.limits import GRID_VOXELS

    edge = _positive_int(text)
    try:
        GRID_VOXELS.check(edge ** 3, f"cubic working grid of edge {edge}")
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return edge


class _GridShape(argparse.Action):
    """``--shape Z Y X``: three sizes checked as a working grid when parsed (before any work):
    at least :data:`~hybridforce.grid.MIN_GRID_EDGE` voxels per axis and at most
    :data:`~hybridforce.limits.GRID_VOXELS` in all."""

    def __call__(self, parser, namespace, values, option_string=None):
        import math

        from hybridforce.errors import InputError
        from hybridforce.grid import check_grid_shape
        from hybridforce.limits import GRID_VOXELS

        try:
            shape = check_grid_shape(values)
            GRID_VOXELS.check(math.prod(shape), f"working grid {shape}")
        except InputError as exc:
            parser.error(f"argument {option_string}: {exc}")
        setattr(namespace, self.dest, shape)


def _print_json(obj) -> None:
    json.dump(obj, sys.stdout, indent=2, default=str)
    sys.stdout.write("\n")


# --- simulate -------------------------------------------------------------------------------
def _add_simulate(sub):
    p = sub.add_parser("simulate", help="simulate an OCT indentation data set (HDF5)")
    p.add_argument("--preset", default="phantom",
                   help="simulator preset: phantom, tissue, sequence or sequence_fast "
                   "(default: phantom)")
    p.add_argument("--pairs", type=_positive_int, default=None,
                   help="number of samples (default: the preset's)")
    p.add_argument("--shape", type=_positive_int, nargs=3, metavar=("Z", "Y", "X"),
                   action=_GridShape, default=None,
                   help="working grid, at least 4 voxels per axis (default: the preset's, "
                   "64 64 64)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--displacement", action="store_true",
                   help="also store the ground-truth displacement fields (float16)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="rendering processes (default: up to 2); the data do not depend on it")
    p.add_argument("--raw", action="store_true",
                   help="render on the raw 512 x 128 x 128 grid and block-average (slow)")
    p.add_argument("-o", "--output", required=True, help="dataset file to write (.h5)")
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args):
    from hybridforce.sim import simulate_dataset

    path = simulate_dataset(args.output, preset=args.preset, n_pairs=args.pairs,
                            shape=args.shape, seed=args.seed,
                            store_displacement=args.displacement, resume=args.resume,
                            workers=args.workers, raw=args.raw, overwrite=args.force)
    print(f"wrote {path}")


# --- info -----------------------------------------------------------------------------------
def _add_info(sub):
    p = sub.add_parser("info", help="describe a data set")
    p.add_argument("path", help="dataset file (.h5)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--verify", action="store_true", help="also read every stored volume "
                   "and check its checksum (exit 2 naming the damaged ones)")
    p.set_defaults(func=_cmd_info)


def _cmd_info(args):
    from hybridforce.data import load_dataset
    from hybridforce.data.describe import describe_dataset, format_description
    from hybridforce.errors import InputError

    info = describe_dataset(args.path)
    if args.verify:
        with load_dataset(args.path) as ds:
            info["verify"] = ds.verify()
    if args.json:
        _print_json(info)
    else:
        print(format_description(info))
    verified = info.get("verify")
    if verified is not None:
        checked = ("checksums verified" if verified["checksummed"] else
                   "no checksums in this file (written before they were stored): read only")
        if verified["damaged"]:
            more = len(verified["damaged"]) - 1
            raise InputError(f"{args.path}: {verified['damaged'][0]}"
                             f"{f' (and {more} more damaged volumes)' if more else ''}")
        print(f"verified: {verified['volumes']} stored volumes intact ({checked})")


# --- import ---------------------------------------------------------------------------------
def _add_import(sub):
    p = sub.add_parser("import", help="import real OCT data into a dataset file",
                       description="Import real OCT data; see data/README.md for each kind.")
    p.add_argument("kind", help="importer: folder, thorlabs, recording4d or needle_poses")
    p.add_argument("source", nargs="+", help="input folder(s) or file(s)")
    p.add_argument("-o", "--output", required=True, help="dataset file to write (.h5)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--forces", help="forces CSV: file,fx,fy,fz[,t,subject,reference,sequence] "
                   "in N (folder, thorlabs)")
    p.add_argument("--spacing", type=float, nargs=3, metavar=("DZ", "DY", "DX"),
                   help="voxel spacing in mm when the source does not carry it")
    p.add_argument("--reference", default=None,
                   help="file name of the reference volume (default: the first in name order)")
    p.add_argument("--shape", type=_positive_int, nargs=3, metavar=("Z", "Y", "X"),
                   action=_GridShape, default=None,
                   help="resample to this working grid, at least 4 voxels per axis "
                   "(default: keep the native grid)")
    p.set_defaults(func=_cmd_import)


def _cmd_import(args):
    from hybridforce.data.importers import import_dataset

    path = import_dataset(args.kind, args.source, args.output, forces_csv=args.forces,
                          spacing_mm=args.spacing, reference=args.reference,
                          shape=args.shape, overwrite=args.force)
    print(f"wrote {path}")


# --- view -----------------------------------------------------------------------------------
def _add_view(sub):
    p = sub.add_parser("view", help="draw one sample of a data set as a PNG")
    p.add_argument("path", help="dataset file (.h5)")
    p.add_argument("--index", type=int, default=0, help="sample index (default: 0)")
    p.add_argument("-o", "--output", required=True, help="PNG file to write")
    p.add_argument("--force", action="store_true", help="replace an existing image")
    p.set_defaults(func=_cmd_view)


def _cmd_view(args):
    from hybridforce.report.pair_view import save_pair_view

    print(f"wrote {save_pair_view(args.path, args.index, args.output, overwrite=args.force)}")


# --- study ----------------------------------------------------------------------------------
def _add_study(sub):
    p = sub.add_parser("study", help="comparative studies from pipeline YAMLs")
    ssub = p.add_subparsers(dest="study_command", metavar="{run,validate,init,compare}")
    ssub.required = True
    r = ssub.add_parser("run", help="run a study and write results.json and report.pdf")
    r.add_argument("file", help="study YAML")
    r.add_argument("--out", default=None, help="output folder (default: reports/<name>)")
    r.add_argument("--resume", action="store_true", help="redo nothing that finished")
    r.add_argument("--executor", choices=["local", "dask"], default=None,
                   help="where cells run (default: the YAML's, else local)")
    r.add_argument("--scheduler", default=None, help="dask scheduler address")
    r.add_argument("--cnn-memory-format", choices=["auto", "contiguous", "channels_last"],
                   default=None, help="memory layout of every CNN pipeline, overriding the "
                   "YAML (auto: the measured one, channels-last only where this CPU's "
                   "self-check passes)")
    r.set_defaults(func=_cmd_study_run)
    c = ssub.add_parser("compare", help="compare the pipelines of two finished studies on "
                        "the test samples they share (intervals, paired tests)")
    c.add_argument("a", help="first study folder")
    c.add_argument("b", help="second study folder")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=_cmd_study_compare)
    v = ssub.add_parser("validate", help="check a study YAML without running it")
    v.add_argument("file", help="study YAML")
    v.set_defaults(func=_cmd_study_validate)
    i = ssub.add_parser("init", help="write a commented study template")
    i.add_argument("file", nargs="?", default="study.yaml", help="where to write it")
    i.add_argument("--force", action="store_true", help="overwrite an existing file")
    i.set_defaults(func=_cmd_study_init)


def _cmd_study_compare(args):
    from hybridforce.results.comparison import compare_study_folders
    from hybridforce.results.table import describe_verdicts, format_table, verdicts_table

    verdicts = compare_study_folders(args.a, args.b)
    if args.json:
        _print_json(verdicts)
        return 0
    print(format_table(verdicts_table(verdicts)))
    print(describe_verdicts(verdicts))
    n_a, n_b = verdicts["n_test"]
    print(f"test samples: {n_a} in {args.a}, {n_b} in {args.b}, {verdicts['n_samples']} "
          "shared (compared)")
    return 0


def _cmd_study_run(args):
    from hybridforce.results import failed_runs, format_results, load_study_results
    from hybridforce.study import run_study

    cnn_params = {} if args.cnn_memory_format is None else {
        "memory_format": args.cnn_memory_format}
    out = run_study(args.file, out=args.out, resume=args.resume, executor=args.executor,
                    scheduler=args.scheduler, cnn_params=cnn_params)
    study = load_study_results(out)
    print(format_results(study))
    failed = failed_runs(study)
    if failed:
        print(f"error: {len(failed)} run(s) failed: {', '.join(failed)} (see {out / 'study.log'}"
              "; --resume retries them)", file=sys.stderr)
        return 1
    print(f"study finished: {out}")
    return 0


def _cmd_study_validate(args):
    from hybridforce.study import validate_study_file

    cfg = validate_study_file(args.file)
    print(f"{args.file}: valid ({len(cfg.pipelines)} pipelines)")


def _cmd_study_init(args):
    from hybridforce.study import write_template

    print(f"wrote {write_template(args.file, overwrite=args.force)}")


# --- predict --------------------------------------------------------------------------------
def _add_predict(sub):
    p = sub.add_parser("predict", help="apply a study's fitted pipeline to another dataset")
    p.add_argument("dataset", help="dataset file (.h5) of the same grid, spacing and target")
    p.add_argument("--model", required=True, help="study output folder with fitted pipelines")
    p.add_argument("--pipeline", default=None, help="pipeline name (default: the best)")
    p.add_argument("-o", "--output", required=True, help="CSV file to write")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.set_defaults(func=_cmd_predict)


def _cmd_predict(args):
    from hybridforce.prediction import (
        check_predictions_output,
        format_metrics,
        predict_dataset,
        write_predictions_csv,
    )

    check_predictions_output(args.output, dataset=args.dataset, model_dir=args.model,
                             overwrite=args.force)
    result = predict_dataset(args.model, args.dataset, pipeline=args.pipeline)
    path = write_predictions_csv(result, args.output, overwrite=args.force)
    print(f"wrote {path} ({len(result['index'])} estimates by {result['pipeline']})")
    for line in format_metrics(result):
        print(line)


# --- report ---------------------------------------------------------------------------------
def _add_report(sub):
    p = sub.add_parser("report", help="(re)build the PDF report of a finished study")
    p.add_argument("dir", help="study output folder (holds results.json)")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args):
    from hybridforce.report import build_report

    print(f"wrote {build_report(args.dir)}")


# --- stream ---------------------------------------------------------------------------------
def _add_stream(sub):
    p = sub.add_parser("stream", help="Kalman-smoothed streaming force estimation")
    p.add_argument("--model", required=True, help="study output folder with fitted pipelines")
    p.add_argument("--pipeline", default=None, help="pipeline name (default: the best)")
    p.add_argument("--source", required=True,
                   help="dataset:PATH[:SEQUENCE], folder:DIR, tcp:HOST:PORT, igtl:HOST:PORT "
                   "(OpenIGTLink IMAGE messages sent to us) or igtl-client:HOST:PORT (from "
                   "a server such as PlusServer)")
    p.add_argument("--realtime", action="store_true",
                   help="replay a dataset at its recorded rate")
    p.add_argument("--out", default=None, help="sink: FILE.csv, FILE.jsonl, tcp:HOST:PORT or "
                   "igtl:HOST:PORT (OpenIGTLink TRANSFORM + STRING; default: JSON lines on "
                   "stdout)")
    p.add_argument("--max-frames", type=_positive_int, default=None,
                   help="stop after this many frames")
    p.add_argument("--idle-timeout", type=_positive_float, default=None, metavar="S",
                   help="folder/tcp sources: stop after S seconds without a frame")
    p.add_argument("--rebaseline-after", type=_positive_int, default=None, metavar="N",
                   help="take a new reference after N frames without contact")
    p.add_argument("--queue-size", type=_positive_int, default=2,
                   help="tcp and --realtime sources: frames that may wait before the oldest "
                   "are dropped (default: 2; a folder never drops a file)")
    p.add_argument("--predict-to", default=None, metavar="delivery|SECONDS",
                   help="latency compensation: also give each estimate predicted for the "
                   "moment it is delivered, or SECONDS ahead")
    p.add_argument("--rate", type=_positive_float, default=None, metavar="HZ",
                   help="publish estimates at this fixed rate (e.g. 1000 for a haptic loop), "
                   "predicted between volumes and flagged measured/predicted")
    p.add_argument("--force", action="store_true",
                   help="replace an existing --out recording")
    p.add_argument("--display", type=_port, nargs="?", const=0, default=None, metavar="PORT",
                   help="serve a live force page on http://127.0.0.1:PORT/ while streaming "
                   "(no PORT or 0: any free port; the URL is logged)")
    p.add_argument("--display-host", default="127.0.0.1", metavar="HOST",
                   help="interface the live page is served on (default: 127.0.0.1)")
    p.set_defaults(func=_cmd_stream)


@contextlib.contextmanager
def _termination_as_interrupt():
    """SIGTERM and SIGHUP end a stream as Ctrl-C does (summary printed, the ``--out`` tail
    kept); yields the list that receives the signal's number."""
    received: list[int] = []

    def handler(signum, frame):
        received.append(signum)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    names = [n for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n)]
    if threading.current_thread() is not threading.main_thread():
        yield received
        return
    saved = {n: signal.signal(getattr(signal, n), handler) for n in names}
    try:
        yield received
    finally:
        for n, old in saved.items():
            signal.signal(getattr(signal, n), old)


def _cmd_stream(args):
    from hybridforce.stream import run_stream
    from hybridforce.stream.summary import format_summary

    with _termination_as_interrupt() as received:
        summary = run_stream(model_dir=args.model, pipeline=args.pipeline, source=args.source,
                             realtime=args.realtime, out=args.out, max_frames=args.max_frames,
                             idle_timeout_s=args.idle_timeout,
                             rebaseline_after=args.rebaseline_after,
                             queue_size=args.queue_size, predict_to=args.predict_to,
                             rate_hz=args.rate, display=args.display,
                             display_host=args.display_host, overwrite=args.force)
    print(format_summary(summary), file=sys.stderr)
    print(json.dumps({"summary": summary}, default=str), file=sys.stderr)
    if summary.get("interrupted"):
        why = signal.Signals(received[0]).name if received else "interrupted"
        print(f"error: {'terminated by ' + why if received else why} (the estimates so far "
              "and the summary are kept)", file=sys.stderr)
        return 128 + received[0] if received else 130
    for key in ("source_error", "sink_error"):
        if summary.get(key):
            print(f"error: {summary[key]} (the estimates so far and the summary are kept)",
                  file=sys.stderr)
            return 1
    return 0


# --- bench ----------------------------------------------------------------------------------
def _add_bench(sub):
    p = sub.add_parser("bench", help="benchmarks: simulate, flow, estimators, cnn, stream")
    p.add_argument("name", help="benchmark name")
    p.add_argument("--sizes", type=_grid_edge, nargs="+", default=None,
                   help="edges of the cubic working grid (default: 32 64)")
    p.add_argument("--repeats", type=_bounded_int(1, MAX_BENCH_REPEATS), default=None,
                   help=f"timing repeats, at most {MAX_BENCH_REPEATS:,} (default: the "
                   "benchmark's)")
    p.add_argument("--device", default=None, help="torch device for cnn/stream (cpu, cuda)")
    p.add_argument("--samples", type=_bounded_int(1, MAX_BENCH_SAMPLES), nargs="+",
                   default=None, help=f"estimators: training-set sizes, at most "
                   f"{MAX_BENCH_SAMPLES:,} (default: 5000)")
    p.add_argument("--suite", choices=["simulator", "generalisation"], default=None,
                   help="flow: the simulator's pairs (default) or the generalisation suite "
                   "(analytic fields on speckle and real needle textures, every peer)")
    p.add_argument("--memory-format", choices=["auto", "contiguous", "channels_last"],
                   default=None, help="cnn: the networks' memory layout (default auto: the "
                   "measured one, channels-last only where this CPU's self-check passes)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_bench)


def _cmd_bench(args):
    from hybridforce.bench import format_benchmark, run_benchmark
    from hybridforce.errors import InputError

    options = {"samples": args.samples} if args.samples else {}
    if options and args.name != "estimators":
        raise InputError("--samples is an option of the estimators benchmark only")
    if args.suite is not None:
        if args.name != "flow":
            raise InputError("--suite is an option of the flow benchmark only")
        options["suite"] = args.suite
    if args.memory_format is not None:
        if args.name != "cnn":
            raise InputError("--memory-format is an option of the cnn benchmark only")
        options["memory_format"] = args.memory_format
    result = run_benchmark(args.name, sizes=args.sizes, repeats=args.repeats,
                           device=args.device, **options)
    if args.json:
        _print_json(result)
    else:
        print(format_benchmark(result))


# --- components -----------------------------------------------------------------------------
def _add_components(sub):
    p = sub.add_parser("components", help="every component a study may name: built-in and "
                       "from installed plugin packages")
    p.add_argument("--kind", choices=["feature", "estimator", "smoother", "architecture"],
                   default=None, help="only this kind")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_components)


def _cmd_components(args):
    from hybridforce.pipeline.registry import describe_components

    rows = [r for r in describe_components() if args.kind in (None, r["kind"])]
    if args.json:
        _print_json({"components": rows})
        return 0
    for kind in dict.fromkeys(r["kind"] for r in rows):
        print(f"{kind}s:")
        for r in (r for r in rows if r["kind"] == kind):
            source = f"{r['package']} {r['version']}".strip()
            print(f"  {r['name']:<18} {source:<28} {r['class']}")
            if r.get("error"):
                print(f"      error: {r['error']}")
            elif r["parameters"]:
                params = ", ".join(f"{k}={v!r}" for k, v in r["parameters"].items())
                print(textwrap.fill(params, 96, initial_indent="      ",
                                    subsequent_indent="      "))
    return 0


# --- main -----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="hybridforce", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"hybridforce {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="warnings only, no progress bars")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for add in (_add_simulate, _add_info, _add_import, _add_view, _add_study, _add_predict,
                _add_report, _add_stream, _add_bench, _add_components):
        add(sub)
    return parser


def _configure_logging(verbose: bool, quiet: bool) -> None:
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    logger.handlers[:] = [handler]
    logger.setLevel(level)
    logger.propagate = False


#: Exit code of a command whose standard output was closed by its reader (``| head``):
#: 128 + SIGPIPE, what a shell reports for a process that SIGPIPE ended.
EXIT_BROKEN_PIPE = 128 + 13


def _silence_stdout() -> None:
    """Point the standard output at /dev/null, so that the interpreter's last flush of a
    closed pipe does not raise again (as the Python documentation advises for SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no file descriptor (an in-process call)
        pass


def _resource_error(exc: BaseException) -> str | None:
    """The one-line message of an error that is the machine's limit, not a bug: memory or
    disk space ran out. None for any other error."""
    if isinstance(exc, MemoryError):
        return f"out of memory ({exc})" if str(exc) else "out of memory"
    if isinstance(exc, OSError) and exc.errno == errno.EFBIG:
        where = f": {exc.filename}" if exc.filename else ""
        return f"a file grew beyond what its file system allows{where} ({os.strerror(exc.errno)})"
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        where = f": {exc.filename}" if exc.filename else ""
        return f"no space left on the device{where} ({os.strerror(exc.errno)})"
    return None


def _run_command(args) -> int:
    """Run the parsed command; map user errors, resource errors and a closed pipe to codes."""
    from hybridforce.interrupts import interrupted, recording_interrupts

    try:
        with recording_interrupts():
            code = args.func(args) or 0
            if interrupted() and code == 0:     # a Ctrl-C a finaliser swallowed
                raise KeyboardInterrupt
        sys.stdout.flush()
    except HybridforceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except (MemoryError, OSError) as exc:
        message = _resource_error(exc)
        if message is None or args.verbose:
            raise
        print(f"error: {message}; the work was not finished (-v shows where)", file=sys.stderr)
        return 1
    return int(code)


def main(argv=None) -> int:
    """Entry point of the ``hybridforce`` console script; returns the exit code.

    0 on success; 2 with one line ``error: ...`` on bad input; 1 when work partly failed or
    memory or disk space ran out; 130 on Ctrl-C; :data:`EXIT_BROKEN_PIPE`, silently, when
    the reader of the standard output went away (``hybridforce info data.h5 | head -1``).
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except BrokenPipeError:  # --help into a closed pipe
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except SystemExit as exc:  # --help, --version: what they printed must reach the reader
        try:
            sys.stdout.flush()
        except BrokenPipeError:
            _silence_stdout()
            raise SystemExit(EXIT_BROKEN_PIPE) from None
        raise exc
    saved = (logger.handlers[:], logger.level, logger.propagate)
    _configure_logging(args.verbose, args.quiet)
    try:
        return _run_command(args)
    finally:
        # Leave the process's logging as it was (main may be called in-process).
        logger.handlers[:] = saved[0]
        logger.setLevel(saved[1])
        logger.propagate = saved[2]


if __name__ == "__main__":
    raise SystemExit(main())
