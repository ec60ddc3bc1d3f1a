"""Stored volumes carry a checksum: every altered byte of a chunk is found, never decoded.

Zstandard decodes most single-byte changes of its input into other voxels without a word
(56 of 61 flips in one chunk did before checksums); with HDF5's Fletcher-32 filter after the
compression, every change of one stored byte fails the read, in one line naming the sample.
"""

from __future__ import annotations

import numpy as np
import pytest

from hybridforce.cli import main
from hybridforce.data import DatasetWriter, load_dataset
from hybridforce.errors import InputError

SHAPE = (8, 8, 8)


def _small(path, compression="zstd"):
    rng = np.random.default_rng(0)
    with DatasetWriter(path, shape=SHAPE, spacing_mm=(0.01, 0.05, 0.05), n_references=1,
                       n_samples=2, compression=compression) as w:
        w.write_reference(0, rng.random(SHAPE))
        for i in range(2):
            w.write_sample(i, reference_index=0, deformed=rng.random(SHAPE),
                           force=[0.0, 0.0, 0.1 * i])
    return path


def _chunk(path, key: str, index: int) -> tuple[int, int]:
    import h5py

    with h5py.File(path, "r") as f:
        info = f[key].id.get_chunk_info(index)
        return int(info.byte_offset), int(info.size)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_every_single_byte_change_of_a_chunk_is_detected(tmp_path, compression):
    path = _small(tmp_path / "d.h5", compression)
    with load_dataset(path) as ds:
        assert ds.checksummed
        intact = ds.deformed(1)
    offset, size = _chunk(path, "deformed", 1)
    undetected = []
    with open(path, "r+b") as f:
        for k in range(offset, offset + size):
            f.seek(k)
            byte = f.read(1)[0]
            f.seek(k)
            f.write(bytes([byte ^ 0x5A]))
            f.flush()
            with load_dataset(path) as ds:
                try:
                    ds.deformed(1)
                    undetected.append(k - offset)
                except InputError as exc:
                    assert "sample 1 is damaged: the checksum of its stored /deformed chunk " \
                           "does not match" in str(exc) and "\n" not in str(exc)
            f.seek(k)
            f.write(bytes([byte]))
            f.flush()
    assert undetected == [], f"{len(undetected)} of {size} byte changes read silently"
    with load_dataset(path) as ds:
        np.testing.assert_array_equal(ds.deformed(1), intact)
        ds.deformed(0)                                 # the other chunks were never touched


def test_info_verify_reads_every_chunk(tmp_path, capsys):
    path = _small(tmp_path / "d.h5")
    assert main(["info", str(path), "--verify"]) == 0
    assert "verified: 3 stored volumes intact (checksums verified)" in capsys.readouterr().out
    offset, size = _chunk(path, "references", 0)
    with open(path, "r+b") as f:
        f.seek(offset + size // 2)
        byte = f.read(1)[0]
        f.seek(offset + size // 2)
        f.write(bytes([byte ^ 1]))
    assert main(["info", str(path), "--verify"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1
    assert "reference volume 0 is damaged" in err
