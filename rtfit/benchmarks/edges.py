"""How well rtfit's AD sees each pixel-integrated derivative (``rtfit bench edges``).

For one parameter θ of each kind (``glass.eta``, ``mirror.kr:grey``, a diffuse ``kd``, a
sphere's centre (a glass and a mirror ball's) and radius, a quad's corner, the camera's
eye and ``fovy``, a light's position) on the course scenes (``crosscheck.cfg``: glass
and mirror balls before an emissive checker; ``refract.cfg``; ``reflect.cfg``), on the
photo scene of the calibration benchmark (a glass ball before an emissive checker) and
on an emissive ball (:data:`LAMP_CFG`), at a small size:

* **AD, forward**: Dr.Jit forward mode through ``mi.render`` (``dr.forward``) of an
  ``AD_SPP`` render, edges included (:mod:`rtfit.integrator.footprint`); θ enters the
  Mitsuba parameters as ``v0 + δ·v'`` with ``δ`` the
  differentiated variable (at 0) and ``v'`` the tangent of
  :func:`rtfit.translate.mitsuba_values` (a central difference over
  :func:`rtfit.fitting._model.tangent_step`: the values are smooth functions of θ), as
  a fit's AD Jacobian does. The image-summed derivative is
  the sum of the derivative image over pixels and channels;
* **AD, reverse**: ``dr.backward`` of the image's sum, same render and seed;
* **AD over seeds**: the forward-mode image sum's mean over :data:`AD_SEED` and
  :data:`AD_SPREAD_SEEDS` ± its standard error: one AD render's own noise;
* **AD, point samples**: forward mode with ``edges=False``: the point samples' own
  derivative, which misses every edge's motion;
* **finite differences**: central differences of ``FD_SPP`` renders with common random
  numbers (the same seed on both sides), with the step a fit uses
  (:func:`rtfit.fitting._steps.fd_steps`: edges move by about half a pixel; 1 % for
  colours; where an object behind the camera makes a camera step degenerate,
  :func:`camera_step`), for the seeds :data:`FD_SUM_SEEDS`. Their image sums' mean is
  the reference, its standard error (their standard deviation over √seeds) its noise.
  :data:`REFERENCES` makes some rows' references otherwise: where the image sum's
  differences still change at a fraction of that step (the ball scene's ``fovy``, whose
  differences grow as the step shrinks down to an eighth of it; the refraction scene's
  glass ball's radius), the reference takes that fraction of the step and at least as
  many times the samples (its noise, from the samples an edge crosses, grows as the step
  shrinks); where the differences' noise alone hides whether they are converged (a
  translation's image sum is a small difference of the gains and losses on either side
  of what moves: the emissive ball's centre, the camera's eye), the reference takes more
  samples at a fit's step; where more samples show that they are not, both (the ball
  scene's quad's corner at half the step; the reflection scene's mirror ball's centre,
  whose differences shrink as the step does down to a quarter of it; the ball scene's
  mirror ball's centre, whose differences grow as the step shrinks down to a quarter of
  it); where a fit's step smears each pixel's differences (a glass ball's centre: the
  checker seen through the glass moves farther than the ball over it), an eighth of the
  step;
* **half-step check**: the same differences at half the reference's step (same samples
  and seeds): a reference is converged in its step when the two agree
  (:func:`step_converged`);
* **per-pixel correlation** (Pearson, over every pixel and channel) of AD with the first
  seed's differences, and the differences' own seed-to-seed correlation — an unbiased
  derivative as noisy as one finite-difference estimate would reach the latter.

The target an edge-aware derivative is judged by: the image-summed derivative within 5 %
of the differences' plus twice their standard error (:func:`sum_within`), and a per-pixel
correlation at least 0.9 of their own.
"""

from __future__ import annotations

import math
import pathlib
import time
from typing import Any

import numpy as np

from rtfit.benchmarks import _measure, finish, fmt, machine_info, pyplot, record, section, table

