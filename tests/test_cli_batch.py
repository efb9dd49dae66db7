"""The batch runner of ``envmap-jax fit --batch`` (envmap_jax/cli/_batch.py): planning and
its checks, resuming, a bad photo skipped without stopping the batch, the summary."""

from __future__ import annotations

import io
import os

import pytest

from envmap_jax.cli._batch import BatchItem, plan_batch, run_batch, summary_table
from envmap_jax.cli._common import UsageError
from envmap_jax.errors import ImageWriteError, PhotoError


def _folder(tmp_path, names):
    src = tmp_path / "photos"
    src.mkdir()
    for n in names:
        (src / n).write_bytes(b"x")
    return src


def test_plan_sorts_photos_and_ignores_other_files(tmp_path):
    src = _folder(tmp_path, ["b.jpg", "a.EXR", "notes.txt", "c.png"])
    items = plan_batch(src, tmp_path / "out")
    assert [i.photo.name for i in items] == ["a.EXR", "b.jpg", "c.png"]
    assert [i.out.name for i in items] == ["a.exr", "b.exr", "c.exr"]
    assert [i.report.name for i in items] == ["a.json", "b.json", "c.json"]
    assert not (tmp_path / "out").exists()  # planning creates nothing


@pytest.mark.parametrize("case", ["not-a-folder", "empty", "same-stem", "out-is-src", "no-parent"])
def test_plan_refuses_bad_batches_before_any_work(tmp_path, case):
    src = _folder(tmp_path, ["a.jpg", "a.png"] if case == "same-stem" else ([] if case == "empty" else ["a.jpg"]))
    out = {"out-is-src": src, "no-parent": tmp_path / "missing" / "out"}.get(case, tmp_path / "out")
    folder = tmp_path / "nothing" if case == "not-a-folder" else src
    err = ImageWriteError if case == "no-parent" else UsageError
    with pytest.raises(err):
        plan_batch(folder, out)


def _fake_fit(calls):
    def fit_one(item: BatchItem) -> str:
        calls.append(item.photo.name)
        if item.photo.name.startswith("bad"):
            raise PhotoError(f"{item.photo.name}: all pixels are clipped")
        item.out.write_bytes(b"map")
        item.report.write_text("{}")
        return "face 8"

    return fit_one


def test_run_skips_a_bad_photo_resumes_and_summarises(tmp_path):
    src = _folder(tmp_path, ["a.jpg", "bad.jpg", "c.jpg"])
    items = plan_batch(src, tmp_path / "out")
    calls, log = [], io.StringIO()
    out = run_batch(items, _fake_fit(calls), stream=log)
    assert [o.status for o in out] == ["done", "failed", "done"]
    assert calls == ["a.jpg", "bad.jpg", "c.jpg"]
    assert "all pixels are clipped" in out[1].message and "failed, skipped" in log.getvalue()
    assert "[3/3] c.jpg" in log.getvalue() and "s/photo" in log.getvalue()
    # a second run resumes: finished photos are skipped, the failed one is tried again
    calls.clear()
    again = run_batch(items, _fake_fit(calls), stream=io.StringIO())
    assert [o.status for o in again] == ["skipped", "failed", "skipped"] and calls == ["bad.jpg"]
    table = summary_table(out)
    assert table.splitlines()[-1] == "2 fitted, 0 skipped (already done), 1 failed"
    assert "bad.jpg" in table and "failed" in table


def test_run_redoes_a_photo_whose_report_is_missing(tmp_path):
    # the report is written last: a map without its report is an interrupted fit
    src = _folder(tmp_path, ["a.jpg"])
    items = plan_batch(src, tmp_path / "out")
    os.makedirs(tmp_path / "out")
    items[0].out.write_bytes(b"half")
    calls = []
    assert [o.status for o in run_batch(items, _fake_fit(calls), stream=io.StringIO())] == ["done"]
    assert calls == ["a.jpg"]


def test_run_lets_a_bug_or_an_interrupt_stop_the_batch(tmp_path):
    items = plan_batch(_folder(tmp_path, ["a.jpg", "b.jpg"]), tmp_path / "out")

    def boom(item):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(items, boom, stream=io.StringIO())


@pytest.mark.slow
def test_fit_batch_end_to_end(tmp_path, capsys):
    """``envmap-jax fit --batch DIR --out-dir OUT``: two small photos fitted in one process,
    a corrupt one reported and skipped (exit 2 at the end, after the others), a second run
    resumes and fits nothing again."""
    import json

    import numpy as np

    from envmap_jax.cli import main
    from envmap_jax.io import write_image
    from envmap_jax.maps.procedural import default_sky
    from envmap_jax.testing.photos import analytic_probe_photo

    src = tmp_path / "probes"
    src.mkdir()
    sky = default_sky(sun_radiance=50.0)
    circles = []
    for i in range(2):
        photo, view = analytic_probe_photo(sky, 32, 20.0, seed=i)
        write_image(str(src / f"ball{i}.exr"), np.asarray(photo.linear))
        circles.append(view.circle)
    (src / "broken.exr").write_bytes(b"not an exr at all")
    out = tmp_path / "maps"
    sphere = ",".join(f"{v:.4f}" for v in circles[0])
    argv = ["fit", "--batch", str(src), "--out-dir", str(out), "--size", "8", "--fov", "20", "--sphere", sphere]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert "2 fitted, 0 skipped (already done), 1 failed" in captured.out
    assert "broken.exr" in captured.out and "1 of 3 photos failed" in captured.err
    for i in range(2):
        rep = json.loads((out / f"ball{i}.json").read_text())
        assert rep["outputs"]["map"] == str(out / f"ball{i}.exr") and (out / f"ball{i}.exr").exists()
    assert not (out / "broken.exr").exists() and not list(out.glob(".*partial*"))
    assert main(argv) == 2  # resumed: the finished ones are skipped, the broken one fails again
    assert "0 fitted, 2 skipped (already done), 1 failed" in capsys.readouterr().out


def test_fit_batch_flag_errors():
    from envmap_jax.cli import main

    assert main(["fit", "--batch", "somewhere"]) == 2  # no --out-dir
    assert main(["fit", "a.jpg", "--batch", "d", "--out-dir", "o"]) == 2
    assert main(["fit", "a.jpg"]) == 2  # no --out
    assert main(["fit", "a.jpg", "--out", "x.exr", "--out-dir", "o"]) == 2
