"""dpadapt_jax: diffusion policy, DDIM with hooks, adaptation, projection, training, evaluation."""

# `envs` first: it sets the XLA CPU flag before JAX starts a backend and imports mujoco.mjx
# with its "Failed to import warp" line (printed when the optional warp extra is absent) kept
# out of the entry points' output.
import envs as _envs  # noqa: F401
