"""MetaDrive (``metadrive-simulator==0.4.3``) set-up for headless, offline use.

Two things MetaDrive wants before a :class:`metadrive.envs.ScenarioEnv` runs, both prepared here
in a cache directory we control (default ``$HPP_CACHE/metadrive`` or ``~/.cache/hpp/metadrive``),
never in the data directory:

* **Assets.** On engine start MetaDrive checks ``<asset_path>/version.txt`` and one grass texture
  (``AssetLoader.should_update_asset``) and, if either is missing, *downloads* its 3-D assets
  (``BaseEngine.try_pull_asset``). Headless (``use_render=False``) none of them is drawn. When the
  package's own assets are not installed, :func:`ensure_offline_assets` writes those two marker
  files under ``<cache>/assets``, points ``AssetLoader.asset_path`` there and replaces the
  download step by a check that never downloads (a missing marker is an error naming the
  directory). It says so once on stderr. Users with internet who want rendering run
  ``python -m metadrive.pull_asset`` once; then the package's assets are used untouched.
* **Dataset index.** ``ScenarioEnv(data_directory=D)`` reads ``D/dataset_summary.pkl``
  (file name -> metadata) and ``D/dataset_mapping.pkl`` (file name -> folder of that file,
  joined with ``D``; an absolute folder is used as is). :func:`write_dataset_index` writes both
  for a list of ScenarioNet pickles into ``<cache>/datasets/<hash of the file list>/``, mapping
  each file to its own (absolute) folder, so the pickles are read in place.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import sys
from pathlib import Path
from typing import Sequence

#: The MetaDrive release this module was written against (its asset marker names and config keys).
METADRIVE_VERSION = "0.4.3"
#: The one texture ``AssetLoader.should_update_asset()`` looks for (relative to the asset root).
GRASS_MARKER = ("textures", "grass1", "GroundGrassGreen002_COL_1K.jpg")

_ANNOUNCED = False


def default_cache_dir() -> Path:
    """``$HPP_CACHE/metadrive`` if set, else ``~/.cache/hpp/metadrive``."""
    root = os.environ.get("HPP_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "hpp") / "metadrive"


def require_metadrive():
    """Import :mod:`metadrive` or fail with the install hint."""
    try:
        import metadrive  # noqa: F401
        from metadrive.version import VERSION
    except ImportError as error:
        raise RuntimeError(
            "the MetaDrive simulator is not installed: pip install '.[metadrive]' "
            f"(metadrive-simulator=={METADRIVE_VERSION}) ({error})"
        ) from None
    return VERSION


def _markers_ok(root: Path, version: str) -> bool:
    version_file = root / "version.txt"
    if not version_file.is_file() or not root.joinpath(*GRASS_MARKER).exists():
        return False
    lines = version_file.read_text().splitlines()
    return bool(lines) and lines[0].replace(" ", "") == version


def ensure_offline_assets(cache_dir: str | Path | None = None, quiet: bool = False) -> Path:
    """Make MetaDrive start without downloading anything (module docstring); returns the asset
    directory in use. Idempotent; the stderr note is printed once per process."""
    global _ANNOUNCED
    version = require_metadrive()
    from metadrive.engine import base_engine
    from metadrive.engine.asset_loader import AssetLoader

    package_assets = Path(str(AssetLoader.asset_path))
    cache_assets = Path(cache_dir or default_cache_dir()) / "assets"
    if Path(str(AssetLoader.asset_path)) != cache_assets and _markers_ok(package_assets, version):
        return package_assets  # real assets pulled by the user: leave MetaDrive alone
    if not _markers_ok(cache_assets, version):
        cache_assets.joinpath(*GRASS_MARKER[:-1]).mkdir(parents=True, exist_ok=True)
        cache_assets.joinpath(*GRASS_MARKER).touch()
        (cache_assets / "version.txt").write_text(version + "\n")
    AssetLoader.asset_path = type(AssetLoader.asset_path)(str(cache_assets))

    def no_download() -> None:
        # Replaces BaseEngine.try_pull_asset: check, never download.
        if not _markers_ok(cache_assets, version):
            raise RuntimeError(
                f"MetaDrive asset markers missing in {cache_assets} (hpp never downloads "
                "assets; run `python -m metadrive.pull_asset` for the real ones)"
            )

    base_engine.BaseEngine.try_pull_asset = staticmethod(no_download)
    if not _ANNOUNCED and not quiet:
        print(
            f"hpp: MetaDrive's 3-D assets are not installed; running headless with marker files in "
            f"{cache_assets} (nothing is downloaded; `python -m metadrive.pull_asset` gets the real "
            "assets for rendering)",
            file=sys.stderr,
        )
    _ANNOUNCED = True
    return cache_assets


def write_dataset_index(
    files: Sequence[str | Path], cache_dir: str | Path | None = None, metadata: Sequence[dict] | None = None
) -> Path:
    """Write ``dataset_summary.pkl`` / ``dataset_mapping.pkl`` for ``files`` (ScenarioNet
    ``.pkl``; their order is MetaDrive's scenario index) and return the directory to pass as
    ``data_directory``. ``metadata``: optional summary entry per file (default ``{}``).

    Raises ``ValueError`` naming the files when two share a base name (MetaDrive keys scenarios
    by file name) or a file is not a ``.pkl``.
    """
    paths = [Path(f).resolve() for f in files]
    bad = [str(p) for p in paths if p.suffix != ".pkl"]
    if bad:
        raise ValueError(f"MetaDrive reads ScenarioNet .pkl files only: {bad}")
    seen: dict[str, Path] = {}
    for p in paths:
        if p.name in seen:
            raise ValueError(f"MetaDrive keys scenarios by file name; {seen[p.name]} and {p} collide")
        seen[p.name] = p
    key = hashlib.sha1("\n".join(map(str, paths)).encode()).hexdigest()[:16]
    out = Path(cache_dir or default_cache_dir()) / "datasets" / key
    out.mkdir(parents=True, exist_ok=True)
    meta = list(metadata) if metadata is not None else [{} for _ in paths]
    summary = {p.name: dict(m) for p, m in zip(paths, meta)}
    mapping = {p.name: str(p.parent) for p in paths}
    for name, obj in (("dataset_summary.pkl", summary), ("dataset_mapping.pkl", mapping)):
        tmp = out / f".{name}.tmp{os.getpid()}"
        with open(tmp, "wb") as handle:
            pickle.dump(obj, handle, protocol=4)
        os.replace(tmp, out / name)  # atomic: parallel runs on the same list do not clash
    return out
