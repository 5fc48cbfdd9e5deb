"""DEM downloads through pooch: a cache folder, a SHA-256 check, and no half-written file under the real name."""

from __future__ import annotations

import os
import shutil
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

# Public DEMs a user can fetch (see ../shared/dem/README.md). The SLDEM2015 entry is a
# folder of tiles: pick a tile file from it; fetch() refuses the folder itself.
KNOWN_DEMS: dict[str, str] = {
    # NASA GSFC PGDA, LOLA 5 m/px south-pole site (Barker et al. 2021), GeoTIFF, ~61 MB.
    "shoemaker_5mpp": "https://pgda.gsfc.nasa.gov/data/LOLA_5mpp/Shoemaker/Shoemaker_final_adj_5mpp_surf.tif",
    # LOLA LDEM_16, global 16 px/deg (~1.9 km/px), PDS3 .IMG (+ .LBL fetched beside it), ~33 MB.
    "ldem_16": "https://imbrium.mit.edu/DATA/LOLA_GDR/CYLINDRICAL/IMG/LDEM_16.IMG",
    # SLDEM2015 512 px/deg (~59 m/px) equatorial tiles, PDS3 float32 km, a folder of tiles.
    "sldem2015_512ppd_tiles": "https://pds-geosciences.wustl.edu/lro/lro-l-lola-3-rdr-v1/lrolol_1xxx/data/sldem2015/tiles/float_img/",
}
# SHA-256 per URL, checked on download and on each cache hit. None until measured (the
# archives publish none, and the machines this was written on cannot reach them): fill
# one in from `sha256sum` of a good download.
KNOWN_HASHES: dict[str, str | None] = {url: None for url in KNOWN_DEMS.values()}


def cache_dir() -> Path:
    """The DEM cache folder (not created here): ``$LUNAR_DEMO_DATA/dem``, else
    ``$XDG_DATA_HOME/lunar-demo/dem``, else ``~/.local/share/lunar-demo/dem``."""
    root, xdg = os.environ.get("LUNAR_DEMO_DATA"), os.environ.get("XDG_DATA_HOME")
    if root:
        return Path(root).expanduser() / "dem"
    return (Path(xdg).expanduser() if xdg else Path.home() / ".local" / "share") / "lunar-demo" / "dem"


def fetch(url: str, cache_dir: str | os.PathLike[str] | None = None, *, force: bool = False, timeout_s: float = 60.0,
          sha256: str | None = None) -> Path:
    """Download a public DEM file into the cache, or return the cached copy.

    For a PDS3 ``.IMG`` the detached ``.LBL`` beside it comes too (best effort: a missing
    label is not an error here; ``read_dem`` asks for it). ``file://`` URLs work, for
    offline use and tests.

    Args:
        url: the file's URL, or a name in :data:`KNOWN_DEMS`.
        cache_dir: folder to store the file in; default :func:`cache_dir`.
        force: download again even when the file is cached (the old copy stays until
            the new one is whole).
        timeout_s: network timeout per read [s].
        sha256: the file's SHA-256 (default :data:`KNOWN_HASHES`): a cached copy that
            does not match is downloaded again, a download that does not match is refused.

    Raises:
        DemError: the URL names no file, or the download fails or has the wrong hash.
    """
    import pooch

    from .dem import DemError

    url = KNOWN_DEMS.get(url, url)
    known = sha256 or KNOWN_HASHES.get(url)
    parsed = urllib.parse.urlparse(url)
    name = urllib.parse.unquote(parsed.path.rsplit("/", 1)[-1])
    if parsed.scheme not in ("http", "https", "file"):
        raise DemError(f"{url}: not an http(s):// or file:// URL, nor a name in KNOWN_DEMS ({', '.join(KNOWN_DEMS)})")
    if not name or name in (".", "..") or parsed.path.endswith("/"):
        raise DemError(f"{url}: names a folder, not a file; pick one DEM file (tile) inside it and fetch that URL")
    dest = (Path(cache_dir).expanduser() if cache_dir is not None else _default_cache_dir()) / name
    if dest.is_file() and not force and (known is None or pooch.file_hash(str(dest)) == known):
        return dest  # a cache hit touches no network, even for a missing .LBL (force=True gets both)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DemError(f"{dest.parent}: cannot create the DEM cache folder ({exc}); set LUNAR_DEMO_DATA to a "
                       "writable folder") from exc
    try:
        _retrieve(url, dest, known, timeout_s)
    except Exception as exc:  # requests' and OSError for the transfer, ValueError for a wrong hash
        if isinstance(exc, ValueError) and "hash" in str(exc).lower():
            raise DemError(f"{url}: the download does not match its SHA-256 {known} ({exc}); the file changed "
                           "upstream or was corrupted; check the URL and the hash") from None
        raise DemError(f"{url}: download failed ({exc}); check the URL and the network, or download the file by "
                       f"hand to {dest}") from exc
    stem, ext = parsed.path[: -len(dest.suffix)], dest.suffix
    if ext.lower() == ".img" and (force or not any(dest.with_suffix(e).is_file() for e in (".lbl", ".LBL"))):
        for e in (".LBL", ".lbl") if ext.isupper() else (".lbl", ".LBL"):  # PDS archives are mostly upper case
            try:
                _retrieve(urllib.parse.urlunparse(parsed._replace(path=stem + e)), dest.with_suffix(e), None, timeout_s)
                break
            except Exception:  # best effort: read_dem names a missing label
                continue
    return dest


_default_cache_dir = cache_dir  # fetch()'s parameter shadows the function's name


def _retrieve(url: str, dest: Path, known: str | None, timeout_s: float) -> Path:
    """pooch.retrieve to a fresh name beside ``dest`` (pooch writes a temp file, hashes it and
    renames it when whole), then one rename onto ``dest``: an old copy stays until then."""
    import pooch

    new = dest.with_name(f".{dest.name}.new")
    new.unlink(missing_ok=True)
    if url.startswith("file:"):  # pooch has no file:// downloader
        def downloader(u: str, out: Any, _pooch: Any) -> None:
            with open(urllib.request.url2pathname(urllib.parse.urlparse(u).path), "rb") as src, open(out, "wb") as f:
                shutil.copyfileobj(src, f, length=1 << 20)
    else:
        downloader = pooch.HTTPDownloader(progressbar=False, timeout=timeout_s,
                                          headers={"User-Agent": "lunar-demo/0.1 (DEM fetch)"})
    log, level = pooch.get_logger(), pooch.get_logger().level
    log.setLevel("WARNING")  # pooch's "Downloading ..." lines would break the CLI's one-paragraph errors
    try:
        pooch.retrieve(url, known, fname=new.name, path=dest.parent, downloader=downloader, progressbar=False)
    finally:
        log.setLevel(level)
    chmod_like_open(new)
    os.replace(new, dest)
    return dest


def chmod_like_open(path: Path) -> None:
    """Give a temp file (mkstemp's 0600) the mode ``open()`` would have: 0666 less the umask."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)
