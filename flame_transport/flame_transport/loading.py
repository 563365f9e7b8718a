"""Objects named by `module:attribute` in ROS parameters (ClientApps, models, strategies)."""

import importlib


def load_object(spec: str, what: str):
    """Import `module:attribute`, with an error that says which part failed."""
    module_name, sep, attribute = spec.partition(":")
    if not sep or not module_name or not attribute:
        raise ValueError(f"{what} '{spec}' is not of the form 'module:attribute'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ValueError(f"{what} '{spec}': cannot import module '{module_name}' ({err})") from err
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise ValueError(f"{what} '{spec}': module '{module_name}' has no attribute '{attribute}'") from None
