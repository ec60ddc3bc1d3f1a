"""What a pipeline estimates: named target columns with their units.

A :class:`Target` names the columns of the ``y`` arrays a dataset carries and a pipeline
estimates (``(n, k)``, in SI-like storage units), how they are grouped for the per-sample
error, and in which units reports print them:

=========  ===============================================  ==========  ======================
target     columns (storage unit)                           groups      report units
=========  ===============================================  ==========  ======================
``force``  ``fx_N, fy_N, fz_N`` (N)                         force       mN
``pose``   ``tx_mm, ty_mm, tz_mm`` (mm), ``rx_deg, ry_deg,  translation µm, degrees
           rz_deg`` (degrees), the order of a hexapod's     rotation
           ``pos``
=========  ===============================================  ==========  ======================

Force is the default everywhere. A group's per-sample error is the mean absolute error
over its columns, so that the founding paper's per-sample MAE (the mean over Fx, Fy, Fz) is
the force group's; columns of different units are never averaged together.
"""

from __future__ import annotations

from dataclasses import dataclass

from hybridforce.errors import InputError, look_up_option

__all__ = ["Target", "TargetGroup", "FORCE", "POSE", "TARGETS", "get_target"]


@dataclass(frozen=True)
class TargetGroup:
    """Columns of a target that share a unit and are averaged into one per-sample error.

    Attributes
    ----------
    name : str
        ``"force"``, ``"translation"``, ``"rotation"``.
    columns : tuple of int
        Indices into the target's columns.
    report_unit : str
        Unit printed in tables and metric keys (``"mN"``, ``"um"``, ``"deg"``).
    report_scale : float
        Factor from the storage unit to ``report_unit`` (1e3 for N → mN and mm → µm).
    """

    name: str
    columns: tuple[int, ...]
    report_unit: str
    report_scale: float


@dataclass(frozen=True)
class Target:
    """A named target: columns, storage units, labels and error groups.

    Attributes
    ----------
    name : str
        Registry name (``"force"``, ``"pose"``).
    columns : tuple of str
        Column names, each ending in its storage unit (``"fx_N"``).
    units : tuple of str
        Storage unit of each column.
    labels : tuple of str
        Short labels for figures (``"Fx"``).
    groups : tuple of TargetGroup
        The error groups (see the module docstring).
    vector : bool
        Whether the columns are one physical vector (force: magnitude and angle errors are
        meaningful).
    headline : str
        The metric key that ranks pipelines (lower is better).
    """

    name: str
    columns: tuple[str, ...]
    units: tuple[str, ...]
    labels: tuple[str, ...]
    groups: tuple[TargetGroup, ...]
    vector: bool = False
    headline: str = "rmae"

    @property
    def n_columns(self) -> int:
        return len(self.columns)

    def group_of(self, column: int) -> TargetGroup:
        """The group holding column ``column``."""
        return next(g for g in self.groups if column in g.columns)

    def report_scale(self, column: int) -> float:
        """Factor from the storage unit of ``column`` to its report unit."""
        return self.group_of(column).report_scale

    def report_unit(self, column: int) -> str:
        """Report unit of ``column``."""
        return self.group_of(column).report_unit

    def describe(self) -> dict:
        """JSON-ready description (what a model's input contract and results.json record)."""
        return {"name": self.name, "columns": list(self.columns), "units": list(self.units)}

    def check_columns(self, columns, units=None, *, where: str = "") -> None:
        """Raise InputError unless ``columns`` (and ``units``) are this target's."""
        at = f"{where}: " if where else ""
        if tuple(columns) != self.columns:
            raise InputError(f"{at}target columns {list(columns)} are not those of target "
                             f"{self.name!r} ({list(self.columns)})")
        if units is not None and tuple(units) != self.units:
            raise InputError(f"{at}target units {list(units)} are not those of target "
                             f"{self.name!r} ({list(self.units)})")


FORCE = Target(
    name="force", columns=("fx_N", "fy_N", "fz_N"), units=("N", "N", "N"),
    labels=("Fx", "Fy", "Fz"), groups=(TargetGroup("force", (0, 1, 2), "mN", 1e3),),
    vector=True, headline="mae_mN")

POSE = Target(
    name="pose", columns=("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg"),
    units=("mm", "mm", "mm", "deg", "deg", "deg"), labels=("tx", "ty", "tz", "rx", "ry", "rz"),
    groups=(TargetGroup("translation", (0, 1, 2), "um", 1e3),
            TargetGroup("rotation", (3, 4, 5), "deg", 1.0)),
    vector=False, headline="rmae")

#: Targets by name.
TARGETS = {"force": FORCE, "pose": POSE}


def get_target(name: str | Target | None) -> Target:
    """The target named ``name`` (a Target is returned as it is; None is force)."""
    if name is None:
        return FORCE
    if isinstance(name, Target):
        return name
    return TARGETS[look_up_option(str(name), TARGETS, what="target")]
