"""irmap framework: the code every irmap process shares.

Bus, messages and codec, node runner, plugin registry, manifest, launcher and
CLI. It imports no node kind: kinds are found through the ``irmap.nodes``
entry-point group (see :mod:`framework.plugins`).
"""

__version__ = "0.1.0"


def installed_version(missing: str) -> str:
    """The installed irmap distribution's version (what ``irmap --version`` says), or ``missing`` when
    this runs from a source tree that was never installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("irmap")
    except PackageNotFoundError:
        return missing
