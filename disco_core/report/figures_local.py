"""The paper's Figure 8 (§7.1: building the filter kernels) and the synthetic laser spots it is drawn from.

:func:`figure8` draws three panels with a log luminance axis, as the paper does: the samples of one spot
over the 3D distance to the texel NEAREST to the peak (no clear structure: the sub-texel position of the
peak scatters them), over the distance to the SUB-PIXEL peak with the fitted ``m(d)`` (the fall-off of a
scattering material appears), and the dipole ``R_d(r)`` of a homogeneous material for shape comparison
(Jensen et al. 2001's marble by default; the paper uses "arbitrary parameters").

:func:`synthetic_spots` makes laser spots with a known truth, the way the virtual rig sees them: the
dipole of a material convolved with the Gaussian beam (1/e^2 radius ``beam_radius_mm``; the rig's
7-point beam rule has the same second moment), sampled on a flat texel grid of spacing 0.2-0.4 mm around
a peak at a random sub-texel position, times a multiplicative surface detail fixed to the texels
(lognormal), plus Gaussian noise. Departure: the surface is flat (``d`` is the planar distance), which is
what the fit sees anyway (it only uses ``d``). :func:`write_figure8_demo` writes
``docs/figures/figure8_synthetic.png`` (``python -m disco_core.report.figures_local``).

matplotlib with the Agg backend (selected inside the functions); files are written atomically.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..constants import ETA_DEFAULT
from ..model.kernels import falloff
from ..optics.color import RGB_TO_XYZ
from ..optics.dipole import Material, dipole_rd
from .figures import save_figure

DPI = 100
#: the demo figure's path, relative to the repository root
DEMO_PATH = Path("docs") / "figures" / "figure8_synthetic.png"
#: noise sigma (mm^-2, per channel) of the synthetic spots: marble's blurred dipole is ~15 sigma at 6 mm
SYNTH_NOISE = 2e-5
#: log-normal sigma of the synthetic surface detail (shared by the channels) and of its colour part
SYNTH_DETAIL_LOG = (0.15, 0.05)


def luminance(rgb) -> np.ndarray:
    """Y of linear RGB ``(..., 3)`` -> ``(...)`` (the paper plots "monochrome luminance values")."""
    return np.asarray(rgb, dtype=np.float64) @ RGB_TO_XYZ[1]


def blurred_dipole(r, material: Material | None = None, eta: float | None = None,
                   beam_radius_mm: float = 1.0, nodes: int = 64) -> np.ndarray:
    """The dipole ``R_d`` of ``material`` (default marble) convolved with a Gaussian beam of 1/e^2 radius
    ``beam_radius_mm``: ``r (n,)`` mm -> ``(n, 3)`` mm^-2 (Gauss-Legendre over the beam radius out to 3 beam
    radii, ``exp(-18)`` of the peak, and over the half circle)."""
    mat = material if material is not None else Material.named("marble")
    eta = mat.eta if eta is None else eta
    r = np.asarray(r, dtype=np.float64).reshape(-1)
    if beam_radius_mm <= 0:
        return dipole_rd(r[:, None], mat.sigma_s_prime, mat.sigma_a, eta)
    xs, ws = np.polynomial.legendre.leggauss(nodes)
    s = 1.5 * beam_radius_mm * (xs + 1.0)  # [0, 3w]
    s_w = 1.5 * beam_radius_mm * ws
    phi = 0.5 * np.pi * (xs + 1.0)  # [0, pi], doubled by symmetry
    p_w = 0.5 * np.pi * ws
    g = 2.0 / (np.pi * beam_radius_mm ** 2) * np.exp(-2.0 * s * s / beam_radius_mm ** 2)
    out = np.zeros((r.size, 3))
    for i0 in range(0, r.size, 64):
        rr = r[i0:i0 + 64, None, None]
        sj = s[None, :, None]
        rho = np.sqrt(np.maximum(rr * rr + sj * sj - 2.0 * rr * sj * np.cos(phi)[None, None, :], 0.0))
        R = dipole_rd(rho[..., None], mat.sigma_s_prime, mat.sigma_a, eta)  # (b, ns, nphi, 3)
        wgt = (2.0 * g * s * s_w)[:, None] * p_w[None, :]
        out[i0:i0 + 64] = np.einsum("bspc,sp->bc", R, wgt)
    return out


@dataclass(frozen=True, eq=False)
class SyntheticSpots:
    """Synthetic spots (padded to a common sample count; ``valid`` marks the real samples).

    ``d_peak, d_texel (S, n)`` mm to the sub-pixel peak and to the texel nearest to it; ``values (S, n, 3)``
    mm^-2 measured; ``truth (S, n, 3)`` the noiseless, detail-free fall-off at ``d_peak``; ``detail (S, n, 3)``
    the multiplicative surface detail; ``valid (S, n)``; ``noise (3,)`` sigma; ``spacing (S,)`` mm.
    """

    d_peak: np.ndarray
    d_texel: np.ndarray
    values: np.ndarray
    truth: np.ndarray
    detail: np.ndarray
    valid: np.ndarray
    noise: np.ndarray
    spacing: np.ndarray


def _tabulated(profile_r: np.ndarray, profile_v: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Log-linear interpolation of a positive tabulated profile ``(m,), (m, 3)`` at ``r (...)``."""
    lv = np.log(np.maximum(profile_v, 1e-300))
    out = np.stack([np.interp(r.ravel(), profile_r, lv[:, c]) for c in range(3)], -1)
    return np.exp(out).reshape(r.shape + (3,))


