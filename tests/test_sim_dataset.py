"""simulate_dataset, the `simulate` command and the throughput benchmark."""

import numpy as np
import pytest

from hybridforce.bench.simulate import run as run_benchmark
from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.errors import InputError
from hybridforce.sim import dataset as sim_dataset
from hybridforce.sim import plan_dataset, simulate_dataset

SHAPE = (16, 16, 16)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "phantom.h5"
    simulate_dataset(path, preset="phantom", n_pairs=30, shape=SHAPE, seed=7,
                     store_displacement=True, workers=2)
    return path


def test_dataset_content_matches_the_plan(small):
    plan = plan_dataset("phantom", n_pairs=30, seed=7)
    ds = load_dataset(small)
    assert len(ds) == 30 and ds.shape == SHAPE and ds.n_references == 2
    assert ds.spacing_mm == pytest.approx((2.66 / 16, 10 / 16, 10 / 16))
    np.testing.assert_allclose(ds.forces, np.stack([s.force for s in plan.samples]))
    np.testing.assert_allclose(ds.forces_clean, np.stack([s.force_clean for s in plan.samples]))
    np.testing.assert_allclose(ds.poses, np.stack([s.pose for s in plan.samples]))
    assert list(ds.reference_index) == [0] * 20 + [1] * 10      # L = 20 per reference
    assert ds.config["preset"] == "phantom" and ds.config["seed"] == 7
    pair = ds[3]
    assert pair.displacement.shape == (3, *SHAPE)
    assert 0 <= pair.reference.min() and pair.deformed.max() <= 1
    assert np.all(np.isnan(ds.times_s)) and np.all(ds.sequences == -1)


def test_same_seed_same_file_for_any_number_of_workers(small, tmp_path):
    other = simulate_dataset(tmp_path / "one.h5", preset="phantom", n_pairs=30, shape=SHAPE,
                             seed=7, store_displacement=True, workers=1)
    a, b = load_dataset(small), load_dataset(other)
    for i in (0, 19, 29):
        np.testing.assert_array_equal(a[i].deformed, b[i].deformed)
        np.testing.assert_array_equal(a[i].reference, b[i].reference)
        np.testing.assert_array_equal(a[i].displacement, b[i].displacement)


def test_interrupted_run_resumes_to_the_same_data(small, tmp_path, monkeypatch):
    path = tmp_path / "resumed.h5"
    real = sim_dataset._render_task
    calls = []

    def failing(args):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return real(args)

    monkeypatch.setattr(sim_dataset, "_render_task", failing)
    with pytest.raises(KeyboardInterrupt):
        simulate_dataset(path, preset="phantom", n_pairs=30, shape=SHAPE, seed=7,
                         store_displacement=True, workers=1)
    assert not path.exists()
    with pytest.raises(InputError):
        load_dataset(path)
    monkeypatch.setattr(sim_dataset, "_render_task", real)
    simulate_dataset(path, preset="phantom", n_pairs=30, shape=SHAPE, seed=7,
                     store_displacement=True, workers=1, resume=True)
    a, b = load_dataset(small), load_dataset(path)
    for i in (0, 25):
        np.testing.assert_array_equal(a[i].deformed, b[i].deformed)


def test_sequence_dataset_sets_sequences_and_times(tmp_path):
    path = simulate_dataset(tmp_path / "seq.h5", preset="sequence", n_pairs=12, shape=SHAPE,
                            seed=1, workers=1)
    ds = load_dataset(path)
    assert np.all(ds.sequences == 0) and np.all(np.diff(ds.times_s) > 0)
    assert len(set(ds.reference_index)) == 1


def test_simulate_command(tmp_path, capsys):
    out = tmp_path / "t.h5"
    assert main(["-q", "simulate", "--preset", "tissue", "--pairs", "3", "--shape", "16", "16",
                 "16", "--seed", "2", "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out and len(load_dataset(out)) == 3
    assert main(["simulate", "--preset", "tisue", "-o", str(tmp_path / "u.h5")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "did you mean 'tissue'" in err
    with pytest.raises(SystemExit) as exc:          # refused by argparse, before any work
        main(["simulate", "--shape", "2", "16", "16", "-o", str(tmp_path / "v.h5")])
    assert exc.value.code == 2
    assert capsys.readouterr().err == (
        "error: hybridforce simulate: argument --shape: working grid (2, 16, 16) is too "
        "small: need at least 4 voxels along every axis (Z, Y, X) for the optical flow and "
        "the features\n")
    assert main(["simulate", "--seed", "-3", "-o", str(tmp_path / "w.h5")]) == 2
    assert "seed" in capsys.readouterr().err


def test_a_grid_below_four_voxels_is_refused_by_the_library_too(tmp_path):
    from hybridforce.sim import simulate_pair

    message = r"working grid \(16, 16, 3\) is too small: need at least 4 voxels"
    with pytest.raises(InputError, match=message):
        simulate_dataset(tmp_path / "x.h5", n_pairs=2, shape=(16, 16, 3))
    with pytest.raises(InputError, match=message):
        simulate_pair(shape=(16, 16, 3))
    assert list(tmp_path.iterdir()) == []
    assert simulate_pair(shape=(4, 4, 4)).reference.shape == (4, 4, 4)


def test_benchmark_records(monkeypatch):
    monkeypatch.setitem(__import__("hybridforce.bench.simulate", fromlist=["PAIRS"]).PAIRS,
                        16, 20)
    (rec,) = run_benchmark(sizes=[16], repeats=1)
    assert rec["name"] == "phantom" and rec["metric"] == "pairs_per_s" and rec["size"] == 16
    assert rec["value"] > 0 and rec["n_pairs"] == 20


def test_an_existing_dataset_is_replaced_only_with_force(tmp_path, capsys):
    out = tmp_path / "p.h5"
    args = ["simulate", "--preset", "phantom", "--pairs", "4", "--shape", "16", "16", "16",
            "--workers", "1", "-o", str(out)]
    assert main(args) == 0
    uid = load_dataset(out).uid
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "exists" in err and "--force" in err
    assert load_dataset(out).uid == uid  # untouched
    assert main([*args, "--force"]) == 0
    assert load_dataset(out).uid != uid
