"""``rtfit.render`` and ``Renderer``: validation, pieces, progress, interrupts, threads, counts."""

from __future__ import annotations

import pathlib
import threading

import numpy as np
import pytest

import rtfit
from rtfit.errors import RenderError
from rtfit.rendering import Renderer

EMPTY = ("image {w} {h}\ncamera eye 0 0 5 lookat 0 0 0 up 0 1 0 fovy 40\n"
         "background 0.25 0.5 0.75\n")


@pytest.fixture(scope="module")
def integrator():
    """The integrator's limits (``rtfit.integrator.limits``), which a test may change."""
    from rtfit import _mitsuba

    _mitsuba.mitsuba()
    from rtfit.integrator import limits

    return limits


@pytest.mark.parametrize("spp", [1.5, True, 0, -3, "4", 2.0, None])
def test_spp_must_be_a_positive_integer(spp):
    with pytest.raises(RenderError, match="spp must be an integer >= 1"):
        Renderer("scenes/reflect.cfg", spp=spp, size=(8, 6))
    with pytest.raises(RenderError, match="spp must be an integer >= 1"):
        rtfit.render("scenes/reflect.cfg", spp=spp, size=(8, 6))


@pytest.mark.parametrize("cutoff", [-1.0, float("nan"), float("inf"), True, "0.1"])
def test_cutoff_must_be_a_finite_number_at_least_zero(cutoff):
    with pytest.raises(RenderError, match="cutoff must be a finite number >= 0"):
        Renderer("scenes/reflect.cfg", cutoff=cutoff, size=(8, 6))


@pytest.mark.parametrize("spp", [1, 16])
def test_a_subset_render_gives_its_pixels_a_whole_renders_values(monkeypatch, integrator, spp):
    """Pixels anywhere in the image, in one piece and in pieces of 32 pixels: bit for bit
    (sample positions are hashes of pixel, sample and seed)."""
    r = Renderer("scenes/refract.cfg", spp=spp, size=(64, 48))
    whole = r.render(seed=5).reshape(-1, 3)
    pixels = np.random.default_rng(1).choice(64 * 48, 700, replace=False).astype(np.uint32)
    render = r.integrator.render_pixels
    for _ in range(3):  # the first traced, the second recorded, the third replayed
        np.testing.assert_array_equal(render(r.mi_scene, pixels, seed=5, spp=spp),
                                      whole[pixels])
    monkeypatch.setattr(integrator, "SINGLE_PIECE_SAMPLES", 32 * spp)
    np.testing.assert_array_equal(render(r.mi_scene, pixels, seed=5, spp=spp), whole[pixels])


def test_progress_reports_samples_and_pieces_do_not_change_the_image(monkeypatch, integrator):
    scene = rtfit.load_cfg("scenes/refract.cfg")
    whole = Renderer(scene, spp=4, size=(96, 72)).render(seed=3)  # one piece
    # Small pieces: every band of rows is its own kernel launch, with progress after each.
    monkeypatch.setattr(integrator, "SINGLE_PIECE_SAMPLES", 4096)
    monkeypatch.setattr(integrator, "PIECE_SECONDS", 1e-6)
    calls = []
    r = Renderer(scene, spp=4, size=(96, 72))
    pieces = r.render(seed=3, progress=lambda done, total: calls.append((done, total)))
    np.testing.assert_array_equal(pieces, whole)
    total = 96 * 72 * 4
    assert calls[0] == (0, total) and calls[-1] == (total, total)
    assert len(calls) > 10
    assert all(a[0] < b[0] for a, b in zip(calls, calls[1:], strict=False))
    assert r.stats.rays > 0 and r.stats.shadow_rays > 0


def test_passes_of_samples_render_what_one_pass_renders(monkeypatch, integrator):
    # A pixel's samples split into passes are summed in float64: same image to rounding.
    scene = rtfit.load_cfg("scenes/crosscheck.cfg")
    one = Renderer(scene, spp=16, size=(32, 24)).render(seed=1)
    monkeypatch.setattr(integrator, "PASS_SAMPLES", 4)
    calls = []
    passes = Renderer(scene, spp=16, size=(32, 24)).render(
        seed=1, progress=lambda done, total: calls.append(done))
    # One pass sums 16 samples (each ≤ 1) in float32: each addition rounds by at most
    # ulp(16)/2 ≈ 9.5e-7, so the mean of 16 differs by at most 9.5e-7 from the exact one;
    # passes add in float64. Two such errors: 2e-6.
    np.testing.assert_allclose(passes, one, rtol=0, atol=2e-6)
    assert len(calls) >= 5


