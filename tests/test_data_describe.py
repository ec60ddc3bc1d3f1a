"""``describe_dataset`` / ``hybridforce info``: counts and force statistics."""

import json

import numpy as np
import pytest

from hybridforce.cli import main
from hybridforce.data import DatasetWriter
from hybridforce.data.describe import describe_dataset, format_description

SHAPE = (6, 5, 4)
SPACING = (0.0416, 0.156, 0.156)


def _dataset(path, forces, *, subjects, sequences=None, times=None, displacement=False):
    n = len(forces)
    with DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=2, n_samples=n,
                       config={"preset": "unit"}, source="test:describe",
                       store_displacement=displacement) as w:
        for j in range(2):
            w.write_reference(j, np.full(SHAPE, 0.1 * j))
        for i in range(n):
            w.write_sample(i, reference_index=i % 2, deformed=np.zeros(SHAPE), force=forces[i],
                           subject=subjects[i],
                           sequence=-1 if sequences is None else sequences[i],
                           time_s=np.nan if times is None else times[i],
                           displacement=np.zeros((3, *SHAPE)) if displacement else None)
    return path


def test_description_matches_numpy_statistics(tmp_path):
    forces = np.random.default_rng(0).normal(0, 0.05, (7, 3))
    path = _dataset(tmp_path / "d.h5", forces, subjects=[0, 0, 3, 3, 3, 5, 5],
                    sequences=[0, 0, 0, 1, 1, 1, 1], times=np.arange(7) * 0.25,
                    displacement=True)
    info = describe_dataset(path)
    assert info["n_samples"] == 7 and info["n_references"] == 2
    assert info["shape"] == list(SHAPE) and info["spacing_mm"] == list(SPACING)
    assert info["fov_mm"] == pytest.approx([6 * 0.0416, 5 * 0.156, 4 * 0.156])
    assert info["subject_ids"] == [0, 3, 5] and info["samples_per_subject"] == [2, 3, 2]
    assert info["n_sequences"] == 2 and info["time_s_range"] == [0.0, 1.5]
    assert info["has_displacement"] is True and info["source"] == "test:describe"
    assert info["config"] == {"preset": "unit"}
    stats = info["force_N"]
    assert stats["n_known"] == 7
    np.testing.assert_allclose(stats["mean"], forces.mean(axis=0))
    np.testing.assert_allclose(stats["std"], forces.std(axis=0))
    np.testing.assert_allclose(stats["min"], forces.min(axis=0))
    np.testing.assert_allclose(stats["max"], forces.max(axis=0))
    magnitude = np.linalg.norm(forces, axis=1)
    assert info["force_magnitude_N"]["max"] == pytest.approx(magnitude.max())
    assert info["force_magnitude_N"]["min"] == pytest.approx(magnitude.min())
    json.dumps(info)                      # JSON-safe
    text = format_description(info)
    assert "7 (2 reference volumes" in text and "6 x 5 x 4" in text
    assert "displacement stored" in text and f"{forces[:, 2].mean():.4f}" in text


def test_unlabelled_data_has_no_force_statistics(tmp_path):
    path = _dataset(tmp_path / "u.h5", np.full((3, 3), np.nan), subjects=[0, 0, 0])
    info = describe_dataset(path)
    assert info["force_N"]["n_known"] == 0 and info["force_N"]["mean"] is None
    assert info["force_magnitude_N"] is None and info["time_s_range"] is None
    assert "no labels" in format_description(info)


def test_cli_info_text_json_and_bad_files(tmp_path, capsys):
    path = _dataset(tmp_path / "d.h5", np.ones((2, 3)) * 0.01, subjects=[1, 2])
    assert main(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(
        json.dumps(describe_dataset(path)))
    assert main(["info", str(path)]) == 0
    assert "subjects     2: 1, 2" in capsys.readouterr().out
    (tmp_path / "noise.h5").write_bytes(np.random.default_rng(1).bytes(2048))
    assert main(["info", str(tmp_path / "noise.h5")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "noise.h5" in err and len(err.splitlines()) == 1
