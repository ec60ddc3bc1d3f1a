"""What a fitted pipeline accepts and what it returns: its input contract.

A pipeline is fitted on volumes of one grid and one voxel spacing (features are computed in
millimetres) and estimates one target (force by default). :class:`InputContract` records
the three, is saved in ``pipeline.json``, and is what a stream, ``hybridforce predict`` or
any other holder of a model checks new data against, so that a volume of another grid or
spacing is refused instead of silently giving wrong numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

from hybridforce.errors import InputError
from hybridforce.grid import check_grid_shape, check_spacing, format_spacing, same_spacing
from hybridforce.targets import FORCE, Target, get_target

__all__ = ["InputContract"]


@dataclass(frozen=True)
class InputContract:
    """The grid, voxel spacing and target of a pipeline.

    Attributes
    ----------
    shape : tuple of 3 int or None
        Working grid ``(Z, Y, X)`` of the volumes; None when unknown (not checked).
    spacing_mm : tuple of 3 float or None
        Voxel spacing ``(dz, dy, dx)`` in mm; None when unknown (not checked).
    target : Target
        What the pipeline estimates (names and units of its output columns).
    """

    shape: tuple[int, int, int] | None = None
    spacing_mm: tuple[float, float, float] | None = None
    target: Target = FORCE

    def __post_init__(self):
        if self.shape is not None:
            object.__setattr__(self, "shape", check_grid_shape(self.shape, what="grid shape"))
        if self.spacing_mm is not None:
            object.__setattr__(self, "spacing_mm", check_spacing(self.spacing_mm))

    @classmethod
    def of_dataset(cls, ds, target: Target | str | None = None) -> InputContract:
        """The contract of pipelines fitted on dataset ``ds``."""
        return cls(tuple(ds.shape), tuple(ds.spacing_mm), get_target(target))

    # -- checks --------------------------------------------------------------------------------
    def volume_problem(self, shape, spacing_mm=None) -> str | None:
        """Why a volume of ``shape`` (and ``spacing_mm``, when known) is refused, or None."""
        if len(tuple(shape)) != 3:
            return f"expected a (Z, Y, X) volume, got shape {tuple(shape)}"
        if self.shape is not None and tuple(shape) != self.shape:
            return f"shape {tuple(shape)} != model grid {self.shape}"
        if (spacing_mm is not None and self.spacing_mm is not None
                and not same_spacing(spacing_mm, self.spacing_mm)):
            return (f"voxel spacing {format_spacing(spacing_mm)} != model spacing "
                    f"{format_spacing(self.spacing_mm)}")
        return None

    def check_data(self, shape, spacing_mm, target: Target | str | None = None, *,
                   what: str) -> None:
        """Raise InputError naming ``what`` unless grid, spacing and target match."""
        problem = self.volume_problem(shape, spacing_mm)
        if problem:
            hint = ("; features are in mm, so resample the volumes to the model's spacing or "
                    "use a model fitted on this one") if "spacing" in problem else ""
            raise InputError(f"{what}: {problem}{hint}")
        if target is not None and get_target(target).name != self.target.name:
            raise InputError(f"{what}: carries target {get_target(target).name!r} but the "
                             f"model estimates {self.target.name!r}")

    # -- persistence ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready form (the ``contract`` block of ``pipeline.json``)."""
        return {"shape": None if self.shape is None else list(self.shape),
                "spacing_mm": None if self.spacing_mm is None else list(self.spacing_mm),
                "target": self.target.describe()}

    @classmethod
    def from_dict(cls, doc: dict, *, where: str = "contract") -> InputContract:
        """Read :meth:`to_dict`'s form; InputError naming ``where`` when it is malformed."""
        if not isinstance(doc, dict):
            raise InputError(f"{where}: expected a mapping, got {type(doc).__name__}")
        target_doc = doc.get("target") or {"name": "force"}
        target = get_target(target_doc.get("name"))
        if "columns" in target_doc:
            target.check_columns(target_doc["columns"], target_doc.get("units"), where=where)
        try:
            return cls(doc.get("shape"), doc.get("spacing_mm"), target)
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
