"""Environments: LIBERO set up offline and its perturbed variants for LIBERO-Plus."""

from .libero_setup import configure_libero

configure_libero()

from . import configs  # noqa: E402,F401  (registers --env.type=libero_perturbed)
