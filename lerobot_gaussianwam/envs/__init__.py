"""Environments: LIBERO set up offline and its perturbed variants for LIBERO-Plus."""

from .libero_setup import configure_libero_on_first_import

configure_libero_on_first_import()  # no side effect now: LIBERO is set up at its first import

from . import configs  # noqa: E402,F401  (registers --env.type=libero_perturbed)
