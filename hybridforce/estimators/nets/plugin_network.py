"""Plugin network architectures: the module a plugin registers, checked and built.

A plugin architecture (:mod:`hybridforce.plugins`, group ``hybridforce.architectures``) is a
``torch.nn.Module`` class built as ``cls(pair_shape=(2, Z, Y, X), n_outputs=m,
**network_params)`` on the network's grid; its forward maps float32 pairs ``(B, 2, Z, Y,
X)`` to ``(B, m)``. :class:`~.estimator.CNNForceEstimator` trains it like a built-in.
"""

from __future__ import annotations

import torch

from hybridforce.errors import InputError

__all__ = ["check_network_params", "plugin_network"]


def check_network_params(arch, network_params) -> None:
    """``network_params`` only for a plugin architecture ``arch`` (an
    :class:`~.architectures.Architecture`), and then keywords of its module's constructor
    (the nearest one suggested).

    Raises
    ------
    InputError
        Parameters for a built-in, unknown keywords, or a plugin class that is not a
        ``torch.nn.Module`` taking ``pair_shape`` and ``n_outputs``.
    """
    params = network_params or {}
    if not isinstance(params, dict):
        raise InputError(f"The 'network_params' parameter of CNNForceEstimator must be a "
                         f"mapping or None. Got {params!r} instead.")
    if arch.plugin is None:
        if params:
            raise InputError(f"network_params: the built-in architecture {arch.name!r} "
                             "takes width, n_blocks and concat_after instead (network_params "
                             "is for plugin architectures)")
        return
    import inspect

    from hybridforce.errors import nearest_name

    module = arch.plugin.load()
    if not (isinstance(module, type) and issubclass(module, torch.nn.Module)):
        raise InputError(f"CNN architecture {arch.name!r} of package {arch.plugin.package}: "
                         f"{arch.plugin.value} is not a torch.nn.Module class")
    signature = inspect.signature(module.__init__).parameters
    if any(p.kind is p.VAR_KEYWORD for p in signature.values()):
        return
    valid = set(signature) - {"self", "pair_shape", "n_outputs"}
    for key in ("pair_shape", "n_outputs"):
        if key not in signature:
            raise InputError(f"CNN architecture {arch.name!r} of package "
                             f"{arch.plugin.package}: its constructor must take {key!r}")
    for key in params:
        if key not in valid:
            hint = nearest_name(key, valid)
            raise InputError(f"network_params: unknown parameter {key!r} of "
                             f"{arch.plugin.value}"
                             f"{f'; did you mean {hint!r}?' if hint else ''} (valid: "
                             f"{', '.join(sorted(valid)) or 'none'})")


def plugin_network(arch, grid, n_outputs: int, params: dict) -> torch.nn.Module:
    """A plugin architecture's module for pairs on ``grid``, its output shape checked on a
    batch of one (so that a wrong module is one line before training, not a loss error)."""
    cls = arch.plugin.load()
    where = f"CNN architecture {arch.name!r} of package {arch.plugin.package}"
    pair_shape = (2, *(int(s) for s in grid))
    try:
        network = cls(pair_shape=pair_shape, n_outputs=n_outputs, **params)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {type(exc).__name__}: {exc}") from None
    if not isinstance(network, torch.nn.Module):
        raise InputError(f"{where}: built a {type(network).__name__}, not a torch.nn.Module")
    with torch.no_grad():
        was = network.training
        network.eval()
        out = network(torch.zeros((1, *pair_shape)))
        network.train(was)
    if tuple(getattr(out, "shape", ())) != (1, n_outputs):
        raise InputError(f"{where}: a batch of shape {(1, *pair_shape)} gave an output of "
                         f"shape {tuple(getattr(out, 'shape', ()))}, expected "
                         f"{(1, n_outputs)}")
    return network
