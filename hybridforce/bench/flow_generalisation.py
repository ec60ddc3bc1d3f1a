"""The flow's generalisation suite: ours and every peer on cases the simulator cannot make.

Cases come from :mod:`hybridforce.bench.flow_cases` (analytic fields with exact ground
truth on complex speckle of three sizes and on real needle volumes; anisotropies 1:1, 1:4,
1:8). Every method runs on the same cases in the same run. Ours is told each case's voxel
spacing; the peers (:mod:`hybridforce.bench.flow_peers`) work on the voxel grid.

Records (``hybridforce bench`` format), one per case, method and metric:
``epe_tissue_vox``, ``epe_contact_vox`` (mean end-point error in voxels over the case's
tissue and contact masks) and ``time_ms`` (wall time of one flow; ours: the median of
``repeats`` runs), with extra keys ``family``, ``texture``, ``anisotropy``, ``shape`` and
``case``; then per (size, family) summary records over the textures and anisotropies of
that size: ``epe_tissue_vox_mean``, ``epe_contact_vox_mean`` and ``time_ms_median``.
"""

from __future__ import annotations

import logging

import numpy as np

from hybridforce.bench.flow_cases import FAMILIES, TEXTURES, generalisation_cases
from hybridforce.bench.flow_peers import PEERS, peer_available
from hybridforce.timing import time_calls

__all__ = ["run", "suite_grids", "case_records", "OURS"]

logger = logging.getLogger(__name__)

#: Record name of our flow.
OURS = "hybridforce"


def suite_grids(sizes) -> list[tuple[tuple[int, int, int], tuple[int, ...], tuple[str, ...]]]:
    """(shape, anisotropies, textures) of the suite for ``sizes`` (32, 64 or 256).

    32 → 32³ at 1:1, every texture; 64 → 64³ at 1:1 (every texture) and at 1:4 and 1:8
    (``speckle`` and ``needle``); 256 → 256 × 64 × 64 at 1:4 (``speckle`` and ``needle``).
    """
    grids = []
    for size in sizes:
        size = int(size)
        if size == 64:
            grids += [((64, 64, 64), (1,), TEXTURES),
                      ((64, 64, 64), (4, 8), ("speckle", "needle"))]
        elif size == 256:
            grids.append(((256, 64, 64), (4,), ("speckle", "needle")))
        else:
            grids.append(((size, size, size), (1,), TEXTURES))
    return grids


def _ours(case, repeats, device):
    from hybridforce.features import optical_flow_3d

    kwargs = dict(spacing_mm=case.spacing_mm, device=device)
    flows = []

    def flow_once():
        flows.append(optical_flow_3d(case.reference, case.deformed, **kwargs))

    times_ms = time_calls(flow_once, repeats, warmup=1)     # the warm-up call is not timed
    return flows[-1], float(np.median(times_ms)) / 1e3


def _peer(method: str, case):
    """A peer's flow of one case and its wall time (s), run once."""
    flows = []
    seconds = time_calls(lambda: flows.append(PEERS[method](case.reference, case.deformed)),
                         1, warmup=0)[0] / 1e3
    return flows[-1], seconds


def case_records(case, methods, repeats: int = 3, device=None) -> list[dict]:
    """Records of every method on one case (see the module docstring)."""
    from hybridforce.bench.records import record

    extra = dict(family=case.family, texture=case.texture, anisotropy=case.anisotropy,
                 shape=list(case.shape), case=case.name)
    size = max(case.shape)
    out = []
    for method in methods:
        if method == OURS:
            flow, seconds = _ours(case, repeats, device)
        else:
            flow, seconds = _peer(method, case)
        error = np.linalg.norm(np.asarray(flow, np.float64) - case.displacement, axis=0)
        out += [record(method, size, "epe_tissue_vox", float(error[case.tissue].mean()),
                       "voxels", **extra),
                record(method, size, "epe_contact_vox", float(error[case.contact].mean()),
                       "voxels", **extra),
                record(method, size, "time_ms", 1e3 * seconds, "ms", **extra)]
    zero = np.linalg.norm(case.displacement, axis=0)
    out += [record("zero", size, "epe_tissue_vox", float(zero[case.tissue].mean()), "voxels",
                   **extra),
            record("zero", size, "epe_contact_vox", float(zero[case.contact].mean()),
                   "voxels", **extra)]
    return out


def _summaries(records) -> list[dict]:
    from hybridforce.bench.records import record

    out = []
    keys = sorted({(r["name"], r["size"], r["family"]) for r in records})
    for name, size, family in keys:
        rows = [r for r in records if (r["name"], r["size"], r["family"]) == (name, size,
                                                                               family)]
        for metric, stat, unit in (("epe_tissue_vox", "mean", "voxels"),
                                   ("epe_contact_vox", "mean", "voxels"),
                                   ("time_ms", "median", "ms")):
            values = [r["value"] for r in rows if r["metric"] == metric]
            if values:
                value = np.mean(values) if stat == "mean" else np.median(values)
                out.append(record(name, size, f"{metric}_{stat}", float(value), unit,
                                  family=family, n_cases=len(values)))
    return out


def run(sizes=(64,), repeats=None, device=None, *, families=FAMILIES, methods=None,
        seed: int = 0) -> list[dict]:
    """Records of ours and every available peer on the suite's cases.

    Parameters
    ----------
    sizes : sequence of int
        Which grids (:func:`suite_grids`): 32, 64, 256.
    repeats : int, optional
        Timed runs of our flow per case (median reported; default 3). Peers run once.
    device : str, optional
        Torch device of our flow.
    families : sequence of str
        Subset of :data:`~hybridforce.bench.flow_cases.FAMILIES`.
    methods : sequence of str, optional
        ``"hybridforce"`` and peer names (default: ours and every peer that imports; a
        missing SimpleITK is logged and skipped).
    seed : int
        Texture and noise seed of the cases.
    """
    repeats = 3 if repeats is None else max(int(repeats), 1)
    if methods is None:
        methods = [OURS] + list(PEERS)
    available = []
    for m in methods:
        if m == OURS or peer_available(m):
            available.append(m)
        else:
            logger.info("flow peer %s skipped: its backend does not import here", m)
    records = []
    for shape, anisotropies, textures in suite_grids(sizes):
        for case in generalisation_cases((shape,), anisotropies, families, textures, seed):
            rows = case_records(case, available, repeats, device)
            records += rows
            logger.info("%s: %s", case.name, ", ".join(
                f"{r['name']} {r['value']:.3f}" for r in rows
                if r["metric"] == "epe_contact_vox"))
    return records + _summaries(records)