def test_keyboard_interrupt_between_pieces_stops_the_render(monkeypatch, integrator):
    monkeypatch.setattr(integrator, "SINGLE_PIECE_SAMPLES", 4096)
    monkeypatch.setattr(integrator, "PIECE_SECONDS", 1e-6)
    calls = []

    def progress(done: int, total: int) -> None:
        calls.append(done)
        if done > 0:
            raise KeyboardInterrupt

    r = Renderer("scenes/refract.cfg", size=(96, 72))
    with pytest.raises(KeyboardInterrupt):
        r.render(progress=progress)
    assert len(calls) == 2  # the start, then the first piece: nothing rendered after it
    assert r.render().shape == (72, 96, 3)  # the renderer still works


def test_more_than_2_to_the_32_samples_render():
    # 256 × 256 pixels × 65537 samples = 2^32 + 2^16 camera rays, each a miss.
    spp = 2**16 + 1
    r = Renderer(rtfit.parse_cfg(EMPTY.format(w=256, h=256)), spp=spp)
    image = r.render()
    np.testing.assert_array_equal(image, np.broadcast_to([0.25, 0.5, 0.75], image.shape))
    assert r.stats.rays == 256 * 256 * spp > 2**32


def test_ray_counts_are_returned_not_kept_on_the_integrator():
    r = Renderer("scenes/refract.cfg", size=(64, 48))
    r.render()
    result = r.integrator.render_image(r.mi_scene, spp=1)
    assert (result.rays, result.shadow_rays) == (r.stats.rays, r.stats.shadow_rays)
    assert not hasattr(r.integrator, "count_rays") and not hasattr(r.integrator, "ray_counts")


def test_threads_may_share_a_renderer_and_render_one_scene():
    # Renders are serialised by the integrator's lock: every one succeeds, all are equal.
    r = Renderer("scenes/refract.cfg", size=(48, 36))
    expected = r.render()
    other = Renderer("scenes/refract.cfg", size=(48, 36))
    errors, images = [], []

    def work(renderer: Renderer) -> None:
        try:
            for _ in range(10):
                images.append(renderer.render())
        except Exception as exc:  # noqa: BLE001 -- collected and reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(x,)) for x in (r, r, other, other)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]
    assert len(images) == 40
    for image in images:
        np.testing.assert_array_equal(image, expected)


def _lit(n: int) -> rtfit.scene.Scene:
    import random

    rng = random.Random(0)
    lights = "\n".join(
        f"light point position {rng.uniform(-9, 9):.3f} {rng.uniform(3, 9):.3f} "
        f"{rng.uniform(-9, 9):.3f} intensity 0.01 0.02 0.03" for _ in range(n))
    text = pathlib.Path("scenes/refract.cfg").read_text(encoding="utf-8")
    return rtfit.parse_cfg(text + lights + "\nlight directional direction 1 -2 0.5 "
                           "intensity 0.1 0.1 0.1\n")


def test_many_lights_loop_over_a_table_as_the_unrolled_kernel_renders(monkeypatch, integrator):
    scene = _lit(12)  # 15 lights: beyond UNROLL_LIGHTS, a loop over the light table
    table = Renderer(scene, size=(48, 36)).render()
    monkeypatch.setattr(integrator, "UNROLL_LIGHTS", 100)
    unrolled = Renderer(scene, size=(48, 36)).render()
    # The same terms in the same order; float32 contraction may differ by an ulp or two.
    np.testing.assert_allclose(table, unrolled, rtol=1e-6, atol=1e-7)


def test_lights_packed_into_one_table_render_the_same_image(monkeypatch):
    from rtfit import rendering

    scene = _lit(20)
    separate = Renderer(scene, size=(48, 36))
    monkeypatch.setattr(rendering, "LIGHT_TABLE_MIN", 8)
    packed = Renderer(scene, size=(48, 36))
    np.testing.assert_array_equal(packed.render(), separate.render())
    keys = set(packed.params.keys())
    assert {"lights.position", "lights.intensity"} <= keys and "light0.position" not in keys
    assert "light0.position" in set(separate.params.keys())
