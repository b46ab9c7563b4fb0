"""Benchmark of §6.2's hole filling: the paper's explicit iteration against the direct sparse solve.

The problem is the demo scene (Spot cow, 2930 vertices, marble with veins, a painted patch and a
crack) with a realistic mask: for each turntable angle the vertices the projector reaches are the
lit columns, and a column is observed at the rows either camera sees at that angle (the rig of
``demo_scene.toml``; the underside is never lit and partly never seen). Ground truth is the scene's
material field at vertex pairs, ``F_true[r, k] = R_d(x_k, x_r)``; observations get 5 % log-normal
noise. Accuracy is the RMS of ``ln F - ln F_true`` over the filled entries (both sides floored at
``LOG_FLOOR_REL`` of the column peaks: nothing below it is measurable).

A second case isolates one large contiguous hole (:func:`contiguous_hole_rows`), where the explicit
iteration's slow convergence shows (the realistic mask leaves holes only a few edges wide after the
symmetric copies, so there 200 iterations come within ~2 % of the steady state).

``FULL_ITERATIONS`` are the explicit counts of ``disco bench holefill``, ``QUICK_ITERATIONS`` those of
``--quick`` (< 60 s with the figures). :func:`bench_with_column` also keeps one column of the direct
fill (:class:`ColumnCase`, the paper's Figure 4) for :mod:`disco_core.report.figures_holefill`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..constants import LOG_FLOOR_ABS, LOG_FLOOR_REL
from .holefill import FillOptions, FillResult, fill_holes

#: iteration counts of the explicit solver in the full benchmark and in ``--quick`` (< 60 s in all)
FULL_ITERATIONS = (50, 200, 1000)
QUICK_ITERATIONS = (20, 100, 400)


def truth_matrix(field, vertices, block: int = 256) -> np.ndarray:
    """``(N, N, 3) float64`` with ``[r, k] = R_d(x_k, x_r)`` (light in at k, out at r), in row blocks."""
    v = np.asarray(vertices, float)
    pk = field.params(v)
    out = np.empty((len(v), len(v), 3))
    for i0 in range(0, len(v), block):
        rows = slice(i0, min(i0 + block, len(v)))
        # rd_cross(xi, xo)[i, o]: in = all vertices, out = this block of rows
        out[rows] = field.rd_cross(v, v[rows], pk, pk.take(np.arange(len(v))[rows])).transpose(1, 0, 2)
    return out


def demo_problem(noise: float = 0.05, seed: int = 0):
    """The demo scene's mesh, true F, noisy observed F, ``observed`` and ``lit`` (see the docstring)."""
    from ..geometry.frames import rot_z
    from ..geometry.raycast import visible_from
    from ..simulate.scene import default_scene_path, load_scene

    sc = load_scene(default_scene_path())
    mesh = sc.mesh
    V, Nv, N = mesh.vertices, mesh.vertex_normals, mesh.n_vertices
    observed = np.zeros((N, N), bool)
    lit = np.zeros(N, bool)
    for deg in sc.turntable_deg:  # lab-fixed devices seen from the turntable frame
        Rw = rot_z(-np.radians(deg))
        lv = visible_from(mesh, V, Rw @ sc.projector_position, Nv)
        lit |= lv
        for cam in sc.cameras:
            observed |= np.outer(visible_from(mesh, V, Rw @ cam.position, Nv), lv)
    F_true = truth_matrix(sc.material, V)
    rng = np.random.default_rng(seed)
    F_obs = np.where(observed[..., None], F_true * np.exp(rng.normal(0.0, noise, F_true.shape)), 0.0)
    return mesh, F_true, F_obs.astype(np.float32), observed, lit


def log_rmse(F, F_true, mask, rel: float = LOG_FLOOR_REL) -> float:
    """RMS of ``ln F - ln F_true`` over ``mask (N, N)``, both floored at ``rel`` of the true peaks."""
    if not np.any(mask):
        return 0.0
    peak = F_true.max(axis=2).max(axis=0)
    r, k = np.nonzero(mask)
    fl = np.maximum(LOG_FLOOR_ABS, rel * np.sqrt(peak[r] * peak[k]))[:, None]
    d = np.log(np.maximum(np.asarray(F[r, k], float), fl)) - np.log(np.maximum(F_true[r, k], fl))
    return float(np.sqrt(np.mean(d ** 2)))


