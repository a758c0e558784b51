"""dpadapt_jax: diffusion policy, DDIM with hooks, adaptation, projection, training, evaluation."""
