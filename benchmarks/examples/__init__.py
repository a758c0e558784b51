"""Policies of one's own behind the benchmark's interface (`dpadapt_jax.interface`): what
``python -m benchmarks.sweep --policy MODULE:FACTORY`` loads. Copy one to start yours."""