def column_mean_baseline(F_obs, observed) -> np.ndarray:
    """Naive fill: every missing entry of a column gets the column's mean log value (after the free
    symmetric copies); columns with no data get the global mean."""
    obs = observed
    Fs = np.where(obs[..., None], F_obs, F_obs.transpose(1, 0, 2)).astype(np.float64)
    known = obs | obs.T
    peak = np.where(known, Fs.max(axis=2), 0.0).max(axis=0)
    L = np.log(np.maximum(Fs, np.maximum(LOG_FLOOR_ABS, LOG_FLOOR_REL * peak)[None, :, None]))
    cnt = known.sum(axis=0)
    mean = np.einsum("rk,rkc->kc", known.astype(float), L) / np.maximum(cnt, 1)[:, None]
    glob = L[known].mean(axis=0) if known.any() else np.zeros(3)
    mean = np.where((cnt > 0)[:, None], mean, glob)
    return np.where(known[..., None], Fs, np.exp(mean)[None])


def contiguous_hole_rows(iterations=(50, 200, 1000), n_columns: int = 48) -> list[dict]:
    """The machine notes' case: ``n_columns`` columns lit on the cow's back, all rows of the lower
    45 % of the body unseen (one contiguous hole, ~1300 vertices), filled column by column in log
    space from the noise-free truth: the explicit iteration against the direct solve."""
    from ..simulate.scene import default_scene_path, load_scene
    from .filtering import FilterGraph, explicit_fill, solve_dirichlet

    sc = load_scene(default_scene_path())
    mesh = sc.mesh
    z = mesh.vertices[:, 2]
    cols = np.flatnonzero(z > np.quantile(z, 0.9))[::6][:n_columns]
    F_true = sc.material.rd_cross(mesh.vertices[cols], mesh.vertices).transpose(1, 0, 2)
    unknown = np.repeat((z < np.quantile(z, 0.45))[:, None], len(cols), axis=1)
    L_true = np.log(np.maximum(F_true, LOG_FLOOR_REL * F_true.max(axis=(0, 2))[None, :, None]))
    g = FilterGraph.from_mesh(mesh)
    err = lambda X: float(np.sqrt(np.mean((X - L_true)[unknown] ** 2)))
    start = lambda: np.where(unknown[..., None], 0.0, L_true)
    known = ~unknown[..., None]
    mean = (L_true * known).sum(axis=0) / known.sum(axis=0)
    rows = [{"case": "contiguous_hole", "solver": "column_mean", "iterations": 0, "seconds": 0.0,
             "log_rmse_filled": err(np.where(known, L_true, mean[None]))}]
    for its in iterations:
        X = start()
        t = time.perf_counter()
        explicit_fill(g, X, unknown, iterations=int(its), alpha=0.9)
        rows.append({"case": "contiguous_hole", "solver": "explicit", "iterations": int(its),
                     "seconds": time.perf_counter() - t, "log_rmse_filled": err(X)})
    X = start()
    t = time.perf_counter()
    solve_dirichlet(g, X, unknown)
    rows.append({"case": "contiguous_hole", "solver": "direct", "iterations": 0,
                 "seconds": time.perf_counter() - t, "log_rmse_filled": err(X)})
    for r in rows:
        r.update({"log_rmse_columns": r["log_rmse_filled"], "log_rmse_never_lit": "-"})
    return rows