SIZE = (100, 75)
AD_SPP = 64
FD_SPP = 512
FD_SEEDS = (11, 12)
#: the seeds whose differences' image sums give the reference sum and its standard error
#: (the first two are :data:`FD_SEEDS`, whose images the correlations compare): two
#: seeds' difference is too rough a measure of the sums' noise, which in some rows is
#: several times larger
FD_SUM_SEEDS = (*FD_SEEDS, 13, 14, 15, 16)
AD_SEED = 5
#: further seeds of the AD render (forward mode): the mean of its image sums over them and
#: :data:`AD_SEED`, with its standard error, shows how much of a row's miss is one AD
#: render's own noise (a row's AD, as a fit's Jacobian, is one render's)
AD_SPREAD_SEEDS = (6, 7, 8, 9, 10)
QUICK_SIZE = (40, 30)
QUICK_AD_SPP = 4
QUICK_FD_SPP = 64
#: the image-summed derivative within this share of the differences' (plus
#: :data:`SUM_ERRORS` of their standard errors) ...
SUM_TOLERANCE = 0.05
#: ... plus this many standard errors of the differences' mean sum ...
SUM_ERRORS = 2.0
#: ... and a correlation with them at least this share of their own seed-to-seed one
CORRELATION_SHARE = 0.9

#: :func:`block_error`'s blocks are this many pixels on a side
BLOCK = 5

#: a reference is converged in its step when half the step changes its sum by less than
#: this share (a fifth of :data:`SUM_TOLERANCE`: the step's bias takes at most a fifth of
#: the target) plus :data:`SUM_ERRORS` standard errors
STEP_TOLERANCE = 0.01
#: (scene label, parameter): (how many times smaller than a fit's the full run's reference
#: step is, how many times :data:`FD_SPP` samples it takes): rows whose differences' sum is not
#: converged at a fit's step (:func:`step_converged`) and is at a finer one, with at least
#: as many times the samples; rows whose differences at :data:`FD_SPP` are too noisy to
#: tell, with more samples at a fit's step; rows whose differences at a fit's step
#: smear each pixel's derivative (a glass ball's translation: the checker seen through it
#: moves farther than the ball over the step; the emitters' edges, which AD puts in the
#: pixels that hold them, the lamp's rim and the ball and photo scenes' checker borders,
#: move half a pixel), at a finer step with as many times the samples
REFERENCES = {("ball", "camera.fovy"): (8, 8), ("refract", "sphere0.radius"): (2, 2),
              ("ball", "quad0.corner:x"): (4, 8), ("reflect", "sphere0.center:x"): (4, 8),
              ("ball", "camera.eye:x"): (4, 8), ("reflect", "camera.eye:x"): (1, 8),
              ("refract", "camera.eye:x"): (1, 8), ("refract", "light0.position:x"): (1, 8),
              ("lamp", "sphere0.center:x"): (4, 8), ("lamp", "sphere0.radius"): (4, 8),
              ("ball", "sphere0.center:x"): (8, 8), ("ball", "glass.eta"): (4, 8),
              ("ball", "sphere0.radius"): (4, 8), ("photo", "glass.eta"): (4, 8),
              ("photo", "sphere0.radius"): (4, 8), ("photo", "camera.fovy"): (4, 8),
              ("photo", "sphere0.center:x"): (8, 8), ("refract", "sphere0.center:x"): (8, 8),
              ("ball", "sphere1.center:x"): (4, 8)}

#: a fit's camera step below this share of :func:`camera_step` is degenerate (an object
#: behind the camera projects to infinity); :func:`camera_step` replaces it
DEGENERATE = 1e-3

#: an emissive ball before an emissive checker and the background: its silhouette is the
#: only edge that moves with it
LAMP_CFG = """image {w} {h}
camera eye 0 0.3 6 lookat 0 0 0 up 0 1 0 fovy 40
background 0.6 0.4 0.2
max_depth 2
material backdrop emissive radiance 0.9 0.9 0.9 radiance2 0.1 0.15 0.5 check_size 0.5
material lamp emissive radiance 2 1.6 1.2
quad corner -3.2 -1.7 -3 edge1 5.5 0 0 edge2 0 3.4 0 material backdrop
sphere center -1.1 0.2 0 radius 0.9 material lamp
"""

