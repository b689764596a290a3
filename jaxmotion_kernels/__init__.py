"""Pallas kernels for jaxmotion's collision hot loops."""
