"""Optics: Fresnel transmittance, the dipole diffusion model with published materials, colour spaces."""