#: (label, scene: a file in scenes/, "photo" or "lamp", parameters), in the table's order
CASES = (
    ("ball", "crosscheck.cfg", ("glass.eta", "mirror.kr:grey", "sphere0.center:x",
                                "sphere0.radius", "sphere1.center:x", "quad0.corner:x",
                                "camera.eye:x", "camera.fovy")),
    ("photo", "photo", ("glass.eta", "sphere0.center:x", "sphere0.radius", "camera.fovy")),
    ("refract", "refract.cfg", ("glass.eta", "mirror.kr:grey", "red.kd:grey",
                                "sphere0.center:x", "sphere0.radius", "camera.eye:x",
                                "camera.fovy", "light0.position:x")),
    ("reflect", "reflect.cfg", ("mirror.kr:grey", "red.kd:grey", "sphere0.center:x",
                                "quad0.corner:x", "camera.eye:x", "camera.fovy",
                                "light0.position:x")),
    ("lamp", "lamp", ("sphere0.center:x", "sphere0.radius")),
)


#: the quick run's rows: an edge through glass, a colour, a quad's edges, a shadow's
#: boundary, a rim (a test of the harness, not a measurement)
QUICK_CASES = (
    ("ball", "crosscheck.cfg", ("glass.eta", "mirror.kr:grey", "quad0.corner:x")),
    ("refract", "refract.cfg", ("red.kd:grey", "light0.position:x")),
    ("lamp", "lamp", ("sphere0.center:x", "sphere0.radius")),
)


def _scene(source: str, size: tuple[int, int]) -> Any:
    from rtfit.benchmarks import calibration
    from rtfit.cfg import load_cfg

    if source == "photo":
        return calibration.photo_scene(calibration.TABLE_ETA, size)
    if source == "lamp":
        import rtfit

        return rtfit.parse_cfg(LAMP_CFG.format(w=size[0], h=size[1]), "lamp.cfg")
    return load_cfg(_measure.SCENES / source)


def camera_step(scene: Any, attribute: str, size: tuple[int, int]) -> float | None:
    """A camera step that moves the image centre (``eye``) or its rim (``fovy``) by about
    half a pixel; None for other parameters."""
    cam = scene.camera
    if attribute == "fovy":
        return 0.5 * float(cam.fovy) / size[1]
    if attribute != "eye":
        return None
    distance = float(np.linalg.norm(np.subtract(cam.lookat, cam.eye)))
    return 0.5 * distance * 2 * math.tan(math.radians(cam.fovy) / 2) / size[1]


def sum_within(ad_sum: float, fd_sums: list[float]) -> bool:
    """Whether an image-summed AD derivative is within :data:`SUM_TOLERANCE` of the
    differences' mean sum plus :data:`SUM_ERRORS` of its standard errors."""
    mean = float(np.mean(fd_sums))
    return bool(mean and abs(ad_sum - mean)
                <= SUM_TOLERANCE * abs(mean) + SUM_ERRORS * standard_error(fd_sums))


def step_converged(sums: list[float], half_sums: list[float]) -> bool:
    """Whether the differences at half the step agree with the reference's within
    :data:`STEP_TOLERANCE` of the reference plus :data:`SUM_ERRORS` standard errors of the
    two means' difference."""
    mean, half = float(np.mean(sums)), float(np.mean(half_sums))
    error = math.hypot(standard_error(sums), standard_error(half_sums))
    return bool(abs(half - mean) <= STEP_TOLERANCE * abs(mean) + SUM_ERRORS * error)


def standard_error(sums: list[float]) -> float:
    """The standard error of the mean of ``sums`` (their sample standard deviation over
    √count)."""
    return float(np.std(sums, ddof=1) / math.sqrt(len(sums)))


