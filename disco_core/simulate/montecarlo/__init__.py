"""An independent truth engine: volumetric Monte Carlo of the scene's material (DESIGN.md, "Ground
truth and honesty"; paper §3 Eq. 1, §3.2, §4).

The diffusion truth of :mod:`disco_core.simulate.material_field` shares the model's own assumption (a
dipole-type R_d). This package simulates the transport itself: heterogeneous sigma_a, sigma_s and a
Henyey-Greenstein phase function inside the closed mesh, a smooth dielectric boundary with exact Fresnel
and total internal reflection, single and multiple scattering, no diffusion approximation anywhere. It
imports nothing from ``disco_core.render`` and nothing from ``disco_core.optics`` (its Fresnel,
refraction and phase functions are its own), only the geometry, the scene's description of the
material and rig, and the neutral light/camera specs.

Modules, one idea each: :mod:`.optics` (Fresnel, Snell, HG), :mod:`.medium` (one colour's
coefficients, majorant, ratio tracking, patches, cracks), :mod:`.boundary` (mesh via Embree, analytic
slab, safe distance), :mod:`.walk` (delta tracking, boundary, roulette), :mod:`.sources` (photons that
enter), :mod:`.validate` (published values). ``docs/montecarlo.md`` documents the method.
"""
