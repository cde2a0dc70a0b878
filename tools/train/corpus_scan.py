"""Maintainers' half of corpus.py: find candidate pictures, group copies of one photo, draw
contact sheets, and rebuild ``corpus/manifest.tsv`` from ``corpus/curation.tsv``.

    python tools/train/corpus.py scan --sheet-dir /tmp/sheets     # look at every candidate
    python tools/train/corpus.py scan --write-manifest            # after editing curation.tsv

Why by eye: whether a wallpaper is a photograph or a render is a judgement of content that no
cheap statistic makes reliably (a smooth render and a defocused photo look alike to one). The
perceptual hash only finds copies of one picture: a 32×32 grey thumbnail's DCT, 8×8 low
frequencies against their median (64 bits); two files are one photo when ≤ 10 bits differ, or
when one is a crop of the other (the narrower one, resized to the same height, matches a window
of the wider: NCC of the gradients ≥ 0.8 on 48 px high thumbnails). The largest copy is kept.

Split: ``VAL_PHOTOS`` photos are held out for validation, chosen deterministically and spread
over the packages: each package gets a share of them in proportion to its photos of at least
``VAL_MIN_PIXELS`` (largest remainder), and gives its first ones in sha256 order. The Python sample photos keep data.py's existing split (coffee, china and clock are
validation).
"""

from __future__ import annotations

import csv
import fnmatch
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

import corpus  # noqa: E402
from corpus import CorpusPhoto

MIN_PIXELS = 250_000  # smaller files are icons, previews and screenshots
VAL_MIN_PIXELS = 1_500_000  # validation views need room for ×3 zoom at 320×240
VAL_PHOTOS = 40  # Debian photos held out (issue 16: at least 40); the rest train
PY_VAL = {"coffee.png", "china.jpg", "clock_motion.png"}  # data.VALIDATION_PHOTOS


@dataclass
class Candidate:
    package: str
    version: str
    path: str
    sha256: str
    width: int
    height: int
    thumb: np.ndarray  # grey, 48 px high, float
    small: np.ndarray  # RGB thumbnail for sheets
    phash: int

    @property
    def pixels(self) -> int:
        return self.width * self.height


def _phash(gray: np.ndarray) -> int:
    from PIL import Image
    from scipy.fft import dctn

    g = np.asarray(Image.fromarray(gray).resize((32, 32), Image.BOX), np.float64)
    d = dctn(g, norm="ortho")[:8, :8].ravel()
    bits = d > np.median(d[1:])
    return int("".join("1" if b else "0" for b in bits), 2)


def _candidate(package: str, version: str, path: str, blob: bytes) -> Optional[Candidate]:
    from PIL import Image

    try:
        w, h = corpus.image_size(blob)
    except Exception:
        return None
    if w * h < MIN_PIXELS and package not in corpus.PY_SOURCES:
        return None
    rgb = corpus.decode_rgb(blob)
    im = Image.fromarray(rgb)
    gray = np.asarray(im.convert("L"))
    th = np.asarray(im.convert("L").resize((max(4, round(48 * w / h)), 48), Image.BOX), np.float64)
    small = np.asarray(im.resize((max(1, round(200 * w / max(w, h))), max(1, round(200 * h / max(w, h)))), Image.BOX))
    return Candidate(package, version, path, corpus.sha256(blob), w, h, th, small, _phash(gray))


def _files(root: Path, globs) -> List[str]:
    out = set()
    for g in globs:
        for f in root.glob(g):
            if f.is_file() and not f.is_symlink():
                out.add(str(f.relative_to(root)))
    return sorted(out)


def candidates() -> List[Candidate]:
    out: List[Candidate] = []
    sources: List[Tuple[str, Optional[Path], Optional[str], Tuple[str, ...]]] = []
    for pkg, globs in corpus.DEB_SOURCES.items():
        root, version = corpus.fetch_deb(pkg, corpus.candidate_version(pkg))
        sources.append((pkg, root, version, globs))
    for pkg, (_, globs) in corpus.PY_SOURCES.items():
        root, version = corpus.python_root(pkg)
        sources.append((pkg, root, version, globs))
    for pkg, root, version, globs in sources:
        if root is None:
            print(f"skip {pkg}: not available")
            continue
        n0 = len(out)
        for rel in _files(root, globs):
            if rel.endswith(".edj"):
                for member, blob in corpus._edj_members(root / rel):
                    c = _candidate(pkg, version, f"{rel}#{member}", blob)
                    if c:
                        out.append(c)
            elif rel.lower().endswith(corpus.IMAGE_EXT):
                c = _candidate(pkg, version, rel, (root / rel).read_bytes())
                if c:
                    out.append(c)
        print(f"{pkg} {version}: {len(out) - n0} candidate files", flush=True)
    return out


