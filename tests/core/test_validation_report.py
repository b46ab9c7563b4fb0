"""The validation report's checks (docs/validation.md): thresholds applied as documented."""
import math

from disco_core.report.validation import SceneResult
from disco_core.report.validation_report import checks, denoised, scene_table


def _result(full, dip, noise, ratio=1.0, closure=(1.0, 1.0, 1.0), grid=0.0):
    m = {"spot_grid_contrast": grid}
    for l in ("uniform", "sky"):
        m[f"relight.{l}.rel_rmse"] = full
        m[f"relight.{l}.dipole.rel_rmse"] = dip
        m[f"relight.{l}.mean_ratio"] = ratio
        if noise is not None:
            m[f"relight.{l}.truth_noise"] = noise
    stats = {"closure": {"ratio": {c: {"median": v} for c, v in zip("rgb", closure)}}}
    return SceneResult("s", "held-out", "montecarlo", "default", m, {"seconds": 1, "peak_mb": 1}, {"seconds": 1}, stats)


def test_denoised_removes_the_truth_noise_in_quadrature():
    assert math.isclose(denoised(0.5, 0.3), 0.4)
    assert denoised(0.1, 0.2) == 0.0  # all of the error is the truth's noise
    assert denoised(0.1, None) is None


def test_checks_judge_the_dipole_ratio_without_the_truth_noise():
    # raw 0.25 / 0.35 = 0.71x fails; without the noise 0.15 / 0.304 = 0.49x passes
    ok = {what: passed for what, passed, _ in checks(_result(0.25, 0.35, 0.2))}
    assert all(ok.values()), ok
    # no noise figure (a diffusion truth): the raw ratio decides
    ok = {what: passed for what, passed, _ in checks(_result(0.25, 0.35, None))}
    assert not all(v for k, v in ok.items() if "dipole" in k)
    # brightness, closure and the spot grid fail outside their tolerances
    bad = checks(_result(0.1, 0.5, None, ratio=0.95, closure=(0.96, 1.0, 1.0), grid=0.05))
    failed = [what for what, passed, _ in bad if not passed]
    assert any("brightness" in w for w in failed) and any("closure" in w for w in failed)
    assert any("spot-grid" in w for w in failed)
    assert len(scene_table(_result(0.25, 0.35, 0.2))) == 4  # header, rule, two lights
