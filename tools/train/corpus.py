"""The real-photo corpus: free photographs from Debian's wallpaper packages and Python samples.

    python tools/train/corpus.py fetch     # download, unpack, verify against the manifest, cache
    python tools/train/corpus.py list      # what the manifest holds and what is cached here
    python tools/train/corpus.py scan      # maintainers: rebuild the candidate list (see below)

Why: the synthetic validation (data.py) is cut from three small sample photos, and training
from thirteen; a model chosen there did not show how it matches real pairs (issue 16). Debian
ships several hundred wallpaper files, many of them real photographs at 4–5 K under free
licences; ``apt-get download`` + ``dpkg-deb -x`` needs no installation and no network but
Debian's archive, so any Debian machine (root for ``apt-get update``) rebuilds the same
corpus.

The committed manifest ``tools/train/corpus/manifest.tsv`` names every photo by package,
package version, path inside the package and sha256; ``fetch`` verifies each file against it
and says which ones are missing when a package version has changed. Photos are never
committed: they live in the cache directory (``$AUTOSCALER_CORPUS``, default
``~/.cache/autoscaler-corpus``), together with copies downscaled once to a long side of
``CACHE_LONG_SIDE`` px (PNG), so training does not decode 5 K JPEGs.

A path ``FILE.edj#edje/images/N`` is a JPEG stored inside an Enlightenment Edje file (an
Eet archive); ``_edj_members`` reads those without EFL.

Which files are photographs, and which copies of one photo (sizes, crops) are the same, was
judged by eye on contact sheets (``scan --sheet-dir DIR``) helped by a perceptual hash; the decisions
are in ``tools/train/corpus/curation.tsv`` and the result in the manifest.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import io
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

HERE = Path(__file__).resolve().parent
MANIFEST = HERE / "corpus" / "manifest.tsv"
CURATION = HERE / "corpus" / "curation.tsv"
CACHE_LONG_SIDE = 1600
MANIFEST_FIELDS = ("name", "package", "version", "path", "sha256", "width", "height", "licence", "split")

# Where each Debian package keeps its pictures (globs relative to the unpacked package root).
# Only these are scanned; everything else in the packages is icons, screenshots or docs.
DEB_SOURCES: Dict[str, Tuple[str, ...]] = {
    "plasma-workspace-wallpapers": ("usr/share/wallpapers/*/contents/images*/*",),
    "mate-backgrounds": ("usr/share/backgrounds/mate/*/*",),
    "gnome-backgrounds": ("usr/share/backgrounds/gnome/*",),
    "ukui-wallpapers": ("usr/share/backgrounds/*",),
    "lomiri-wallpapers": ("usr/share/backgrounds/*",),
    "lomiri-wallpapers-16.04": ("usr/share/backgrounds/*",),
    "lomiri-wallpapers-20.04": ("usr/share/backgrounds/*",),
    "desktop-base": ("usr/share/desktop-base/*/wallpaper/contents/images/*", "usr/share/desktop-base/*/*/*",
                     "usr/share/plymouth/themes/*/*"),
    "lxqt-themes": ("usr/share/lxqt/wallpapers/*",),
    "enlightenment-data": ("usr/share/enlightenment/data/backgrounds/*.edj",),
    "palapeli-data": ("usr/share/palapeli/collection/*",),
    "xfdesktop4-data": ("usr/share/backgrounds/xfce/*",),
    "sway-backgrounds": ("usr/share/backgrounds/sway/*",),
    "digikam-data": ("usr/share/digikam/about/images/*",),
    "kstars-data": ("usr/share/kstars/kstarslite/qml/images/splash_bg*",),
}
# Python packages whose sample photos count too: (distribution, import name, globs).
PY_SOURCES: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    "scikit-image": ("skimage", ("skimage/data/*",)),
    "scikit-learn": ("sklearn", ("sklearn/datasets/images/*",)),
}
IMAGE_EXT = (".jpg", ".jpeg", ".png", ".webp")


def cache_dir() -> Path:
    """``$AUTOSCALER_CORPUS`` or ``~/.cache/autoscaler-corpus`` (outside the repository)."""
    return Path(os.environ.get("AUTOSCALER_CORPUS", Path.home() / ".cache" / "autoscaler-corpus"))


# ---------------------------------------------------------------------------------------------
# The manifest


@dataclasses.dataclass(frozen=True)
class CorpusPhoto:
    """One manifest row: a photograph at ``path`` inside ``package`` ``version``."""

    name: str
    package: str
    version: str
    path: str
    sha256: str
    width: int
    height: int
    licence: str
    split: str

    @property
    def megapixels(self) -> float:
        return self.width * self.height / 1e6

    @property
    def is_python(self) -> bool:
        return self.package in PY_SOURCES


def read_manifest(path: Path = MANIFEST) -> List[CorpusPhoto]:
    """Rows of a manifest: tab-separated, no quoting, ``#`` lines are comments."""
    rows: List[CorpusPhoto] = []
    header: Optional[List[str]] = None
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.startswith("#") or not line.strip():
                continue
            cells = line.rstrip("\n").split("\t")
            if header is None:
                header = cells
                continue
            r = dict(zip(header, cells))
            rows.append(CorpusPhoto(**{**r, "width": int(r["width"]), "height": int(r["height"])}))
    return rows


