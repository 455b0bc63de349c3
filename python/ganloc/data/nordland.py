"""Nordland loaders: per-season folders, Partitioned Nordland, Patch-NetVLAD lists, VPR-Bench.

Nordland's four recordings (spring, summer, fall, winter) are time-synchronised, so the
same frame number is the same place in every season; that is the ground truth of every
layout here. Each loader states its tolerance convention, and it appears in
``route.describe()`` / ``route.to_dict()`` and therefore in every report:

* :func:`load_nordland` — ``root/<season>/images-NNNNN.png`` (the 1 fps 64x32 grayscale
  distribution and the full-resolution one). Place id = frame number NNNNN; tolerance in
  frames of the 1 fps sequence (default 10, the common "+/-10 frames"; the project's sample
  keeps every 10th frame, so 10 = +/-1 sample).
* :func:`load_partitioned_nordland` — ``Dataset_images/{train|test}/{season}_images_{split}/
  sectionK/<idx>.png``; place id = idx; tolerance 2 (the official script).
* :func:`load_nordland_lists` — Patch-NetVLAD's index/query image lists; place id = list
  line; tolerance 7 lines (their ``posDistThr = 10`` on fake UTM ``[i, i]`` means
  ``sqrt(2)|di| <= 10``), or the positions of their ``nordland.npz`` when given.
* :func:`load_vprbench_nordland` — ``ref/`` + ``query/`` with the explicit ``*_gt.npy`` lists.

Near-black tunnel frames: pass ``dark_threshold`` (e.g. 5 on the 0-255 scale) to drop frames
whose mean gray level is below it in any season (:meth:`Route.filter_dark`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from ganloc._logging import logger
from ganloc.data._safe_npy import read_npy
from ganloc.data.base import Route
from ganloc.data.folder import list_images
from ganloc.data.images import PathLike, name_list, text_lines
from ganloc.exceptions import DatasetError, DatasetNotFoundError, GanlocValueError

__all__ = ["NORDLAND_SEASONS", "load_nordland", "load_nordland_lists",
           "load_partitioned_nordland", "load_vprbench_nordland"]

NORDLAND_SEASONS = ("spring", "summer", "fall", "winter")
_FRAME_RE = re.compile(r"(\d+)(?!.*\d)")


def _season_dir(root: Path, season: str, season_dirs: Mapping[str, PathLike] | None) -> Path:
    if season_dirs and season in season_dirs:
        d = Path(season_dirs[season])
        if not d.is_dir():
            raise DatasetNotFoundError(f"Nordland season folder not found: {d}")
        return d
    for cand in (root / season, root / f"{season}_images", root / f"nordland_{season}",
                 root / f"nordland_{season}_images", root / season / "images"):
        if cand.is_dir() and list_images(cand):
            return cand
    raise DatasetNotFoundError(f"Nordland season folder not found: {root / season} "
                               f"(also tried {season}_images, nordland_{season}[_images])")


def _frames(folder: Path) -> dict[int, Path]:
    out: dict[int, Path] = {}
    for p in list_images(folder):
        m = _FRAME_RE.search(p.stem)
        if m is None:
            raise DatasetError(f"cannot read a frame number from image name {p}")
        n = int(m.group(1))
        if n in out:
            raise DatasetError(f"two images with frame number {n} in {folder}: "
                               f"{out[n].name}, {p.name}")
        out[n] = p
    return out


def _roles(seasons: Sequence[str], database: str | None, query: str | None) -> dict[str, str]:
    db = database or seasons[0]
    q = query or (seasons[1] if len(seasons) > 1 else seasons[0])
    for name, v in (("database", db), ("query", q)):
        if v not in seasons:
            raise GanlocValueError(f"{name}: {v!r} is not one of the loaded seasons "
                                   f"{list(seasons)}")
    return {"database": db, "query": q}


def _check_seasons(seasons: Sequence[str]) -> list[str]:
    seasons = name_list(seasons, "seasons", "season")
    if len(set(seasons)) != len(seasons):
        raise GanlocValueError(f"seasons: duplicated names in {seasons}")
    return seasons


def load_nordland(
    root: PathLike,
    seasons: Sequence[str] = ("summer", "winter"),
    *,
    frames: Sequence[int] | None = None,
    tolerance: float = 10.0,
    dark_threshold: float | None = None,
    on_mismatch: str = "error",
    database: str | None = None,
    query: str | None = None,
    season_dirs: Mapping[str, PathLike] | None = None,
) -> Route:
    """Load per-season Nordland folders (``root/<season>/images-NNNNN.png``).

    Args:
        root: Folder holding one sub-folder per season (``summer``, ``winter``, ...; also
            ``<season>_images``), or pass ``season_dirs``.
        seasons: Seasons to load, in condition order.
        frames: Frame numbers to keep (default all common frames).
        tolerance: Ground-truth tolerance in frames of the 1 fps sequence.
        dark_threshold: Drop frames whose mean gray level (0-255) is below this in any season.
        on_mismatch: ``"error"`` (default) when seasons hold different frame numbers, or
            ``"intersect"`` to keep the common ones (the count dropped is logged).
        database: Season used as the database (default the first).
        query: Season used as the queries (default the second).
        season_dirs: Explicit season -> folder mapping.

    Returns:
        An aligned route; place id = frame number.

    Raises:
        DatasetNotFoundError: Missing season folder.
        DatasetError: Mismatched frame numbers (names the season and a missing frame), a
            requested frame that does not exist.
    """
    seasons = _check_seasons(seasons)
    if on_mismatch not in ("error", "intersect"):
        raise GanlocValueError(f"on_mismatch: expected 'error' or 'intersect', got {on_mismatch!r}")
    rootp = Path(root)
    if season_dirs is None and not rootp.is_dir():
        raise DatasetNotFoundError(f"Nordland root not found: {rootp}")
    per = {s: _frames(_season_dir(rootp, s, season_dirs)) for s in seasons}
    common = set(per[seasons[0]])
    for s in seasons[1:]:
        common &= set(per[s])
    for s in seasons:
        extra = sorted(set(per[s]) - common)
        if extra and on_mismatch == "error":
            other = next(o for o in seasons if extra[0] not in per[o])
            raise DatasetError(
                f"Nordland: season {s!r} has {len(extra)} frame(s) missing from {other!r}, "
                f"e.g. {per[s][extra[0]].name} (folder {per[s][extra[0]].parent}); pass "
                "on_mismatch='intersect' to keep the common frames")
        if extra:
            logger.info("Nordland: dropping %d frames of %s absent from other seasons",
                        len(extra), s)
    keep = sorted(common)
    if frames is not None:
        want = [int(f) for f in frames]
        missing = [f for f in want if f not in common]
        if missing:
            raise DatasetError(f"Nordland: requested frame(s) not present in every season: "
                               f"{missing[:5]}")
        keep = want
    if not keep:
        raise DatasetError(f"Nordland: no frames common to seasons {seasons} under {rootp}")
    route = Route(
        "nordland", {s: [per[s][f] for f in keep] for s in seasons},
        places={s: np.array(keep, dtype=np.int64) for s in seasons}, gt_mode="place",
        tolerance=tolerance, roles=_roles(seasons, database, query),
        meta={"source": str(rootp), "layout": "seasons", "tolerance_note":
              "place id = frame number of the 1 fps sequence"})
    if dark_threshold is not None:
        route = route.filter_dark(dark_threshold)
    return route


def _find_partitioned_root(root: Path) -> Path:
    for cand in (root, root / "Dataset_images"):
        if (cand / "test").is_dir() or (cand / "train").is_dir():
            return cand
    for sub in sorted(root.glob("*/Dataset_images")):
        return sub
    raise DatasetNotFoundError(f"Partitioned Nordland: no Dataset_images/{{train,test}} under "
                               f"{root}")


def load_partitioned_nordland(
    root: PathLike,
    seasons: Sequence[str] = ("summer", "winter"),
    *,
    split: str = "test",
    sections: Sequence[int] | None = None,
    tolerance: float = 2.0,
    dark_threshold: float | None = None,
    database: str | None = None,
    query: str | None = None,
) -> Route:
    """Load Partitioned Nordland (Olid, Facil, Civera 2018), full or low resolution.

    Layout: ``[root/][Partitioned_Nordland_Dataset[_lowres]/]Dataset_images/{split}/
    {season}_images_{split}/sectionK/<idx>.png``; ``idx`` is global and equal across seasons.

    Args:
        root: The dataset folder (or its parent, or ``Dataset_images`` itself).
        seasons: Seasons to load.
        split: ``"test"`` (3,450 per season, sections 1-3) or ``"train"``.
        sections: Section numbers to keep (default all).
        tolerance: Frames (the official test script counts ``|d idx| <= 2`` as correct).
        dark_threshold: Optional dark-frame filter (mean gray level 0-255).
        database: Database season (default the first).
        query: Query season (default the second).

    Returns:
        An aligned route; place id = ``idx``.
    """
    seasons = _check_seasons(seasons)
    if split not in ("train", "test"):
        raise GanlocValueError(f"split: expected 'train' or 'test', got {split!r}")
    rootp = Path(root)
    if not rootp.is_dir():
        raise DatasetNotFoundError(f"Partitioned Nordland root not found: {rootp}")
    base = _find_partitioned_root(rootp) / split
    per: dict[str, dict[int, Path]] = {}
    for s in seasons:
        d = base / f"{s}_images_{split}"
        if not d.is_dir():
            raise DatasetNotFoundError(f"Partitioned Nordland season folder not found: {d}")
        secs = sorted((p for p in d.iterdir() if p.is_dir() and p.name.startswith("section")),
                      key=lambda p: int(re.sub(r"\D", "", p.name) or 0))
        if sections is not None:
            want = {f"section{int(k)}" for k in sections}
            secs = [p for p in secs if p.name in want]
            if len(secs) != len(want):
                raise DatasetNotFoundError(f"Partitioned Nordland: sections {sorted(want)} not all "
                                           f"found in {d}")
        if not secs:
            raise DatasetError(f"Partitioned Nordland: no sectionK folders in {d}")
        frames: dict[int, Path] = {}
        for sec in secs:
            for n, p in _frames(sec).items():
                if n in frames:
                    raise DatasetError(f"Partitioned Nordland: index {n} appears twice "
                                       f"({frames[n]}, {p})")
                frames[n] = p
        per[s] = frames
    ref = set(per[seasons[0]])
    for s in seasons[1:]:
        if set(per[s]) != ref:
            diff = sorted(ref ^ set(per[s]))
            raise DatasetError(f"Partitioned Nordland: seasons {seasons[0]!r} and {s!r} hold "
                               f"different indices (e.g. {diff[:3]}) under {base}")
    keep = sorted(ref)
    route = Route("partitioned-nordland", {s: [per[s][i] for i in keep] for s in seasons},
                  places={s: np.array(keep, np.int64) for s in seasons}, gt_mode="place",
                  tolerance=tolerance, roles=_roles(seasons, database, query),
                  meta={"source": str(rootp), "layout": "partitioned", "split": split})
    if dark_threshold is not None:
        route = route.filter_dark(dark_threshold)
    return route


def _read_list(path: Path, root: Path) -> list[Path]:
    if not path.is_file():
        raise DatasetNotFoundError(f"image list not found: {path}")
    out = []
    for ln, name in text_lines(path):
        rel = name[2:] if name.startswith("./") else name
        p = root / rel
        if not p.is_file():
            raise DatasetNotFoundError(f"{path}, line {ln}: image not found: {p}")
        out.append(p)
    if not out:
        raise DatasetError(f"{path}: empty image list")
    return out


def load_nordland_lists(
    index_list: PathLike,
    query_list: PathLike,
    root: PathLike,
    *,
    gt_npz: PathLike | None = None,
    tolerance: float | None = None,
) -> Route:
    """Load Nordland through Patch-NetVLAD's image lists (``nordland_imageNames_*.txt``).

    Line i of the query list is the same place as line i of the index list. Without
    ``gt_npz`` the place id is the line number and the tolerance defaults to 7 lines
    (equivalent to Patch-NetVLAD's ``posDistThr = 10`` on their fake UTM ``[i, i]``). With
    ``gt_npz`` (their ``nordland.npz``: ``utmDb``, ``utmQ``, ``posDistThr``) ground truth is
    by those positions and that radius.

    Args:
        index_list: Database list (e.g. ``./nordland/summer/images-00202.png`` per line).
        query_list: Query list.
        root: Folder the list entries are relative to.
        gt_npz: Optional ground-truth ``.npz``.
        tolerance: Override of the default tolerance.

    Returns:
        A route with conditions named after the entries' season folders (``summer`` /
        ``winter``; ``database`` / ``query`` if that is ambiguous), roles set accordingly.
    """
    rootp = Path(root)
    db = _read_list(Path(index_list), rootp)
    q = _read_list(Path(query_list), rootp)
    db_name, q_name = db[0].parent.name, q[0].parent.name
    if db_name == q_name:
        db_name, q_name = "database", "query"
    if gt_npz is None:
        if len(db) != len(q):
            raise DatasetError(f"Patch-NetVLAD lists differ in length: {index_list} has "
                               f"{len(db)} lines, {query_list} has {len(q)}")
        return Route("nordland-patchnetvlad", {db_name: db, q_name: q},
                     gt_mode="place", tolerance=7.0 if tolerance is None else tolerance,
                     roles={"database": db_name, "query": q_name},
                     meta={"source": str(rootp), "layout": "patchnetvlad-lists",
                           "tolerance_note": "place id = list line; 7 lines = posDistThr 10 "
                                             "on utm [i, i]"})
    npz_path = Path(gt_npz)
    if not npz_path.is_file():
        raise DatasetNotFoundError(f"ground-truth file not found: {npz_path}")
    with np.load(npz_path, allow_pickle=False) as z:
        for key in ("utmDb", "utmQ"):
            if key not in z:
                raise DatasetError(f"{npz_path}: missing array {key!r}")
        u_db = np.asarray(z["utmDb"], np.float64)
        u_q = np.asarray(z["utmQ"], np.float64)
        thr = float(z["posDistThr"]) if "posDistThr" in z else 10.0
    if u_db.shape != (len(db), 2) or u_q.shape != (len(q), 2):
        raise DatasetError(f"{npz_path}: utmDb {u_db.shape} / utmQ {u_q.shape} do not match the "
                           f"lists ({len(db)}, {len(q)} images)")
    pos = {db_name: np.concatenate([u_db, np.zeros((len(db), 1))], 1),
           q_name: np.concatenate([u_q, np.zeros((len(q), 1))], 1)}
    return Route("nordland-patchnetvlad", {db_name: db, q_name: q}, positions=pos,
                 places=None, gt_mode="position", tolerance=thr if tolerance is None else tolerance,
                 roles={"database": db_name, "query": q_name},
                 meta={"source": str(rootp), "layout": "patchnetvlad-lists", "gt": str(npz_path)})


def _npy_names(path: Path) -> list[str]:
    arr = read_npy(path, "image-name file")  # VPR-Bench stores them as object arrays
    out = []
    for i, x in enumerate(arr.ravel()):
        if not isinstance(x, str):
            raise DatasetError(f"{path}, entry {i}: expected an image name, got "
                               f"{type(x).__name__}")
        out.append(x)
    return out


def load_vprbench_nordland(
    root: PathLike,
    *,
    gt: PathLike | None = None,
    db_images: PathLike | None = None,
    q_images: PathLike | None = None,
    ref_season: str = "winter",
    query_season: str = "summer",
) -> Route:
    """Load VPR-Bench-style Nordland: ``root/ref/*.jpg``, ``root/query/*.jpg`` and ``*_gt.npy``.

    The ground truth is explicit: entry k of ``Nordland_gt.npy`` lists the positive ref
    indices of query k (either as a list, or as ``[k, list]``). VPR-Bench stores it (and the
    image-name files) as NumPy object arrays, i.e. pickles; ganloc never unpickles them: the
    pickle is parsed opcode by opcode and only lists, tuples, numbers, strings and NumPy
    arrays are rebuilt, so a file naming any other callable (``os.system``, ...) is refused
    with a :class:`DatasetError` and nothing in it runs. A plain integer ``.npy`` (one row of
    indices per query) works as well.

    Args:
        root: Folder with ``ref/`` and ``query/`` (and optionally the .npy files).
        gt: Ground-truth file (default ``root/Nordland_gt.npy``, else the only ``*gt*.npy``
            in ``root``; several candidates are an error asking for ``gt``).
        db_images: Optional ``Nordland_dbImages.npy`` (names like ``ref/0000000.jpg``);
            default: the sorted files of ``ref/``.
        q_images: Optional ``Nordland_qImages.npy``; default the sorted files of ``query/``.
        ref_season: Condition label of ``ref/`` (not stored in the files; VPR-Bench-style
            evaluations use winter as the database).
        query_season: Condition label of ``query/``.

    Returns:
        A route with ``gt_mode="explicit"``.
    """
    rootp = Path(root)
    for sub in ("ref", "query"):
        if not (rootp / sub).is_dir():
            raise DatasetNotFoundError(f"VPR-Bench Nordland folder not found: {rootp / sub}")
    if ref_season == query_season:
        raise GanlocValueError("ref_season and query_season must differ")

    def names(npy: PathLike | None, default: str, sub: str) -> list[Path]:
        p = Path(npy) if npy is not None else rootp / default
        if p.is_file():
            out = [rootp / n for n in _npy_names(p)]
            for i, f in enumerate(out):
                if not f.is_file():
                    raise DatasetNotFoundError(f"{p}, entry {i}: image not found: {f}")
            return out
        if npy is not None:
            raise DatasetNotFoundError(f"image-name file not found: {p}")
        return list_images(rootp / sub)

    db = names(db_images, "Nordland_dbImages.npy", "ref")
    q = names(q_images, "Nordland_qImages.npy", "query")
    if gt is None:
        gt_path = rootp / "Nordland_gt.npy"
        if not gt_path.is_file():
            cands = sorted(c for c in rootp.glob("*gt*.npy") if c.is_file())
            if not cands:
                raise DatasetNotFoundError(f"VPR-Bench ground truth not found in {rootp} "
                                           "(Nordland_gt.npy)")
            if len(cands) > 1:
                raise DatasetError(f"VPR-Bench ground truth: several candidates in {rootp} "
                                   f"({', '.join(c.name for c in cands[:4])}); pass gt=")
            gt_path = cands[0]
    else:
        gt_path = Path(gt)
        if not gt_path.is_file():
            raise DatasetNotFoundError(f"ground-truth file not found: {gt_path}")
    raw = read_npy(gt_path, "ground truth")
    if raw.ndim == 0:
        raise DatasetError(f"{gt_path}: ground truth is a scalar, expected one entry per query")
    if len(raw) != len(q):
        raise DatasetError(f"{gt_path}: {len(raw)} ground-truth entries for {len(q)} queries")
    lists = []
    for k, entry in enumerate(raw):
        item = entry
        if (isinstance(item, (list, tuple, np.ndarray)) and len(item) == 2
                and np.ndim(item[0]) == 0 and np.ndim(item[1]) == 1):
            item = item[1]
        try:
            a = np.asarray(item).ravel()
        except (TypeError, ValueError, OverflowError):
            a = np.array([None])
        integral = a.dtype.kind in "iu" or a.size == 0 or (
            a.dtype.kind == "f" and bool(np.all(np.isfinite(a) & (a == np.round(a)))))
        if not integral:  # 1.5 or "3" would silently become another index
            raise DatasetError(f"{gt_path}, entry {k}: not a list of integer indices")
        if a.size and (a.min() < 0 or a.max() >= len(db)):
            raise DatasetError(f"{gt_path}, entry {k}: index outside [0, {len(db)})")
        lists.append(a.astype(np.int64))
    return Route("nordland-vprbench", {ref_season: db, query_season: q},
                 explicit_gt={(query_season, ref_season): lists}, gt_mode="explicit",
                 roles={"database": ref_season, "query": query_season},
                 meta={"source": str(rootp), "layout": "vprbench", "gt": str(gt_path),
                       "role_note": "season labels are not in the VPR-Bench files"})