def synthetic_spots(n_spots: int, seed: int = 0, material: Material | None = None, eta: float | None = None,
                    beam_radius_mm: float = 1.0, radius_mm: float = 7.0, spacing_mm=(0.2, 0.4),
                    detail_log=SYNTH_DETAIL_LOG, noise=SYNTH_NOISE, max_samples: int | None = None,
                    near_mm: float = 1.5, profile=None) -> SyntheticSpots:
    """``n_spots`` synthetic laser spots (see the module docstring).

    Each spot: texel spacing uniform in ``spacing_mm``, the grid rotated at random, the peak at a random
    sub-texel position, every texel within ``radius_mm`` sampled — or, with ``max_samples``, a random subset: up
    to half of them within ``near_mm``, the others beyond. ``profile``: a callable ``r (n,) ->
    (n, 3)`` truth instead of the beam-blurred dipole of ``material`` (default marble). ``noise``: sigma
    (scalar or (3,)) mm^-2.
    """
    rng = np.random.default_rng(seed)
    if profile is None:
        pr = np.concatenate([np.linspace(0.0, 2.0, 81), np.linspace(2.05, radius_mm + 1.0, 60)])
        pv = blurred_dipole(pr, material, eta, beam_radius_mm)

        def profile(r):
            return _tabulated(pr, pv, np.asarray(r, dtype=np.float64))
    noise = np.broadcast_to(np.asarray(noise, dtype=np.float64), (3,)).copy()
    h = rng.uniform(spacing_mm[0], spacing_mm[1], n_spots)
    k = int(np.ceil(radius_mm / spacing_mm[0])) + 1
    ii, jj = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1), indexing="ij")
    grid = np.stack([ii.ravel(), jj.ravel()], 1).astype(np.float64)  # texel offsets in units of h
    rows_d, rows_t = [], []
    for s in range(n_spots):  # one spot at a time: spots differ in spacing (this is test data, not a hot path)
        f = rng.uniform(-0.5, 0.5, 2)  # peak offset from the nearest texel, in texels
        ang = rng.uniform(0, 2 * np.pi)
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        xy = (grid - f) @ rot.T * h[s]
        dp = np.hypot(xy[:, 0], xy[:, 1])
        dt = np.hypot(grid[:, 0], grid[:, 1]) * h[s]
        keep = np.flatnonzero(dp <= radius_mm)
        if max_samples is not None and keep.size > max_samples:
            near = keep[dp[keep] <= near_mm]
            far = keep[dp[keep] > near_mm]
            near = rng.choice(near, size=min(near.size, max_samples // 2), replace=False)
            n_far = min(max_samples - near.size, far.size)
            keep = np.concatenate([near, rng.choice(far, size=n_far, replace=False)])
        rows_d.append(dp[keep])
        rows_t.append(dt[keep])
    n = max(len(r) for r in rows_d) if rows_d else 0
    valid = np.zeros((n_spots, n), bool)
    d_peak = np.zeros((n_spots, n))
    d_tex = np.zeros((n_spots, n))
    for s, (a, b) in enumerate(zip(rows_d, rows_t)):
        valid[s, :a.size], d_peak[s, :a.size], d_tex[s, :a.size] = True, a, b
    truth = profile(d_peak.ravel()).reshape(n_spots, n, 3)
    g, c = detail_log
    detail = np.exp(rng.normal(0.0, g, (n_spots, n, 1)) + rng.normal(0.0, c, (n_spots, n, 3)))
    values = truth * detail + rng.normal(0.0, 1.0, (n_spots, n, 3)) * noise
    z = ~valid
    for a in (truth, detail, values):
        a[z] = 0.0
    return SyntheticSpots(d_peak, d_tex, values, truth, detail, valid, noise, h)


# ---------------------------------------------------------------------------------------------- figure


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure8(path: str | Path, d_texel, d_peak, values, params, material: Material | None = None,
            eta: float = ETA_DEFAULT, title: str | None = None, truth=None, xi=(3.0, 1.0)) -> Path:
    """Write the paper's Figure 8 for one spot as PNG.

    ``d_texel (n,)`` mm: distance of each sample to the texel nearest to the peak; ``d_peak (n,)`` mm: to the
    sub-pixel peak; ``values (n, 3)`` RGB (or ``(n,)`` luminance) mm^-2; ``params (8,)`` the fitted kernel
    (:mod:`disco_core.model.kernels` layout); ``material`` for the right panel (default marble, ``eta``);
    ``truth``: optional ``(r (m,), value (m, 3) or (m,))`` drawn dashed in the middle panel; ``xi``: the
    fit's split distances (drawn as dotted lines). Samples <= 0 cannot be drawn on the log axis; their
    count is written in the panel. Returns ``path``.
    """
    plt = _plt()
    dt = np.asarray(d_texel, dtype=np.float64).ravel()
    dp = np.asarray(d_peak, dtype=np.float64).ravel()
    v = np.asarray(values, dtype=np.float64)
    y = luminance(v) if v.ndim == 2 else v.ravel()
    p = np.asarray(params, dtype=np.float64).reshape(-1)
    pos = np.isfinite(y) & (y > 0)
    dmax = float(max(np.max(dp, initial=1.0), np.max(dt, initial=1.0)))
    r = np.linspace(0.0, dmax, 300)
    m = luminance(falloff(r, p))
    mat = material if material is not None else Material.named("marble")
    rd = luminance(dipole_rd(r[:, None], mat.sigma_s_prime, mat.sigma_a, eta))
    lo = 0.5 * float(np.min(y[pos])) if pos.any() else 1e-6
    hi = 2.0 * float(max(np.max(y[pos]) if pos.any() else 0.0, np.max(m, initial=0.0), lo))
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.0))
    kw = dict(s=6, alpha=0.5, lw=0, color="tab:blue")
    axes[0].scatter(dt[pos], y[pos], **kw)
    axes[0].set_title("distance to the nearest texel of the peak")
    axes[1].scatter(dp[pos], y[pos], label="samples", **kw)
    axes[1].plot(r, m, color="tab:red", lw=1.8, label=r"fit $m(d)=c_1e^{\alpha_1 d}+c_2e^{\alpha_2 d}$")
    if truth is not None:
        tr, tv = (np.asarray(a, dtype=np.float64) for a in truth)
        ty = luminance(tv) if tv.ndim == 2 else tv
        axes[1].plot(tr, ty, color="k", lw=1.2, ls="--", label="truth")
    for x in xi:
        axes[1].axvline(x, color="0.6", ls=":", lw=1.0)
    axes[1].set_title("distance to the sub-pixel peak")
    axes[1].legend(loc="upper right", fontsize=8)
    text = (rf"$\alpha_1$={p[0]:.3f}, $\alpha_2$={p[1]:.2f} mm$^{{-1}}$" + "\n"
            + f"{int(np.count_nonzero(~pos))} samples <= 0 not drawn")
    axes[1].text(0.03, 0.04, text, transform=axes[1].transAxes, fontsize=8)
    axes[2].plot(r, rd, color="tab:green", lw=1.8)
    axes[2].set_title(f"dipole $R_d(r)$, {mat.name} (Jensen et al. 2001)")
    for ax in axes[:2]:
        ax.set_ylim(lo, hi)
    for ax in axes:
        ax.set_yscale("log")
        ax.set_xlim(0.0, dmax)
        ax.set_xlabel("distance (mm)")
        ax.grid(True, which="major", alpha=0.3)
    axes[0].set_ylabel(r"luminance of $R_d$ (mm$^{-2}$)")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path, DPI)


