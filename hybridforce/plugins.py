"""Components from other installed packages: Python entry points, as pytest and napari use them.

A package registers components in its metadata, one entry point per component, in the
group of its kind; the entry point's name is the name a study YAML uses, its value a class::

    # pyproject.toml of a researcher's package
    [project.entry-points."hybridforce.estimators"]
    my_ridge = "my_package.estimators:MyRidge"

==================================  =============================================================
group                               the class
==================================  =============================================================
``hybridforce.features``            a scikit-learn transformer over pairs ``(n, 2, Z, Y, X)``;
                                    its constructor takes ``spacing_mm`` (dz, dy, dx) in mm,
                                    which the study sets from the data set; ``transform``
                                    returns ``(n, k)`` descriptors named by
                                    ``get_feature_names_out()``; per-sample (fit learns nothing)
``hybridforce.estimators``          a scikit-learn regressor on ``(n, k)`` features; one whose
                                    ``predict(X, return_std=True)`` returns ``(mean, std)`` gets
                                    coverage and the Kalman smoother
``hybridforce.smoothers``           a temporal smoother with the face of
                                    :class:`~hybridforce.estimators.KalmanForceSmoother`
``hybridforce.architectures``       a ``torch.nn.Module`` built as ``cls(pair_shape=(2, Z, Y,
                                    X), n_outputs=m, **network_params)`` whose forward maps
                                    ``(B, 2, Z, Y, X)`` float32 pairs to ``(B, m)``; trained by
                                    :class:`~hybridforce.estimators.nets.CNNForceEstimator`
==================================  =============================================================

A YAML still names no import path: only what an installed package declared can be used.
This module finds the entry points (:func:`plugins`), loads a class with a one-line error
when its package is broken (:meth:`Plugin.load`), and checks, when a saved model is read,
that the package which fitted it is installed in the same version (:func:`check_recorded`).
From Python (notebooks), :func:`local_components` lends classes of the caller's own code
under names for the duration of a block, without any package.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import metadata

from hybridforce.errors import InputError

__all__ = ["GROUPS", "Plugin", "plugins", "find_plugin", "plugin_of", "local_components",
           "check_recorded", "LOCAL_PACKAGE"]

logger = logging.getLogger(__name__)

#: Component kind -> entry-point group.
GROUPS = {"feature": "hybridforce.features", "estimator": "hybridforce.estimators",
          "smoother": "hybridforce.smoothers", "architecture": "hybridforce.architectures"}
#: The "package" of components lent from Python by :func:`local_components`.
LOCAL_PACKAGE = "<python>"


@dataclass(frozen=True)
class Plugin:
    """One component of another package (or of the caller's code).

    Attributes
    ----------
    kind : {"feature", "estimator", "smoother", "architecture"}
    name : str
        The name a YAML uses (the entry point's name).
    value : str
        ``"module:Class"`` (the entry point's value).
    package, version : str
        The distribution that declared it and its installed version
        (:data:`LOCAL_PACKAGE` and "" for :func:`local_components`).
    """

    kind: str
    name: str
    value: str
    package: str
    version: str
    _class: type | None = field(default=None, compare=False, repr=False)

    @property
    def group(self) -> str:
        return GROUPS[self.kind]

    def load(self) -> type:
        """The class; :class:`InputError` naming the package when it cannot be imported."""
        if self._class is not None:
            return self._class
        return _load(self.kind, self.name, self.value, self.package, self.version)

    def record(self) -> dict:
        """What a saved model keeps of its plugin (checked by :func:`check_recorded`)."""
        return {"kind": self.kind, "name": self.name, "value": self.value,
                "package": self.package, "version": self.version}


@functools.cache
def _load(kind: str, name: str, value: str, package: str, version: str) -> type:
    module, _, attribute = value.partition(":")
    try:
        import importlib

        obj = importlib.import_module(module.strip())
        for part in attribute.strip().split(".") if attribute else []:
            obj = getattr(obj, part)
    except Exception as exc:  # noqa: BLE001 - whatever a broken plugin raises on import
        raise InputError(f"{kind} {name!r} of package {package} {version}: cannot import "
                         f"{value!r} ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, type):
        raise InputError(f"{kind} {name!r} of package {package} {version}: {value!r} is a "
                         f"{type(obj).__name__}, not a class")
    return obj


_LOCAL: dict[str, dict[str, Plugin]] = {kind: {} for kind in GROUPS}
_LOCAL_LOCK = threading.Lock()


@functools.lru_cache(maxsize=1)
def _installed() -> dict[str, dict[str, Plugin]]:
    """Every installed entry point of the four groups, by kind and name (first package by
    name wins a name two packages declare; a warning names both)."""
    found: dict[str, dict[str, Plugin]] = {kind: {} for kind in GROUPS}
    for kind, group in GROUPS.items():
        points = sorted(metadata.entry_points(group=group),
                        key=lambda ep: ((ep.dist.name if ep.dist else "") or "", ep.name))
        for ep in points:
            dist = ep.dist
            plugin = Plugin(kind, ep.name, ep.value, dist.name if dist else "?",
                            dist.version if dist else "?")
            earlier = found[kind].get(ep.name)
            if earlier is not None:
                logger.warning("%s %r is declared by %s and by %s; using %s's", kind, ep.name,
                               earlier.package, plugin.package, earlier.package)
                continue
            found[kind][ep.name] = plugin
    return found


def plugins(kind: str) -> dict[str, Plugin]:
    """The plugin components of ``kind``: installed entry points and, inside
    :func:`local_components`, the caller's classes (these win over installed ones)."""
    with _LOCAL_LOCK:
        return {**_installed()[kind], **_LOCAL[kind]}


def find_plugin(kind: str, name: str) -> Plugin | None:
    """The plugin ``name`` of ``kind``, or None."""
    return plugins(kind).get(str(name))


def plugin_of(component, kinds, exclude=()) -> Plugin | None:
    """The plugin of one of ``kinds`` whose class ``component`` is an instance of (None for
    a built-in); plugins named in ``exclude`` (shadowed names) are passed over, as are
    plugins whose package cannot be imported."""
    for kind in kinds:
        for name, plugin in plugins(kind).items():
            if name in exclude:
                continue
            try:
                if type(component) is plugin.load():
                    return plugin
            except InputError:
                continue
    return None


def refresh() -> None:
    """Forget what was found (after installing a package into a running process)."""
    _installed.cache_clear()
    _load.cache_clear()


def _kind_of(key: str) -> str:
    """``"estimators"`` or ``"estimator"`` (or the group's full name) -> ``"estimator"``."""
    for kind, group in GROUPS.items():
        if key in (kind, kind + "s", group):
            return kind
    raise InputError(f"components: unknown kind {key!r} (one of {', '.join(GROUPS)})")


@contextlib.contextmanager
def local_components(components: Mapping[str, Mapping[str, type]] | None) -> Iterator[None]:
    """Lend classes of the caller's own code as components inside the block.

    Parameters
    ----------
    components : mapping
        Kind (``"feature"``/``"features"``, ``"estimator"``, ``"smoother"``,
        ``"architecture"``) -> name -> class, e.g. ``{"estimators": {"my_ridge": MyRidge}}``.
        The names are then valid in the study's pipelines, exactly like a plugin's.
    """
    lent = []
    for key, table in (components or {}).items():
        kind = _kind_of(key)
        for name, cls in table.items():
            if not isinstance(cls, type):
                raise InputError(f"components.{key}.{name}: expected a class, got "
                                 f"{type(cls).__name__}")
            value = f"{cls.__module__}:{cls.__qualname__}"
            lent.append((kind, str(name), Plugin(kind, str(name), value, LOCAL_PACKAGE, "",
                                                 cls)))
    with _LOCAL_LOCK:
        saved = {kind: dict(table) for kind, table in _LOCAL.items()}
        for kind, name, plugin in lent:
            _LOCAL[kind][name] = plugin
    try:
        yield
    finally:
        with _LOCAL_LOCK:
            for kind in _LOCAL:
                _LOCAL[kind] = saved[kind]


def check_recorded(record: Mapping, where: str) -> Plugin:
    """The plugin a saved model was fitted with, checked against what is installed here.

    Raises
    ------
    InputError
        One line naming the package: not installed, another version, or a different class
        under the recorded name.
    """
    kind, name = record.get("kind"), record.get("name")
    package, version = record.get("package"), record.get("version")
    if kind not in GROUPS or not isinstance(name, str):
        raise InputError(f"{where}: damaged plugin record {dict(record)!r}")
    plugin = find_plugin(kind, name)
    if plugin is None and package == LOCAL_PACKAGE:
        raise InputError(f"{where}: fitted with {kind} {name!r}, the caller's own class "
                         f"{record.get('value')}; pass it again with components=...")
    if plugin is None:
        raise InputError(f"{where}: fitted with {kind} {name!r} of package {package} "
                         f"{version}, which is not installed here; install {package}=="
                         f"{version}")
    if package != LOCAL_PACKAGE and (plugin.package != package or plugin.version != version):
        raise InputError(f"{where}: fitted with {kind} {name!r} of package {package} "
                         f"{version}, but {plugin.package} {plugin.version} is installed "
                         f"here; install {package}=={version}")
    if package != LOCAL_PACKAGE and plugin.value != record.get("value"):
        raise InputError(f"{where}: {kind} {name!r} of package {package} was "
                         f"{record.get('value')!r} when fitted, {plugin.value!r} here")
    return plugin
