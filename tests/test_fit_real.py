"""Real photos from ../shared/data/probes (skipped with a reason when absent)."""

import numpy as np
import pytest

from tests.conftest import data_path

# FrostKiwi crops (top, bottom, left, right, image size) from SOURCES.md: a check, not an input.
CROPS = {"tokyo": (32, 39, 63, 17, 2960), "lamp": (151, 110, 145, 119, 4096),
         "room": (71, 62, 62, 74, 4096), "tisch": (84, 150, 116, 118, 4000)}


@pytest.mark.data
@pytest.mark.parametrize("name", ["tokyo", pytest.param("lamp", marks=pytest.mark.slow),
                                  pytest.param("room", marks=pytest.mark.slow), pytest.param("tisch", marks=pytest.mark.slow)])
def test_frostkiwi_ball_found_where_the_crop_says(name):
    from envmap_jax.inverse import detect_sphere, load_photo

    ph = load_photo(data_path("probes", "frostkiwi_mirrorball", f"{name}.jpg"))
    det = detect_sphere(np.asarray(ph.linear))
    t, b, l, r, n = CROPS[name]
    cx, cy, rad = (l + n - r) / 2, (t + n - b) / 2, ((n - r - l) + (n - b - t)) / 4
    c = det.circle
    # the crops are hand-tuned for a viewer; agree within 3 % of the radius
    assert abs(c.cx - cx) < 0.03 * rad and abs(c.cy - cy) < 0.03 * rad and abs(c.r - rad) < 0.03 * rad, det.to_dict()


@pytest.mark.data
def test_everett_kitchen_dominant_light_direction():
    from envmap_jax.inverse import fit_probe, load_photo
    from envmap_jax.maps.cubemap import texel_directions
    from envmap_jax.maps.probe_maps import mirrorball_ab_to_dir

    d = np.asarray(texel_directions(4)).reshape(-1, 3)
    peaks, agree, dominant = {}, [], []
    for i in range(25):
        ph = load_photo(data_path("probes", "multi_illumination_everett_kitchen2", "probes", f"dir_{i}_chrome32.jpg"))
        res = fit_probe(ph, sphere=(16.0, 16.0, 15.5), size=4, ball="mirror", orthographic=True,
                        model_error=0.05, uncertainty=False)
        lum = np.asarray(res.map.faces).reshape(-1, 3) @ [0.2126, 0.7152, 0.0722]
        light = d[np.argmax(lum)]
        dominant.append(int(np.argmax(lum)))
        # independent check: the mirror-ball direction of the brightest pixel
        img = np.asarray(ph.linear) @ [0.2126, 0.7152, 0.0722]
        yy, xx = np.mgrid[0:32, 0:32]
        inside = np.hypot(xx + 0.5 - 16, yy + 0.5 - 16) < 14.5
        k = np.argmax(np.where(inside, img, -1))
        a, b = (xx.ravel()[k] + 0.5 - 16) / 15.5, (16 - yy.ravel()[k] - 0.5) / 15.5
        px = np.asarray(mirrorball_ab_to_dir(np.float32(a), np.float32(b)))
        agree.append(float(np.degrees(np.arccos(np.clip(px @ light, -1, 1)))))
        peaks[i] = float(lum.max() / np.median(lum))
        assert res.report["residual"]["chi2_per_datum"] < 50
    # the fitted dominant direction is where the brightest pixel reflects (texels are ~30 deg)
    assert np.median(agree) < 35.0, agree
    # the flash moves between the 25 shots: the dominant direction does too
    assert len(set(dominant)) >= 5, dominant


@pytest.mark.data
@pytest.mark.slow
def test_olapietka_brackets_merge_and_ball():
    from envmap_jax.inverse import detect_sphere, load_photo, merge_brackets

    ph = [load_photo(data_path("probes", "olapietka_multiexposure", f"raw{i}.jpg")) for i in (1, 2, 3)]
    assert [p.exposure_time for p in ph] == pytest.approx([1 / 10, 1 / 40, 1 / 160])
    # This camera's JPEGs disagree with their EXIF times under an sRGB response (auto tone
    # curve); the merge (its exposure and response logic: tests/test_photo.py) resolves it
    # from the pixels by default, without a refusal.
    hdr = merge_brackets(ph)
    # the merge extends the range: fewer clipped pixels than the longest exposure alone
    assert np.asarray(hdr.clipped).mean() < 0.5 * np.asarray(ph[0].clipped).mean()
    # In the full cluttered room (a round bag on the shelf beside it) the detector finds the
    # ball itself, at about (750, 550) with a radius of about 70 px in the student's photos.
    det = detect_sphere(np.asarray(hdr.linear), min_radius=20)
    assert abs(det.circle.cx - 752) < 15 and abs(det.circle.cy - 550) < 15 and 55 < det.circle.r < 85
    # and within the region the photographer framed (the middle third) too
    det = detect_sphere(np.asarray(hdr.linear)[:, 500:1000], min_radius=20)
    assert abs(det.circle.cx + 500 - 752) < 15 and abs(det.circle.cy - 550) < 15 and 55 < det.circle.r < 85