def write_manifest(photos: Sequence[CorpusPhoto], path: Path = MANIFEST, header: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        for line in header.splitlines():
            f.write(f"# {line}\n")
        f.write("\t".join(MANIFEST_FIELDS) + "\n")
        for p in photos:
            cells = [str(getattr(p, k)) for k in MANIFEST_FIELDS]
            assert not any("\t" in c or "\n" in c for c in cells), cells
            f.write("\t".join(cells) + "\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Debian packages


def _deb_root(package: str, version: str) -> Path:
    return cache_dir() / "pkgs" / f"{package}_{version.replace(':', '%3a')}"


def _run(cmd: List[str], cwd: Optional[Path] = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)


def candidate_version(package: str) -> Optional[str]:
    out = _run(["apt-cache", "policy", package]).stdout
    for line in out.splitlines():
        if line.strip().startswith("Candidate:"):
            v = line.split(":", 1)[1].strip()
            return None if v == "(none)" else v
    return None


class _AptUpdate:
    """Runs ``apt-get update`` at most once per process, and only when a download needs it."""

    done = False

    @classmethod
    def once(cls) -> None:
        if not cls.done:
            cls.done = True
            print("apt-get update ...", flush=True)
            r = _run(["apt-get", "update"])
            if r.returncode != 0:
                print(f"  apt-get update failed ({r.returncode}): {r.stderr.strip()[-400:]}", file=sys.stderr)


def fetch_deb(package: str, version: Optional[str]) -> Tuple[Optional[Path], Optional[str]]:
    """Download and unpack ``package`` (exactly ``version`` when given) into the cache.

    Returns (unpacked root, version unpacked); the version differs from the one asked for when
    Debian no longer serves it (then the caller reports which manifest files changed)."""
    if version and (_deb_root(package, version) / ".unpacked").exists():
        return _deb_root(package, version), version
    debs = cache_dir() / "debs"
    debs.mkdir(parents=True, exist_ok=True)
    os.chmod(debs, 0o777)  # apt-get download drops root for the _apt user where it can
    got = None
    if version and list(debs.glob(f"{package}_{version.replace(':', '%3a')}_*.deb")):
        got = version  # downloaded before (apt-get verified it then)
    # The exact version first; after one `apt-get update`, the exact version again, then
    # whatever Debian serves now (the caller reports which files changed).
    tries: List[List[Optional[str]]] = [] if got else [[version], [version, None]] if version else [[None], [None]]
    for attempt, wants in enumerate(tries):
        if attempt:
            _AptUpdate.once()
        for want in wants:
            r = _run(["apt-get", "download", f"{package}={want}" if want else package], cwd=debs)
            if r.returncode == 0:
                got = want or candidate_version(package)
                break
        if got:
            break
    if not got:
        print(f"  {package}: apt-get download failed", file=sys.stderr)
        return None, None
    deb = next(iter(sorted(debs.glob(f"{package}_{got.replace(':', '%3a')}_*.deb"))), None)
    if deb is None:
        print(f"  {package}: downloaded {got} but no .deb found in {debs}", file=sys.stderr)
        return None, None
    root = _deb_root(package, got)
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    r = _run(["dpkg-deb", "-x", str(deb), str(root)])
    if r.returncode != 0:
        print(f"  {package}: dpkg-deb -x failed: {r.stderr.strip()}", file=sys.stderr)
        return None, None
    (root / ".unpacked").write_text(got + "\n")
    return root, got


def python_root(package: str) -> Tuple[Optional[Path], Optional[str]]:
    """Site-packages directory and version of an installed Python distribution."""
    from importlib import metadata

    try:
        version = metadata.version(package)
    except metadata.PackageNotFoundError:
        return None, None
    mod = __import__(PY_SOURCES[package][0])
    return Path(mod.__file__).resolve().parent.parent, version


# ---------------------------------------------------------------------------------------------
# Files and members


def _edj_members(path: Path) -> Iterator[Tuple[str, bytes]]:
    """The JPEG entries of an Eet archive (Edje ``.edj``): (entry name, bytes).

    Eet 2 layout (EFL eet_lib.c): big-endian magic 0x1ee70f42, entry count, dictionary count,
    then per entry (offset, size, data size, name offset, name size, flags). Edje stores
    lossy images as plain JPEG streams, uncompressed at the Eet level (flags 0)."""
    data = path.read_bytes()
    magic, n, _ = struct.unpack(">III", data[:12])
    if magic != 0x1EE70F42:
        return
    for i in range(n):
        pos, size, dsize, noff, nsize, flags = struct.unpack(">6I", data[12 + 24 * i : 36 + 24 * i])
        name = data[noff : noff + nsize].rstrip(b"\0").decode()
        blob = data[pos : pos + size]
        if flags == 0 and size == dsize and blob[:3] == b"\xff\xd8\xff":
            yield name, blob


def read_bytes(root: Path, path: str) -> Optional[bytes]:
    """The bytes of ``path`` (``FILE`` or ``FILE#member``) under ``root``; None if absent."""
    file, _, member = path.partition("#")
    f = root / file
    if not f.is_file():
        return None
    if not member:
        return f.read_bytes()
    for name, blob in _edj_members(f):
        if name == member:
            return blob
    return None


def decode_rgb(blob: bytes) -> np.ndarray:
    """u8 RGB ``[H, W, 3]``; transparent pixels are composited on mid-grey (photos have none)."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = None
    im = Image.open(io.BytesIO(blob))
    im.load()
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")
        bg = Image.new("RGBA", im.size, (128, 128, 128, 255))
        im = Image.alpha_composite(bg, im)
    return np.asarray(im.convert("RGB"))


def image_size(blob: bytes) -> Tuple[int, int]:
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = None
    return Image.open(io.BytesIO(blob)).size


def sha256(blob: bytes) -> str:
    return hashlib.sha256(blob).hexdigest()


# ---------------------------------------------------------------------------------------------
# Cache of downscaled copies


def cached_path(photo: CorpusPhoto, long_side: int = CACHE_LONG_SIDE) -> Path:
    return cache_dir() / f"photos-{long_side}" / f"{photo.sha256[:20]}.png"


def downscale(rgb: np.ndarray, long_side: int) -> np.ndarray:
    """Antialiased (Lanczos) downscale so the long side is at most ``long_side``."""
    from PIL import Image

    h, w = rgb.shape[:2]
    if max(h, w) <= long_side:
        return rgb
    z = long_side / max(h, w)
    im = Image.fromarray(rgb).resize((max(1, round(w * z)), max(1, round(h * z))), Image.LANCZOS)
    return np.asarray(im)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    Image.fromarray(rgb).save(tmp, format="PNG", compress_level=3)
    os.replace(tmp, path)


def source_root(photo: CorpusPhoto) -> Optional[Path]:
    if photo.is_python:
        root, _ = python_root(photo.package)
        return root
    return _deb_root(photo.package, photo.version)


def load_u8(photo: CorpusPhoto, long_side: int = CACHE_LONG_SIDE) -> np.ndarray:
    """u8 RGB of a manifest photo, downscaled to ``long_side`` (cached as PNG on first use).

    Raises FileNotFoundError with the command to run when the corpus is not fetched."""
    c = cached_path(photo, long_side)
    if c.exists():
        from PIL import Image

        return np.asarray(Image.open(c).convert("RGB"))
    root = source_root(photo)
    blob = read_bytes(root, photo.path) if root else None
    if blob is None or sha256(blob) != photo.sha256:
        raise FileNotFoundError(
            f"corpus photo {photo.name} ({photo.package} {photo.version}: {photo.path}) is not in "
            f"{cache_dir()}: run `python tools/train/corpus.py fetch`"
        )
    rgb = downscale(decode_rgb(blob), long_side)
    _write_png(c, rgb)
    return rgb


@functools.lru_cache(maxsize=None)
def photos(split: Optional[str] = None) -> Tuple[CorpusPhoto, ...]:
    """The manifest's photos, all or of one split (``"train"`` or ``"val"``), in manifest order."""
    if split not in (None, "train", "val"):
        raise ValueError(f"unknown split {split!r}")
    return tuple(p for p in read_manifest() if split is None or p.split == split)


def available(split: Optional[str] = None, long_side: int = CACHE_LONG_SIDE) -> List[CorpusPhoto]:
    """Photos whose downscaled copy is cached here (fetch has run): no decoding, no errors."""
    return [p for p in photos(split) if cached_path(p, long_side).exists()]


def load_float(photo: CorpusPhoto, long_side: int = CACHE_LONG_SIDE) -> np.ndarray:
    """Float32 RGB ``[H, W, 3]`` in [0, 1] (``load_u8`` / 255)."""
    return load_u8(photo, long_side).astype(np.float32) / np.float32(255.0)


# ---------------------------------------------------------------------------------------------
# fetch / list


def fetch(long_side: int = CACHE_LONG_SIDE) -> int:
    """Download, unpack, verify and cache every manifest photo. Returns the number missing."""
    rows = read_manifest()
    by_pkg: Dict[Tuple[str, str], List[CorpusPhoto]] = {}
    for p in rows:
        by_pkg.setdefault((p.package, p.version), []).append(p)
    missing: List[Tuple[CorpusPhoto, str]] = []
    for (pkg, version), group in sorted(by_pkg.items()):
        if pkg in PY_SOURCES:
            root, got = python_root(pkg)
            if root is None:
                why = f"Python package {pkg} is not installed (pip install {pkg}=={version})"
                missing += [(p, why) for p in group]
                continue
        else:
            root, got = fetch_deb(pkg, version)
            if root is None:
                missing += [(p, f"could not download {pkg}") for p in group]
                continue
        note = "" if got == version else f" (manifest has {version}, got {got})"
        ok = 0
        for p in group:
            blob = read_bytes(root, p.path)
            if blob is None:
                missing.append((p, f"not in {pkg} {got}{note}"))
                continue
            if sha256(blob) != p.sha256:
                missing.append((p, f"sha256 differs in {pkg} {got}{note}"))
                continue
            c = cached_path(p, long_side)
            if not c.exists():
                _write_png(c, downscale(decode_rgb(blob), long_side))
            ok += 1
        print(f"{pkg} {got}: {ok}/{len(group)} photos verified{note}", flush=True)
    n_ok = len(rows) - len(missing)
    print(f"corpus: {n_ok}/{len(rows)} photos verified and cached in {cache_dir()}")
    if missing:
        print(f"MISSING {len(missing)}:", file=sys.stderr)
        for p, why in missing:
            print(f"  {p.split:5s} {p.name}: {p.path} — {why}", file=sys.stderr)
    return len(missing)


def list_corpus() -> None:
    rows = read_manifest()
    print(f"{'split':5s} {'cached':6s} {'MP':>5s}  {'name':40s} {'package':28s} licence")
    for p in rows:
        c = "yes" if cached_path(p).exists() else "no"
        print(f"{p.split:5s} {c:6s} {p.megapixels:5.1f}  {p.name:40s} {p.package:28s} {p.licence}")
    print()
    pkgs = sorted({p.package for p in rows})
    print(f"{'package':28s} {'train':>5s} {'val':>5s} {'>=2MP':>6s}")
    for k in pkgs:
        g = [p for p in rows if p.package == k]
        print(f"{k:28s} {sum(p.split == 'train' for p in g):5d} {sum(p.split == 'val' for p in g):5d} "
              f"{sum(p.megapixels >= 2 for p in g):6d}")
    print(f"{'total':28s} {sum(p.split == 'train' for p in rows):5d} {sum(p.split == 'val' for p in rows):5d} "
          f"{sum(p.megapixels >= 2 for p in rows):6d}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fetch", help="download, unpack, verify and cache the manifest's photos")
    f.add_argument("--long-side", type=int, default=CACHE_LONG_SIDE)
    sub.add_parser("list", help="the manifest and what is cached")
    s = sub.add_parser("scan", help="maintainers: candidates, duplicates and contact sheets")
    s.add_argument("--sheet-dir", help="write contact sheets here")
    s.add_argument("--write-manifest", action="store_true", help="rewrite corpus/manifest.tsv")
    args = ap.parse_args(argv)
    if args.cmd == "fetch":
        return 1 if fetch(args.long_side) else 0
    if args.cmd == "list":
        list_corpus()
        return 0
    import corpus_scan

    return corpus_scan.main(args)


if __name__ == "__main__":
    sys.exit(main())
