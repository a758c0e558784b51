"""Shared test setup: CPU only, and `envs` imported first so its XLA CPU flag is in place."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import envs  # noqa: E402,F401  (sets XLA_FLAGS before JAX creates its backend)
