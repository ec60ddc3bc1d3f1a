"""``hybridforce bench flow``: accuracy and speed of the 3D flow methods on simulator pairs.

For each working-grid size, a few phantom pairs with ground-truth displacement are
simulated (fixed seeds, so every run scores the same pairs) and each method —
``hybridforce`` (ours), ``skimage_ilk``, ``skimage_tvl1`` — is timed and scored in the same
run. Records: ``time_ms_median`` (median wall time of one flow), ``epe_tissue_vox`` (mean
end-point error, voxels, over tissue voxels: below the reference surface and outside the
tool's shadow), ``epe_contact_vox`` (over the contact zone: tissue voxels whose
ground-truth |u| is at least a quarter of the largest one in the tissue) and
``epe_lateral_vox`` (the (uy, ux) part of the end-point error over the tissue). Our method is
given the pairs' voxel spacing.
"""

from __future__ import annotations

import logging

import numpy as np

from hybridforce.bench.records import record
from hybridforce.features.flow import FLOW_METHODS, optical_flow_3d
from hybridforce.features.surfaces import surface_depth_map, tool_shadow_mask
from hybridforce.progress import progress
from hybridforce.timing import time_calls

__all__ = ["run", "evaluation_masks", "endpoint_errors", "lateral_endpoint_error"]

logger = logging.getLogger(__name__)

#: Simulator seeds of the benchmark pairs.
SEEDS = (0, 1, 2)


def evaluation_masks(reference, deformed, displacement) -> tuple[np.ndarray, np.ndarray]:
    """Tissue and contact masks of one pair, both boolean (Z, Y, X).

    Tissue: voxels more than one voxel below the reference surface, in A-scans that the
    tool does not shadow. Contact: tissue voxels with ground-truth |u| ≥ ¼ of its maximum.
    """
    surface = surface_depth_map(reference)
    shadow = tool_shadow_mask(reference, deformed)
    z = np.arange(reference.shape[0], dtype=np.float32)[:, None, None]
    tissue = (z > surface[None] + 1.0) & ~shadow[None]
    magnitude = np.linalg.norm(displacement, axis=0)
    contact = tissue & (magnitude >= 0.25 * magnitude[tissue].max())
    return tissue, contact


def endpoint_errors(flow, displacement, tissue, contact) -> tuple[float, float]:
    """Mean end-point error (voxels) over the tissue and the contact masks."""
    error = np.linalg.norm(np.asarray(flow, np.float64) - displacement, axis=0)
    return float(error[tissue].mean()), float(error[contact].mean())


def lateral_endpoint_error(flow, displacement, tissue) -> float:
    """Mean lateral (uy, ux) end-point error (voxels) over the tissue."""
    error = np.linalg.norm(np.asarray(flow, np.float64)[1:] - displacement[1:], axis=0)
    return float(error[tissue].mean())


def _timed_flow(pair, method: str, repeats: int, *, warmup: int, **kwargs):
    """Seconds of ``repeats`` flows of one pair, and the last flow."""
    flows = []

    def flow_once():
        flows.append(optical_flow_3d(pair.reference, pair.deformed, method=method, **kwargs))

    return time_calls(flow_once, repeats, warmup=warmup) / 1e3, flows[-1]


def run(sizes=(32, 64), repeats=None, device=None, suite: str = "simulator") -> list[dict]:
    """Benchmark records for every size and method (see the module docstring).

    Parameters
    ----------
    sizes : sequence of int
        Edges of the cubic working grids.
    repeats : int, optional
        Timed runs per pair for our method (default 5); the slower scikit-image backends are
        timed once per pair.
    device : str, optional
        Torch device of our method.
    suite : {"simulator", "generalisation"}
        The simulator's phantom pairs (this module), or the suite of cases the simulator
        does not make, against every peer (:mod:`hybridforce.bench.flow_generalisation`).
    """
    if suite == "generalisation":
        from hybridforce.bench.flow_generalisation import run as run_generalisation

        return run_generalisation(sizes=sizes, repeats=repeats, device=device)
    from hybridforce.sim import simulate_pair

    repeats = 5 if repeats is None else max(int(repeats), 1)
    records = []
    for size in sizes:
        pairs = [simulate_pair("phantom", shape=(size, size, size), seed=s) for s in SEEDS]
        masks = [evaluation_masks(p.reference, p.deformed, p.displacement) for p in pairs]
        for method in FLOW_METHODS:
            n_runs = repeats if method == "hybridforce" else 1
            times, tissue_epe, contact_epe, lateral_epe = [], [], [], []
            for k, (pair, (tissue, contact)) in enumerate(
                    progress(list(zip(pairs, masks)), total=len(pairs),
                             desc=f"flow {method} {size}")):
                kwargs = ({"device": device, "spacing_mm": pair.meta["spacing_mm"]}
                          if method == "hybridforce" else {})
                # warm-up once (allocations, lazy imports) for our method only
                seconds, flow = _timed_flow(pair, method, n_runs,
                                            warmup=int(method == "hybridforce" and k == 0),
                                            **kwargs)
                times.extend(seconds)
                t, c = endpoint_errors(flow, pair.displacement, tissue, contact)
                tissue_epe.append(t)
                contact_epe.append(c)
                lateral_epe.append(lateral_endpoint_error(flow, pair.displacement, tissue))
            extra = {"device": device or "cpu"} if method == "hybridforce" else {}
            records += [
                record(method, size, "time_ms_median", 1e3 * float(np.median(times)), "ms",
                       **extra),
                record(method, size, "epe_tissue_vox", float(np.mean(tissue_epe)), "voxels"),
                record(method, size, "epe_contact_vox", float(np.mean(contact_epe)), "voxels"),
                record(method, size, "epe_lateral_vox", float(np.mean(lateral_epe)), "voxels"),
            ]
            logger.info("flow %s %d³: %.1f ms, EPE tissue %.3f, contact %.3f, lateral %.3f",
                        method, size, *(r["value"] for r in records[-4:]))
        zero = [endpoint_errors(np.zeros_like(p.displacement), p.displacement, *m)
                for p, m in zip(pairs, masks)]
        records += [record("zero", size, "epe_tissue_vox", float(np.mean([z[0] for z in zero])),
                           "voxels"),
                    record("zero", size, "epe_contact_vox",
                           float(np.mean([z[1] for z in zero])), "voxels")]
    return records
