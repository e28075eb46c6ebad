"""Files a config names, and the files irmap ships.

**Relative paths resolve from the file that names them.** A manifest's
``world: worlds/demo.yaml`` is ``worlds/demo.yaml`` beside the manifest,
wherever the command runs: :data:`InFile` is the validator, and the manifest
loader passes the manifest's folder as the pydantic validation context
(``{"base_dir": ...}``). A ``--set`` value is the user's, typed in a shell:
it resolves from the current folder (:func:`framework.manifest.load_manifest`).
Without a context (a config built in code, a runner's spec with absolute
paths) a path stays as it is.

**Shipped files** (the manifests, worlds and range model of ``deploy/``) are
package data: :func:`shipped` finds them in the source tree and in an
installed wheel alike, so ``irmap launch demo`` runs from any folder.
"""

from __future__ import annotations

from pathlib import Path
from collections.abc import Callable
from typing import Annotated, Any

import pydantic

#: ``deploy/`` in the source tree, ``irmap/deploy/`` in a wheel: beside this package either way
DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def _from_base(value: Any, info: pydantic.ValidationInfo) -> Any:
    base = (info.context or {}).get("base_dir") if isinstance(info.context, dict) else None
    if base is not None and isinstance(value, (str, Path)) and str(value):
        path = Path(value).expanduser()
        if not path.is_absolute():
            return Path(base) / path
    return value


#: put before a path type: ``Annotated[pydantic.FilePath, InFile, ...]``
InFile = pydantic.BeforeValidator(_from_base)


def ValidFile(load: Callable[[Path], Any], what: str) -> Any:  # noqa: N802 (a type, as pydantic's)
    """A config field naming a file that ``load`` must read without error (a ``ManifestError``'s
    problems become the field's), so that ``irmap check`` catches a broken one before anything starts.
    Relative paths resolve from the manifest's folder (:data:`InFile`)."""
    from irmap.framework.errors import ManifestError

    def check(path: Path) -> Path:
        try:
            load(path)
        except ManifestError as exc:
            head = exc.headline.removeprefix(f"{path}: ").removeprefix(f"{path}")
            head = "" if head in ("invalid", f"invalid {what}") else head  # the problems say it all
            raise ValueError("\n      ".join([f"{what} {path} is invalid:" + (f" {head}" if head else "")]
                                             + exc.problems)) from None
        return path

    return Annotated[pydantic.FilePath, InFile, pydantic.AfterValidator(check)]


def shipped(name: str) -> Path:
    """A shipped file, by its path inside ``deploy/`` (``worlds/demo.yaml``, ``range_model.json``)."""
    return DEPLOY / name


def shipped_manifests() -> dict[str, Path]:
    """The shipped session manifests by name (``demo`` is ``deploy/demo.yaml``)."""
    return {p.stem: p for p in sorted(DEPLOY.glob("*.yaml"))}


def manifest_path(arg: str | Path) -> Path:
    """A manifest given on the command line: a file, or else the name of a shipped one (``demo``)."""
    path = Path(arg)
    if path.exists() or path.suffix or "/" in str(arg):
        return path
    return shipped_manifests().get(str(arg), path)