def _grads(t: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    return np.diff(t, axis=1)[:-1], np.diff(t, axis=0)[:, :-1]


def _crop_match(a: Candidate, b: Candidate) -> bool:
    """True when the narrower thumbnail matches a window of the wider one (same height), by
    NCC of gradients, not intensities: two smooth dark pictures correlate in intensity anyway."""
    from numpy.lib.stride_tricks import sliding_window_view

    ta, tb = a.thumb, b.thumb
    if ta.shape[1] < tb.shape[1]:
        ta, tb = tb, ta
    wa, wb = ta.shape[1], tb.shape[1]
    if wb == wa or wb < 8:
        return False
    bx, by = _grads(tb)
    x = np.concatenate([bx.ravel(), by.ravel()])
    x /= max(np.linalg.norm(x), 1e-9)
    ax, ay = _grads(ta)
    wx = sliding_window_view(ax, bx.shape)[0]  # [offsets, 47, wb-1]
    wy = sliding_window_view(ay, by.shape)[0]
    n = min(len(wx), len(wy))
    wins = np.concatenate([wx[:n].reshape(n, -1), wy[:n].reshape(n, -1)], axis=1)
    ncc = wins @ x / np.maximum(np.linalg.norm(wins, axis=1), 1e-9)
    return bool(ncc.max() >= 0.8)


def group_copies(cands: List[Candidate]) -> List[List[Candidate]]:
    """Union-find over 'same photo' pairs; each group sorted largest first."""
    parent = list(range(len(cands)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(cands)):
        for j in range(i + 1, len(cands)):
            a, b = cands[i], cands[j]
            same = bin(a.phash ^ b.phash).count("1") <= 10
            if not same and abs(a.width / a.height - b.width / b.height) > 0.05:
                same = _crop_match(a, b)
            if same:
                parent[find(i)] = find(j)
    groups: Dict[int, List[Candidate]] = {}
    for i, c in enumerate(cands):
        groups.setdefault(find(i), []).append(c)
    out = [sorted(g, key=lambda c: (-c.pixels, c.package, c.path)) for g in groups.values()]
    return sorted(out, key=lambda g: (g[0].package, g[0].path))


@dataclass
class Rule:
    package: str
    glob: str
    verdict: str  # photo | reject
    licence: str
    note: str


def read_curation(path: Path = corpus.CURATION) -> List[Rule]:
    rules = []
    if not path.exists():
        return rules
    with open(path, newline="") as f:
        for row in csv.reader((line for line in f if line.strip() and not line.startswith("#")), delimiter="\t", quoting=csv.QUOTE_NONE):
            row = row + [""] * (5 - len(row))
            rules.append(Rule(*[c.strip() for c in row[:5]]))
    return rules


def judge(c: Candidate, rules: List[Rule]) -> Optional[Rule]:
    for r in rules:
        if fnmatch.fnmatch(c.package, r.package) and fnmatch.fnmatch(c.path, r.glob):
            return r
    return None


def _name(c: Candidate) -> str:
    base = c.path
    if "#" in base:
        f, m = base.split("#")
        base = os.path.basename(f).rsplit(".", 1)[0]  # one member per photo is kept
    elif c.package == "plasma-workspace-wallpapers":
        base = base.split("/")[3]
    else:
        base = os.path.basename(base).rsplit(".", 1)[0]
    return f"{c.package}:{base}"


def contact_sheets(groups: List[List[Candidate]], out_dir: Path, rules: List[Rule], per_sheet: int = 24) -> None:
    from PIL import Image, ImageDraw

    out_dir.mkdir(parents=True, exist_ok=True)
    cols, cell_w, cell_h = 6, 210, 230
    for s in range(0, len(groups), per_sheet):
        chunk = groups[s : s + per_sheet]
        rows = (len(chunk) + cols - 1) // cols
        sheet = Image.new("RGB", (cols * cell_w, rows * cell_h), (255, 255, 255))
        draw = ImageDraw.Draw(sheet)
        for k, g in enumerate(chunk):
            c = g[0]
            x, y = (k % cols) * cell_w, (k // cols) * cell_h
            sheet.paste(Image.fromarray(c.small), (x + 5, y + 5))
            r = judge(c, rules)
            tag = r.verdict if r else "?"
            draw.text((x + 5, y + 205), f"{s + k} {tag} x{len(g)} {c.width}x{c.height}", fill=(0, 0, 0))
            draw.text((x + 5, y + 216), _name(c)[-34:], fill=(0, 0, 160))
        sheet.save(out_dir / f"sheet-{s // per_sheet:02d}.png")


def choose_split(photos: List[Tuple[Candidate, Rule]], n_val: int = VAL_PHOTOS) -> Dict[str, str]:
    """``n_val`` Debian photos of at least VAL_MIN_PIXELS for validation, in proportion to each
    package's count (largest remainder, ties by package name), the first ones by sha256."""
    split: Dict[str, str] = {}
    by_pkg: Dict[str, List[Candidate]] = {}
    for c, _ in photos:
        if c.package in corpus.PY_SOURCES:
            split[c.sha256] = "val" if os.path.basename(c.path) in PY_VAL else "train"
        elif c.pixels >= VAL_MIN_PIXELS:
            by_pkg.setdefault(c.package, []).append(c)
        else:
            split[c.sha256] = "train"
    total = sum(len(v) for v in by_pkg.values())
    exact = {k: n_val * len(v) / total for k, v in by_pkg.items()}
    quota = {k: int(e) for k, e in exact.items()}
    for k in sorted(exact, key=lambda k: (-(exact[k] - quota[k]), k))[: n_val - sum(quota.values())]:
        quota[k] += 1
    for pkg, cs in by_pkg.items():
        for i, c in enumerate(sorted(cs, key=lambda c: c.sha256)):
            split[c.sha256] = "val" if i < quota[pkg] else "train"
    return split


def main(args) -> int:
    rules = read_curation()
    cands = candidates()
    groups = group_copies(cands)
    print(f"{len(cands)} candidate files in {len(groups)} groups")
    if args.sheet_dir:
        contact_sheets(groups, Path(args.sheet_dir), rules)
        with open(Path(args.sheet_dir) / "groups.txt", "w") as f:
            for i, g in enumerate(groups):
                for c in g:
                    f.write(f"{i}\t{c.package}\t{c.path}\t{c.width}x{c.height}\n")
        print(f"contact sheets in {args.sheet_dir}")
    keep: List[Tuple[Candidate, Rule]] = []
    unjudged = []
    for g in groups:
        verdicts = [(c, judge(c, rules)) for c in g]
        photo = [(c, r) for c, r in verdicts if r and r.verdict == "photo"]
        if photo:
            keep.append(photo[0])  # the largest copy judged a photo
        elif any(r is None for _, r in verdicts):
            unjudged.append(g[0])
    for c in unjudged:
        print(f"unjudged: {c.package} {c.path}")
    print(f"{len(keep)} photos, {sum(c.pixels >= 2e6 for c, _ in keep)} of >= 2 MP; {len(unjudged)} groups unjudged")
    if args.write_manifest:
        split = choose_split(keep)
        rows = [
            CorpusPhoto(_name(c), c.package, c.version, c.path, c.sha256, c.width, c.height, r.licence, split[c.sha256])
            for c, r in sorted(keep, key=lambda cr: (cr[0].package, cr[0].path))
        ]
        names = [r.name for r in rows]
        assert len(set(names)) == len(names), "duplicate photo names"
        corpus.write_manifest(
            rows,
            header=(
                "Real-photo corpus (tools/train/corpus.py). Written by `corpus.py scan --write-manifest`\n"
                "from tools/train/corpus/curation.tsv; licences from each package's\n"
                "/usr/share/doc/PKG/copyright (tools/train/DATA.md). Photos are not committed."
            ),
        )
        print(f"wrote {corpus.MANIFEST}: {sum(r.split == 'train' for r in rows)} train, {sum(r.split == 'val' for r in rows)} val")
    return 0
