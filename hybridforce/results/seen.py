"""Which of the samples being scored a study's model saw while it was fitted.

Metrics on samples a model was trained on flatter it (a ridge fit's training MAE can be a
third of its test MAE), so ``hybridforce predict`` and ``hybridforce stream`` say how many
of the labelled samples they score were in the model's training and validation splits and
give the metrics of the others apart.

A run's predictions file (:attr:`~hybridforce.results.PipelineRun.predictions`) records the
split of every sample the study used: ``index`` (sample indices of the study's data set) and
``split`` (:data:`~hybridforce.results.format.SPLIT_CODES`: 0 train, 1 val, 2 test). Those
indices name samples of the study's data set only: a data set is the study's when its
content fingerprint (:attr:`hybridforce.data.Dataset.fingerprint`, which a copy of the file
keeps) is the ``dataset.fingerprint`` of ``results.json``. A data set of another fingerprint
holds none of the model's samples. Where the study folder cannot tell (no fingerprint
recorded, no predictions file), whether the samples were seen is unknown.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from hybridforce.errors import InputError
from hybridforce.results.format import SPLIT_CODES
from hybridforce.results.reader import PipelineRun, StudyResults

__all__ = ["SeenSamples", "seen_samples", "model_seen_samples", "seen_statement",
           "STUDY_DATASET", "OTHER_DATASET", "UNKNOWN_DATASET"]

logger = logging.getLogger(__name__)

#: The scored data set is the study's (its sample indices are the study's).
STUDY_DATASET = "study"
#: The scored data set is another one: none of its samples was seen.
OTHER_DATASET = "other"
#: The study folder does not say what the model was fitted on.
UNKNOWN_DATASET = "unknown"

_NONE = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class SeenSamples:
    """The samples of a scored data set that a model was fitted on.

    Attributes
    ----------
    dataset : str
        :data:`STUDY_DATASET`, :data:`OTHER_DATASET` or :data:`UNKNOWN_DATASET`.
    train, val : ndarray of int
        Sorted sample indices of the model's training and validation splits (empty unless
        ``dataset`` is the study's).
    """

    dataset: str
    train: np.ndarray = field(default_factory=lambda: _NONE)
    val: np.ndarray = field(default_factory=lambda: _NONE)

    @property
    def known(self) -> bool:
        """Whether it is known which samples were seen (a study's or another data set)."""
        return self.dataset != UNKNOWN_DATASET

    def codes(self, index) -> np.ndarray:
        """The split of each sample of ``index``: 0 train, 1 val, -1 neither (a test sample,
        one the study left out, a sample of another data set, or an index < 0)."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        codes = np.full(index.shape, -1, dtype=np.int64)
        codes[np.isin(index, self.val)] = SPLIT_CODES["val"]
        codes[np.isin(index, self.train)] = SPLIT_CODES["train"]
        return codes

    def counts(self, index) -> dict:
        """``{"dataset", "n", "n_train", "n_val", "n_unseen"}`` of the samples ``index``
        (only ``dataset`` and ``n`` where it is unknown)."""
        index = np.asarray(index).reshape(-1)
        out = {"dataset": self.dataset, "n": int(index.size)}
        if self.known:
            codes = self.codes(index)
            out.update(n_train=int((codes == SPLIT_CODES["train"]).sum()),
                       n_val=int((codes == SPLIT_CODES["val"]).sum()),
                       n_unseen=int((codes < 0).sum()))
        return out


def seen_samples(study: StudyResults, run: PipelineRun, dataset) -> SeenSamples:
    """The samples of ``dataset`` that ``run`` of ``study`` was fitted on.

    Parameters
    ----------
    study : StudyResults
        The study folder (:func:`~hybridforce.results.load_study_results`).
    run : PipelineRun
        The run whose model scores the samples (:func:`~hybridforce.results.choose_run`).
    dataset : Dataset
        The scored data set (anything with a ``fingerprint``).
    """
    recorded = study.dataset.get("fingerprint")
    if not recorded:
        return SeenSamples(UNKNOWN_DATASET)
    if str(getattr(dataset, "fingerprint", "")) != str(recorded):
        return SeenSamples(OTHER_DATASET)
    try:
        arrays = run.predictions
    except InputError as exc:         # a damaged predictions file: the scores still go out
        logger.warning("cannot tell which samples %s was fitted on: %s", run.run, exc)
        return SeenSamples(UNKNOWN_DATASET)
    if arrays is None:
        return SeenSamples(UNKNOWN_DATASET)
    index = np.asarray(arrays["index"], dtype=np.int64)
    split = np.asarray(arrays["split"])
    return SeenSamples(STUDY_DATASET, train=np.unique(index[split == SPLIT_CODES["train"]]),
                       val=np.unique(index[split == SPLIT_CODES["val"]]))


def model_seen_samples(model_dir, pipeline: str | None, dataset) -> SeenSamples:
    """:func:`seen_samples` of the run that :func:`~hybridforce.results.load_pipeline`
    loads for ``(model_dir, pipeline)``."""
    from hybridforce.results.models import choose_run
    from hybridforce.results.reader import load_study_results

    study = load_study_results(model_dir)
    return seen_samples(study, choose_run(study, pipeline), dataset)


def seen_statement(counts: dict, noun: str = "labelled samples") -> str:
    """One sentence on what the model saw of the scored samples (:meth:`SeenSamples.counts`).

    Examples: ``"22 of the 36 labelled samples were in the model's training split and 7 in
    its validation split"``, ``"none of the 7 labelled samples was in the model's training
    or validation split"``, ``"none of the labelled samples is from the model's data set"``.
    """
    if counts["dataset"] == UNKNOWN_DATASET:
        return (f"the study folder does not record which samples the model was fitted on: "
                f"these {noun} may include training samples")
    if counts["dataset"] == OTHER_DATASET:
        return f"none of the {noun} is from the model's data set"
    n, n_train, n_val = counts["n"], counts["n_train"], counts["n_val"]
    if n_train + n_val == 0:
        return f"none of the {n} {noun} was in the model's training or validation split"
    verb = "was" if n_train == 1 else "were"
    return (f"{n_train} of the {n} {noun} {verb} in the model's training split and {n_val} "
            f"in its validation split")