def bench_holefill(iterations=FULL_ITERATIONS, problem=None, contiguous: bool = True,
                   on_result: Callable[[str, int, FillResult], None] | None = None) -> list[dict]:
    """Rows ``{case, solver, iterations, seconds, log_rmse_filled, log_rmse_columns,
    log_rmse_never_lit}``: on :func:`demo_problem` (or ``problem = (mesh, F_true, F_obs, observed,
    lit)``) the column-mean baseline, :func:`fill_holes` with the explicit iteration at each count of
    ``iterations`` and with the direct solve; then (``contiguous``) :func:`contiguous_hole_rows`.
    ``on_result(solver, iterations, result)`` sees each :class:`FillResult` (e.g. to keep a column)."""
    mesh, F_true, F_obs, observed, lit = problem if problem is not None else demo_problem()
    known = observed | observed.T
    lit_eff = observed.any(axis=0)
    never = ~lit_eff[:, None] & ~lit_eff[None, :]
    filled = ~known

    def row(name, its, sec, F):
        return {"case": "realistic", "solver": name, "iterations": its, "seconds": sec,
                "log_rmse_filled": log_rmse(F, F_true, filled),
                "log_rmse_columns": log_rmse(F, F_true, filled & ~never),
                "log_rmse_never_lit": log_rmse(F, F_true, never)}

    t = time.perf_counter()
    base = column_mean_baseline(F_obs, observed)
    rows = [row("column_mean", 0, time.perf_counter() - t, base)]
    del base
    for its in iterations:
        t = time.perf_counter()
        res = fill_holes(F_obs, observed, lit, mesh, options=FillOptions(solver="explicit", iterations=int(its),
                                                                         tolerance=0.0))
        rows.append(row("explicit", int(its), time.perf_counter() - t, res.F))
        if on_result is not None:
            on_result("explicit", int(its), res)
        del res
    t = time.perf_counter()
    res = fill_holes(F_obs, observed, lit, mesh, options=FillOptions(solver="direct"))
    rows.append(row("direct", 0, time.perf_counter() - t, res.F))
    if on_result is not None:
        on_result("direct", 0, res)
    del res
    if contiguous:
        rows += contiguous_hole_rows(iterations)
    return rows


# ------------------------------------------------------------------------------ one column (Figure 4)

@dataclass
class ColumnCase:
    """One column ``k`` of F on the demo problem (the paper's Figure 4): ``before (N, 3)`` the
    observations (0 where missing), ``missing (N,) bool`` rows not observed in column k, ``after``
    the filled column, ``truth`` the material field's ``R_d(x_k, x_r)``; all mm^-2."""

    mesh: object
    k: int
    before: np.ndarray
    missing: np.ndarray
    after: np.ndarray
    truth: np.ndarray
    solver: str = "direct"


def pick_column(mesh, observed, lit) -> int:
    """A lit column with a large hole on the side its light point faces: the most missing rows whose
    normals are within 60 degrees of the light point's (the column camera of the figure looks along
    that normal), among columns missing 20-60 % of their rows."""
    n = mesh.vertex_normals
    miss = ~observed
    frac = miss.mean(axis=0)
    facing = (n @ n.T) > 0.5  # [r, k]: row r faces the way vertex k does
    score = np.where(lit & (frac > 0.2) & (frac < 0.6), (miss & facing).sum(axis=0), -1)
    return int(np.argmax(score))


def column_case(problem, result: FillResult, k: int | None = None, solver: str = "direct") -> ColumnCase:
    """The :class:`ColumnCase` of ``result`` on ``problem = (mesh, F_true, F_obs, observed, lit)``."""
    mesh, F_true, F_obs, observed, lit = problem
    k = pick_column(mesh, observed, lit) if k is None else int(k)
    obs = observed[:, k]
    return ColumnCase(mesh, k, np.where(obs[:, None], np.asarray(F_obs[:, k], float), 0.0), ~obs,
                      np.asarray(result.F[:, k], float), np.asarray(F_true[:, k], float), solver)


def bench_with_column(quick: bool = False) -> tuple[list[dict], ColumnCase]:
    """:func:`bench_holefill` on the demo problem (``QUICK_ITERATIONS`` or ``FULL_ITERATIONS``) and the
    :class:`ColumnCase` of its direct fill: everything :func:`~disco_core.report.figures_holefill.
    write_holefill_figures` draws."""
    problem = demo_problem()
    keep: dict = {}

    def grab(solver, its, res):
        if solver == "direct":
            keep["case"] = column_case(problem, res)

    rows = bench_holefill(QUICK_ITERATIONS if quick else FULL_ITERATIONS, problem=problem, on_result=grab)
    return rows, keep["case"]