def write_figure8_demo(path: str | Path = DEMO_PATH, seed: int = 3) -> dict:
    """Figure 8 from one synthetic marble spot (0.3 mm texels out to 7 mm, beam radius 1 mm).

    Returns ``{"path", "params", "max_rel_err_lum"}``: the written file, the fitted kernel and the largest
    relative error of the fitted luminance against the beam-blurred dipole for d in [0.5, 6] mm.
    """
    from ..process.local_fit import fit_local

    sp = synthetic_spots(1, seed=seed, spacing_mm=(0.3, 0.3), radius_mm=7.0)
    fit = fit_local(sp.d_peak, sp.values, sp.valid, noise=sp.noise)
    n = int(sp.valid[0].sum())
    r = np.linspace(0.0, 7.0, 141)
    tv = blurred_dipole(r)
    band = (r >= 0.5) & (r <= 6.0)
    m = luminance(falloff(r, fit.params[0]))
    err = float(np.max(np.abs(m[band] / luminance(tv[band]) - 1.0)))
    figure8(path, sp.d_texel[0, :n], sp.d_peak[0, :n], sp.values[0, :n], fit.params[0], truth=(r, tv),
            title=f"synthetic marble spot: beam-blurred dipole, {sp.spacing[0]:.2f} mm texels, x lognormal detail, "
                  f"+ noise; fit max |error| {100 * err:.0f} % on [0.5, 6] mm")
    return {"path": Path(path), "params": fit.params[0], "max_rel_err_lum": err}


if __name__ == "__main__":  # pragma: no cover - regenerates the shipped figure
    print(write_figure8_demo())