def block_error(ads: list[np.ndarray], fds: list[np.ndarray]) -> float | None:
    """How far the mean of AD renders is from the differences' mean, block by block: over
    :data:`BLOCK` × :data:`BLOCK` pixel blocks (channels summed), the squared difference
    of the two means' block sums less its expected value from their noise (the variances
    of the means), summed and over the differences' squared block sums (None when they
    are all zero). Unlike the image sum, an error in one block cannot offset another's."""
    def blocks(images: list[np.ndarray]) -> np.ndarray:
        x = np.asarray(images, dtype=np.float64).sum(axis=-1)
        h, w = (x.shape[1] // BLOCK) * BLOCK, (x.shape[2] // BLOCK) * BLOCK
        return x[:, :h, :w].reshape(len(x), h // BLOCK, BLOCK, w // BLOCK, BLOCK).sum((2, 4))

    a, f = blocks(ads), blocks(fds)
    noise = a.var(axis=0, ddof=1) / len(a) + f.var(axis=0, ddof=1) / len(f)
    scale = float(np.sum(f.mean(axis=0) ** 2))
    excess = float(np.sum((a.mean(axis=0) - f.mean(axis=0)) ** 2 - noise))
    return excess / scale if scale > 0 else None


def correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation of two derivative images over every pixel and channel (None
    when either is constant)."""
    a = np.asarray(a, dtype=np.float64).ravel() - np.mean(a)
    b = np.asarray(b, dtype=np.float64).ravel() - np.mean(b)
    den = float(np.sqrt(np.dot(a, a) * np.dot(b, b)))
    return float(np.dot(a, b) / den) if den > 0 else None


class Probe:
    """One scene loaded into Mitsuba, and one fitted scalar θ of it to differentiate."""

    def __init__(self, scene: Any, name: str, size: tuple[int, int], ad_spp: int,
                 edges: bool = True):
        from rtfit.fitting._params import initial_values, resolve
        from rtfit.fitting._steps import fd_steps
        from rtfit.rendering import Renderer

        self.scene, self.name, self.size = scene, name, size
        self.params = resolve(scene, [name])
        self.theta = float(initial_values(scene, self.params)[0])
        self.step = float(fd_steps(scene, self.params, np.array([self.theta]), size)[0])
        self.step_source = "fit"
        floor = camera_step(scene, self.params[0].attribute, size)
        if floor is not None and self.step < DEGENERATE * floor:
            self.step, self.step_source = floor, "camera"
        self.renderer = Renderer(scene, size=size, spp=ad_spp, edges=edges)
        self.mi = self.renderer.mi

    def values(self, theta: float) -> dict[str, Any]:
        """The Mitsuba values that put θ into the scene."""
        from rtfit.fitting._params import scene_values
        from rtfit.translate import mitsuba_values

        at = self.scene.with_values(scene_values(self.scene, self.params, [theta]))
        return mitsuba_values(at, [q.source for q in self.params], self.size)

    def assign(self, values: dict[str, Any]) -> None:
        p = self.renderer.params
        for key, value in values.items():
            p[key] = value
        p.update()

    def linearised(self) -> Any:
        """Put ``v0 + δ·v'`` into the parameters; return δ (grad-enabled, at 0)."""
        from rtfit.fitting._model import linearise, tangent_step

        eps = tangent_step(self.theta)
        return linearise(self.mi, self.renderer.params, self.values(self.theta),
                         self.values(self.theta + eps), self.values(self.theta - eps), eps)

    def forward(self, seed: int) -> np.ndarray:
        """The forward-mode derivative image."""
        import drjit as dr

        mi, r = self.mi, self.renderer
        delta = self.linearised()
        image = mi.render(r.mi_scene, r.params, spp=r.spp, seed=seed)
        dr.forward(delta)
        forward = np.asarray(dr.grad(image), dtype=np.float64)
        self.assign(self.values(self.theta))  # no gradient-tracked values left behind
        return forward

    def ad(self, seed: int) -> tuple[np.ndarray, float]:
        """The forward-mode derivative image and the reverse-mode derivative of its sum."""
        import drjit as dr

        mi, r = self.mi, self.renderer
        forward = self.forward(seed)
        delta = self.linearised()
        image = mi.render(r.mi_scene, r.params, spp=r.spp, seed=seed)
        dr.backward(dr.sum(image, axis=None))
        reverse = float(dr.grad(delta)[0])
        self.assign(self.values(self.theta))  # no gradient-tracked values left behind
        return forward, reverse

    def fd(self, spp: int, seed: int, share: float = 1.0) -> np.ndarray:
        """Central differences of ``spp`` renders at θ ± ``share``·step, both with
        ``seed``."""
        r, step = self.renderer, share * self.step
        out = []
        for theta in (self.theta + step, self.theta - step):
            self.assign(self.values(theta))
            out.append(r.integrator.render_image(r.mi_scene, seed=seed, spp=spp).image
                       .astype(np.float64))
        self.assign(self.values(self.theta))
        return (out[0] - out[1]) / (2 * step)


def measure(label: str, scene: Any, name: str, size: tuple[int, int], ad_spp: int,
            fd_spp: int, reference: tuple[int, int] = (1, 1)) -> dict[str, Any]:
    """One row of the table: AD (forward and reverse) against finite differences, whose
    step is a fit's over ``reference[0]`` with ``reference[1]`` times ``fd_spp`` samples."""
    t0 = time.perf_counter()
    probe = Probe(scene, name, size, ad_spp)
    fit_step, (divisor, samples) = probe.step, reference
    probe.step, fd_spp = fit_step / divisor, fd_spp * samples
    forward, reverse = probe.ad(AD_SEED)
    t_ad = time.perf_counter() - t0
    ads = [forward] + [probe.forward(s) for s in AD_SPREAD_SEEDS]
    ad_sums = [float(a.sum()) for a in ads]
    t1 = time.perf_counter()
    points, _ = Probe(scene, name, size, ad_spp, edges=False).ad(AD_SEED)
    t_points = time.perf_counter() - t1
    t2 = time.perf_counter()
    fds = [probe.fd(fd_spp, s) for s in FD_SUM_SEEDS]
    sums = [float(f.sum()) for f in fds]
    half_sums = [float(probe.fd(fd_spp, s, 0.5).sum()) for s in FD_SUM_SEEDS]
    fd_sum = float(np.mean(sums))
    ad_sum = float(forward.sum())
    corr = correlation(forward, fds[0])
    self_corr = correlation(fds[0], fds[1])
    row = {
        "scene": label, "parameter": name, "value": probe.theta, "step": probe.step,
        "step_source": probe.step_source, "fit_step": fit_step, "fd_spp": fd_spp,
        "ad_forward_sum": ad_sum, "ad_reverse_sum": reverse,
        "ad_seed_sums": ad_sums, "ad_sum_mean": float(np.mean(ad_sums)),
        "ad_sum_error": standard_error(ad_sums),
        "ad_forward_abs_sum": float(np.abs(forward).sum()),
        "forward_reverse_relative": (abs(ad_sum - reverse) / max(abs(ad_sum), abs(reverse))
                                     if max(abs(ad_sum), abs(reverse)) > 0 else 0.0),
        "points_sum": float(points.sum()),
        "points_over_fd": float(points.sum()) / fd_sum if fd_sum else None,
        "points_correlation": correlation(points, fds[0]),
        "fd_sum": fd_sum, "fd_sums": sums, "fd_sum_spread": abs(sums[0] - sums[1]),
        "fd_sum_error": standard_error(sums),
        "fd_half_sums": half_sums, "fd_half_sum": float(np.mean(half_sums)),
        "fd_half_error": standard_error(half_sums),
        "step_converged": step_converged(sums, half_sums),
        "ad_over_fd": ad_sum / fd_sum if fd_sum else None,
        "correlation_ad_fd": corr, "correlation_fd_fd": self_corr,
        "correlation_share": (corr / self_corr if corr is not None and self_corr else None),
        "block_error": block_error(ads, fds),
        "ad_seconds": t_ad, "points_seconds": t_points,
        "fd_seconds": time.perf_counter() - t2,
    }
    row["sum_within_tolerance"] = sum_within(ad_sum, sums)
    row["correlation_met"] = bool(row["correlation_share"] is not None
                                  and row["correlation_share"] >= CORRELATION_SHARE)
    row["met"] = row["sum_within_tolerance"] and row["correlation_met"]
    print(f"   {label} {name}: AD {fmt(ad_sum)} (reverse {fmt(reverse)}), FD {fmt(fd_sum)}, "
          f"corr {fmt(corr)} (FD self {fmt(self_corr)})", flush=True)
    return row


def run(out_dir: pathlib.Path, quick: bool = False) -> dict[str, Any]:
    size = QUICK_SIZE if quick else SIZE
    ad_spp = QUICK_AD_SPP if quick else AD_SPP
    fd_spp = QUICK_FD_SPP if quick else FD_SPP
    data: dict[str, Any] = {"benchmark": "edges", "quick": quick, "machine": machine_info(),
                            "size": list(size), "ad_spp": ad_spp, "fd_spp": fd_spp,
                            "fd_seeds": list(FD_SEEDS), "fd_sum_seeds": list(FD_SUM_SEEDS),
                            "ad_seed": AD_SEED, "ad_spread_seeds": list(AD_SPREAD_SEEDS),
                            "sum_tolerance": SUM_TOLERANCE,
                            "sum_errors": SUM_ERRORS,
                            "correlation_share_target": CORRELATION_SHARE, "block": BLOCK}
    rows = []
    t0 = time.perf_counter()
    references = {} if quick else REFERENCES  # the quick run tests the harness alone
    for label, source, names in QUICK_CASES if quick else CASES:
        scene = _scene(source, size)
        rows += [measure(label, scene, name, size, ad_spp, fd_spp,
                         references.get((label, name), (1, 1))) for name in names]
    data["rows"] = rows
    data["seconds"] = time.perf_counter() - t0
    data["met"] = sum(r["met"] for r in rows)
    return record(out_dir, "edges", data, chart)


def _label(row: dict[str, Any]) -> str:
    return f"{row['scene']}: {row['parameter']}"


def _reference(row: dict[str, Any]) -> str:
    """How a row's reference differs from the others' (a finer step, more samples)."""
    if row["step"] < row["fit_step"]:
        return (f"{_label(row)}: {fmt(row['fit_step'] / row['step'])} times smaller a step "
                f"and {row['fd_spp']} spp, as its differences change at a fit's step (in their "
                "sum or pixel by pixel); ")
    return (f"{_label(row)}: {row['fd_spp']} spp at a fit's step, as fewer samples' "
            "noise hides whether its differences change there; ")


def chart(data: dict[str, Any], path: pathlib.Path) -> None:
    plt = pyplot()
    rows = data["rows"]
    y = np.arange(len(rows))[::-1]
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 0.32 * len(rows) + 1.6), sharey=True)

    def values(key: str) -> list[float]:
        return [r[key] if r.get(key) is not None else np.nan for r in rows]

    a.barh(y, values("ad_over_fd"), color=["tab:green" if r["sum_within_tolerance"]
                                           else "tab:red" for r in rows])
    a.scatter(values("points_over_fd"), y, marker="x", s=24, color="black", zorder=3,
              label="point samples' AD (edges off)")
    a.axvspan(1 - data["sum_tolerance"], 1 + data["sum_tolerance"], color="grey", alpha=0.3,
              label=f"±{fmt(100 * data['sum_tolerance'])} %")
    a.axvline(0, color="black", lw=0.8)
    a.set_xscale("symlog", linthresh=0.1)
    a.set_yticks(y, [_label(r) for r in rows], fontsize=7)
    a.set_xlabel("image-summed derivative: AD / finite differences")
    a.set_title("How much of the derivative AD sees", fontsize=10)
    a.legend(fontsize=7)
    b.scatter(values("correlation_fd_fd"), y, marker="|", s=120, color="black",
              label="finite differences, seed to seed")
    b.scatter(values("correlation_ad_fd"), y, marker="o", s=18, color="tab:blue",
              label="AD against finite differences")
    b.scatter(values("points_correlation"), y, marker="x", s=24, color="grey",
              label="point samples' AD against finite differences")
    b.axvline(0, color="grey", lw=0.8)
    b.set_xlim(-0.3, 1.05)
    b.set_xlabel("per-pixel correlation")
    w, h = data["size"]
    b.set_title(f"{w}×{h}: AD {data['ad_spp']} spp, differences {data['fd_spp']} spp",
                fontsize=10)
    finish(fig, path, [b])


