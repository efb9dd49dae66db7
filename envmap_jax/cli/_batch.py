"""``envmap-jax fit --batch DIR --out-dir OUT``: every photo of a folder, in one process.

One process pays JAX's import, the compilation of each solve shape and the solver set-up
once for the whole folder instead of once per photo. The batch is resumable (a photo whose
report exists is skipped: the report is written last, atomically, after the map), one bad
photo is reported and skipped without stopping the others, and a summary table closes it.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TextIO

from ..errors import EnvmapError, ImageWriteError
from ._common import UsageError

#: File endings taken as photos in a batch folder (case-insensitive).
PHOTO_SUFFIXES: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".exr", ".hdr")


@dataclass(frozen=True)
class BatchItem:
    """One photo of a batch and where its outputs go (``OUT/<stem>.exr``, ``OUT/<stem>.json``)."""

    photo: Path
    out: Path
    report: Path


@dataclass(frozen=True)
class BatchOutcome:
    """What became of one photo: ``done`` (fitted now), ``skipped`` (outputs already there:
    resumed) or ``failed`` (``message`` is the one-line reason)."""

    photo: str
    status: Literal["done", "skipped", "failed"]
    seconds: float
    message: str = ""


def plan_batch(folder: str | os.PathLike, out_dir: str | os.PathLike, suffix: str = ".exr") -> list[BatchItem]:
    """The photos of ``folder`` (sorted by name, non-recursive) and their outputs in
    ``out_dir``, checked before any work.

    Raises:
        UsageError: ``folder`` is not a folder or holds no photo; ``out_dir`` equals
            ``folder``; two photos share a stem (``a.jpg`` and ``a.png`` would both write
            ``a.exr``).
        ImageWriteError: ``out_dir`` cannot be created (its parent is missing) or is not
            writable.
    """
    src = Path(folder)
    if not src.is_dir():
        raise UsageError(f"--batch: {str(folder)!r} is not a folder")
    dst = Path(out_dir)
    if dst.exists() and dst.resolve() == src.resolve():
        raise UsageError("--out-dir must differ from the --batch folder (outputs would sit among the photos)")
    photos = sorted(p for p in src.iterdir() if p.is_file() and p.suffix.lower() in PHOTO_SUFFIXES)
    if not photos:
        raise UsageError(f"--batch: no photo in {str(folder)!r} (looked for {', '.join(PHOTO_SUFFIXES)})")
    stems: dict[str, Path] = {}
    for p in photos:
        if p.stem in stems:
            raise UsageError(f"--batch: {stems[p.stem].name} and {p.name} would write the same outputs ({p.stem}{suffix})")
        stems[p.stem] = p
    if dst.exists() and not dst.is_dir():
        raise ImageWriteError(f"--out-dir {str(out_dir)!r} exists and is not a folder")
    if not dst.exists() and not dst.resolve().parent.is_dir():
        raise ImageWriteError(f"cannot create --out-dir {str(out_dir)!r}: folder {str(dst.resolve().parent)!r} does not exist")
    probe = dst if dst.exists() else dst.resolve().parent
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ImageWriteError(f"cannot write into {str(probe)!r}: permission denied")
    return [BatchItem(p, dst / f"{p.stem}{suffix}", dst / f"{p.stem}.json") for p in photos]


def _eta(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600} h {s % 3600 // 60:02d} min" if s >= 3600 else (f"{s // 60} min {s % 60:02d} s" if s >= 60 else f"{s} s")


def run_batch(
    items: Sequence[BatchItem],
    fit_one: Callable[[BatchItem], str],
    stream: TextIO | None = None,
) -> list[BatchOutcome]:
    """Fit every item in turn, skipping finished ones and recording failures.

    Arguments:
        items: from :func:`plan_batch`.
        fit_one: fits one photo and writes its map and then its report (last); returns a
            short summary (e.g. ``"face 32"``). An :class:`~envmap_jax.errors.EnvmapError`,
            ``ValueError`` or ``OSError`` it raises marks that photo failed; anything else
            (a bug, ``KeyboardInterrupt``) stops the batch.
        stream: where the progress line goes (default stderr): ``[k/N] rate, time left``.

    Returns:
        One :class:`BatchOutcome` per item, in order.
    """
    stream = sys.stderr if stream is None else stream
    if items:
        items[0].out.parent.mkdir(exist_ok=True)
    outcomes: list[BatchOutcome] = []
    fitted_s = 0.0
    fitted = 0
    todo = sum(1 for it in items if not (it.report.exists() and it.out.exists()))
    for k, item in enumerate(items, 1):
        if item.report.exists() and item.out.exists():
            outcomes.append(BatchOutcome(item.photo.name, "skipped", 0.0, "outputs exist"))
            continue
        left = todo - fitted
        rate = f"{fitted_s / fitted:.1f} s/photo, {_eta(left * fitted_s / fitted)} left" if fitted else "first photo"
        print(f"[{k}/{len(items)}] {item.photo.name} ({rate})", file=stream, flush=True)
        t0 = time.perf_counter()
        try:
            msg = fit_one(item)
            status: Literal["done", "failed"] = "done"
        except (EnvmapError, ValueError, OSError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            status = "failed"
            print(f"  failed, skipped: {msg}", file=stream, flush=True)
        dt = time.perf_counter() - t0
        fitted += 1
        fitted_s += dt
        outcomes.append(BatchOutcome(item.photo.name, status, dt, msg))
    return outcomes


def summary_table(outcomes: Sequence[BatchOutcome]) -> str:
    """A plain-text table of the outcomes and a closing count line."""
    width = max([5] + [len(o.photo) for o in outcomes])
    rows = [f"{'photo':<{width}}  {'status':<7}  {'time s':>7}  note"]
    for o in outcomes:
        rows.append(f"{o.photo:<{width}}  {o.status:<7}  {o.seconds:7.1f}  {o.message}")
    n = {s: sum(o.status == s for o in outcomes) for s in ("done", "skipped", "failed")}
    rows.append(f"{n['done']} fitted, {n['skipped']} skipped (already done), {n['failed']} failed")
    return "\n".join(rows)
