"""The Gaussian field: cameras, initialisation, the soft-splatting renderer, fitting, target maps and token layouts."""
