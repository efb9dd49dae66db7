"""Small helpers shared by the research notebooks (display and timing only, no science).

Imported from the notebooks folder (the notebooks run with it as the working directory).
Nothing here writes files: outputs that a notebook wants to keep go to ``scratch_dir()``,
a temporary folder outside the repository.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

# ../shared/data beside the repository (docs/conventions.md): notebooks fall back to built-in
# procedural data when it is absent, and say so.
# ENVMAP_NB_DATA overrides it (e.g. a missing folder, to exercise the fallbacks).
DATA = Path(os.environ.get("ENVMAP_NB_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
RESULTS = Path(__file__).resolve().parent / "results"

_LUM = np.array([0.2126, 0.7152, 0.0722])


def data_file(*parts: str) -> Path | None:
    """Path into ../shared/data, or None when it is not there."""
    p = DATA.joinpath(*parts)
    return p if p.exists() else None


def scratch_dir() -> Path:
    """A fresh temporary folder (outside the repo) for files a notebook writes."""
    return Path(tempfile.mkdtemp(prefix="envmap_nb_"))


def luminance(img) -> np.ndarray:
    img = np.asarray(img, np.float64)
    return img @ _LUM if img.shape[-1] == 3 else img.mean(axis=-1)


def auto_exposure(img, key: float = 0.18, mask=None) -> float:
    """Multiplier taking the log-average luminance to ``key`` (Reinhard et al. 2002)."""
    lum = luminance(img)
    if mask is not None:
        lum = lum[np.asarray(mask, bool)]
    lum = lum[np.isfinite(lum)]
    return float(key / np.exp(np.mean(np.log(np.maximum(lum, 1e-6)))))


def srgb_encode(x) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


def tonemap(img, exposure: float | None = None, method: str = "reinhard") -> np.ndarray:
    """Display image in [0, 1]: ``exposure * img`` (auto if None), then Reinhard ``x / (1 + x)``
    on luminance (hue kept) or a plain clip (``method="clip"``), then the sRGB encoding."""
    img = np.asarray(img, np.float64)
    k = auto_exposure(img) if exposure is None else exposure  # (ignores NaN, e.g. empty cross blocks)
    img = np.nan_to_num(img, nan=0.0)
    x = np.maximum(img * k, 0.0)
    if method == "reinhard":
        lum = luminance(x)[..., None]
        x = x / (1.0 + lum)
    elif method != "clip":
        raise ValueError(method)
    return srgb_encode(x)


def cube_cross(faces, fill=np.nan) -> np.ndarray:
    """The six faces as one horizontal-cross image (io's ``cross-h`` layout: -X +Z +X -Z in
    the middle row, +Y above and -Y below +Z); empty blocks are ``fill``."""
    from envmap_jax.io import pack_cube

    f = np.asarray(faces, np.float64)
    if f.ndim == 3:
        f = f[..., None]
    img = pack_cube(f, "cross-h")
    s = f.shape[1]
    mask = pack_cube(np.ones(f.shape[:3] + (1,)), "cross-h")[..., 0] > 0
    img[~mask] = fill
    assert img.shape[:2] == (3 * s, 4 * s)
    return img


def show(images, titles=None, ncols=None, size=3.0, cmap=None, suptitle=None, colorbar=False, **imshow_kw):
    """Show display-ready images (or scalar maps with ``cmap``) side by side."""
    import matplotlib.pyplot as plt

    images = list(images)
    n = len(images)
    ncols = ncols or n
    nrows = (n + ncols - 1) // ncols
    aspect = [np.asarray(im).shape[1] / np.asarray(im).shape[0] for im in images]
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols * max(aspect), size * nrows + 0.4), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if k >= n:
            continue
        im = ax.imshow(np.asarray(images[k]), cmap=cmap, interpolation="nearest", **imshow_kw)
        if titles is not None:
            ax.set_title(titles[k], fontsize=9)
        if colorbar:
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    plt.show()  # (returns nothing, so a notebook cell does not display the figure twice)


def print_table(rows, headers, floatfmt: str = ".3g") -> None:
    """Print rows (sequences) as a fixed-width text table."""
    def fmt(v):
        if isinstance(v, (float, np.floating)):
            return "nan" if not np.isfinite(v) else format(float(v), floatfmt)
        return str(v)

    cells = [[fmt(v) for v in r] for r in rows]
    widths = [max(len(str(h)), *(len(c[i]) for c in cells)) if cells else len(str(h)) for i, h in enumerate(headers)]
    line = "  ".join(str(h).ljust(w) for h, w in zip(headers, widths))
    print(line)
    print("-" * len(line))
    for c in cells:
        print("  ".join(v.ljust(w) for v, w in zip(c, widths)))


def block(x):
    """Wait for every JAX array in ``x`` (asynchronous dispatch) and return it."""
    import jax

    return jax.block_until_ready(x)


def timed(fn, *args, repeats: int = 3, **kwargs):
    """``(result, first_call_s, median_s)``: the first call includes compilation; the median
    is over ``repeats`` further calls (the CPU is shared, so treat times as indicative)."""
    t0 = time.perf_counter()
    out = block(fn(*args, **kwargs))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn(*args, **kwargs))
        times.append(time.perf_counter() - t0)
    return out, first, (statistics.median(times) if times else first)


def machine_load() -> str:
    try:
        la = os.getloadavg()
        return f"{os.cpu_count()} cores, load average {la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f}"
    except OSError:
        return "load unknown"
