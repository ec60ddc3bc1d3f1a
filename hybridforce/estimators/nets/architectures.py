"""The five network variants of Gessert et al. (IJCARS 2018) and the input each one sees.

Every variant takes the same ``X`` of shape ``(n, 2, Z, Y, X)`` (channel 0 the reference,
channel 1 the deformed volume) and turns it into the tensor its network reads:

============== ======= ========= ============================================================
name           conv    paths     network input per sample
============== ======= ========= ============================================================
siamcnn        3D      2, shared ``(2, Z, Y, X)``: reference and deformed volume
diffcnn_minus  3D      1         ``(1, Z, Y, X)``: deformed − reference
diffcnn_plus   3D      1         ``(1, Z, Y, X)``: deformed + reference
surfcnn_mip    2D      2, shared ``(2, Y, X)``: maximum-intensity projections along Z
surfcnn_depth  2D      2, shared ``(2, Y, X)``: argmax-depth maps divided by Z
============== ======= ========= ============================================================

A plugin architecture (:mod:`hybridforce.plugins`, group ``hybridforce.architectures``)
reads the pair itself: ``(2, Z, Y, X)``, reference and deformed volume, on the network's
grid; what it makes of them is its own business.

This module is free of torch so that names and inputs can be checked without loading it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.features.surfaces import max_intensity_projection, surface_depth_map

__all__ = ["Architecture", "ARCHITECTURES", "architecture", "architecture_names",
           "prepare_input", "network_input_shape"]


@dataclass(frozen=True)
class Architecture:
    """What distinguishes one variant: convolution dimensionality, paths and input.

    Attributes
    ----------
    name : str
        Registry name.
    spatial_dims : {2, 3}
        2D convolutions on ``(Y, X)`` maps or 3D convolutions on ``(Z, Y, X)`` volumes.
    siamese : bool
        Two weight-shared paths (reference, deformed) joined by channel concatenation;
        otherwise one path on a single combined channel.
    description : str
        One line for reports.
    plugin : Plugin or None
        The package that provides the network class (None for the built-in ones).
    """

    name: str
    spatial_dims: int
    siamese: bool
    description: str
    plugin: object = None

    @property
    def in_channels(self) -> int:
        """Channels of the network input: 2 for Siamese variants and plugins (the pair),
        1 otherwise."""
        return 2 if self.siamese or self.plugin is not None else 1


#: Variant name -> :class:`Architecture`.
ARCHITECTURES: dict[str, Architecture] = {
    a.name: a for a in (
        Architecture("siamcnn", 3, True,
                     "Siamese 3D ResNet on the reference and the deformed volume"),
        Architecture("diffcnn_minus", 3, False,
                     "single-path 3D ResNet on deformed − reference"),
        Architecture("diffcnn_plus", 3, False,
                     "single-path 3D ResNet on deformed + reference"),
        Architecture("surfcnn_mip", 2, True,
                     "Siamese 2D ResNet on maximum-intensity projections"),
        Architecture("surfcnn_depth", 2, True,
                     "Siamese 2D ResNet on argmax-depth maps (normalised by Z)"),
    )
}


def architecture_names() -> list[str]:
    """Built-in and plugin architecture names (built-ins first)."""
    from hybridforce.plugins import plugins

    return list(ARCHITECTURES) + sorted(n for n in plugins("architecture")
                                        if n not in ARCHITECTURES)


def architecture(name: str) -> Architecture:
    """The built-in variant ``name``, or a plugin's (3D, reading the pair as it is).

    Raises
    ------
    InputError
        Neither (with the nearest valid name).
    """
    from hybridforce.errors import look_up_option
    from hybridforce.plugins import find_plugin

    if name in ARCHITECTURES:
        return ARCHITECTURES[name]
    plugin = find_plugin("architecture", name)
    if plugin is None:
        look_up_option(str(name), architecture_names(), what="CNN architecture")
    return Architecture(name, 3, False, f"{plugin.value} (package {plugin.package} "
                        f"{plugin.version})".strip(), plugin)


def network_input_shape(architecture_name: str, volume_shape) -> tuple[int, ...]:
    """Shape ``(C, *spatial)`` of one network input for pairs of volumes ``(Z, Y, X)``."""
    arch = architecture(architecture_name)
    z, y, x = (int(s) for s in volume_shape)
    spatial = (z, y, x) if arch.spatial_dims == 3 else (y, x)
    return (arch.in_channels, *spatial)


def prepare_input(architecture: str, pairs: np.ndarray) -> np.ndarray:
    """Turn pairs of volumes into the network input of ``architecture``.

    Parameters
    ----------
    architecture : str
        A key of :data:`ARCHITECTURES`; any other name (a plugin's) gets the pairs.
    pairs : ndarray of shape (k, 2, Z, Y, X)
        Channel 0 the reference, channel 1 the deformed volume, intensities in [0, 1].

    Returns
    -------
    ndarray of shape (k, C, Z, Y, X) or (k, C, Y, X), float32
        See the module docstring; depth maps are in units of the volume depth Z, so that
        0 is the first row and 1 the bottom of the volume.
    """
    pairs = np.asarray(pairs, dtype=np.float32)
    reference, deformed = pairs[:, 0], pairs[:, 1]
    if architecture == "siamcnn":
        return np.ascontiguousarray(pairs)
    if architecture == "diffcnn_minus":
        return (deformed - reference)[:, None]
    if architecture == "diffcnn_plus":
        return (deformed + reference)[:, None]
    if architecture == "surfcnn_mip":
        project = max_intensity_projection
        scale = 1.0
    elif architecture == "surfcnn_depth":
        project = surface_depth_map
        scale = 1.0 / pairs.shape[2]
    else:       # a plugin architecture reads the pair itself
        return np.ascontiguousarray(pairs)
    maps = np.stack([np.stack([project(ref), project(dfm)])
                     for ref, dfm in zip(reference, deformed)])
    return (maps * np.float32(scale)).astype(np.float32, copy=False)