def summary(data: dict[str, Any]) -> str:
    rows = data["rows"]
    body = [[r["scene"], f"`{r['parameter']}`", r["step"], r.get("points_sum"),
             r["ad_forward_sum"], r["ad_reverse_sum"],
             f"{fmt(r['ad_sum_mean'])} ± {fmt(r['ad_sum_error'], 2)}",
             f"{fmt(r['fd_sum'])} ± {fmt(r['fd_sum_error'], 2)}",
             f"{fmt(r['fd_half_sum'])} ± {fmt(r['fd_half_error'], 2)}", r["ad_over_fd"],
             r.get("points_correlation"), r["correlation_ad_fd"], r["correlation_fd_fd"],
             r.get("block_error"), r["met"]] for r in rows]
    noisy = [r for r in rows if r["fd_sum"] and r["fd_sum_error"]
             > data["sum_tolerance"] * abs(r["fd_sum"])]
    w, h = data["size"]
    worst = max(rows, key=lambda r: r["forward_reverse_relative"])
    within = [r for r in rows if r["sum_within_tolerance"]]
    correlated = [r for r in rows if r["correlation_met"]]
    seeds, errors = data["fd_sum_seeds"], data["sum_errors"]
    own = [r for r in rows if r["step"] < r["fit_step"] or r["fd_spp"] > data["fd_spp"]]
    unconverged = [_label(r) for r in rows if not r["step_converged"]]
    noise = [_label(r) for r in rows if not r["sum_within_tolerance"]
             and sum_within(r["ad_sum_mean"], r["fd_sums"])]
    ad_seeds = [data["ad_seed"], *data["ad_spread_seeds"]]
    block = data.get("block", BLOCK)
    return section(
        "## 11. Edge derivatives",
        f"Image-summed derivative (over pixels and channels) of {w}×{h} course renders: "
        f"Dr.Jit AD of a {data['ad_spp']}-spp render (forward `dr.forward`, reverse "
        f"`dr.backward` of the sum), with the motion of edges across each sample's "
        "footprint (`rtfit.integrator.footprint`) and without it (the point samples' own "
        f"derivative, `edges=False`), against central differences of {data['fd_spp']}-spp "
        f"renders (common random numbers, the step a fit uses; the mean over {len(seeds)} "
        f"seeds ({', '.join(str(s) for s in seeds)}) ± its standard error; "
        + "".join(_reference(r) for r in own)
        + "*half step*: the same differences at half the step). "
        "Correlations are per pixel and channel: AD against the first seed's differences, "
        "and the first two seeds' differences with each other. *met*: the sum within "
        f"{fmt(100 * data['sum_tolerance'])} % of the differences' plus {fmt(errors)} "
        "standard errors of their mean (the reference's own noise), and the correlation "
        "at least "
        f"{fmt(data['correlation_share_target'])} of the differences' own. *block error*: "
        f"over {block}×{block}-pixel blocks, the squared difference of the AD renders' "
        "mean (the seeds of *AD over seeds*) and the differences' mean, less what their noise "
        "accounts for, over the differences' squared block sums (0: AD and the differences "
        "agree block by block; not a target: an error in one block cannot offset another's "
        "as in the image sum).",
        table(["scene", "parameter", "step", "AD, point samples", "AD forward", "AD reverse",
               "AD over seeds", "differences", "half step", "AD / differences",
               "corr. point samples", "corr. AD", "corr. differences", "block error", "met"],
              body),
        f"**{data['met']} of {len(rows)}** rows meet the target; the image-summed AD "
        f"derivative is within the sum's bound in {len(within)} and the correlation target "
        f"is met in {len(correlated)}. *AD over seeds*: the forward sum's mean over seeds "
        f"{', '.join(str(s) for s in ad_seeds)} ± its standard error; of the rows whose "
        "sum misses "
        f"the bound, the mean is within it in {len(noise)}"
        + (f" ({', '.join(noise)}: one AD render's noise)" if noise else "")
        + ". Forward and "
        f"reverse mode differ by at most {fmt(worst['forward_reverse_relative'], 2)} "
        f"(relative, {_label(worst)}). The half step's differences agree with the "
        f"reference's within that bound in {len(rows) - len(unconverged)} rows"
        + (f" (not in {', '.join(unconverged)})" if unconverged else "")
        + f". In {len(noisy)} rows the differences' own sum is not "
        f"known to {fmt(100 * data['sum_tolerance'])} % (its standard error is larger): a "
        "translation's image sum is a small difference of the gains and losses on either "
        "side of what moves.",
    )
