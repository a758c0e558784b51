"""A level-1 policy (an actor) of one's own: ridge regression of the action chunk on the
observation history, fitted on a demonstration dataset when the factory is called.

    python -m benchmarks.sweep --policy benchmarks.examples.linear:factory \
        --methods dp,dp_adapt,dp_ap_posthoc,oracle --grippers G0,G1 --episodes 8

``factory(task, data=..., ridge=...)`` reads the dataset (default the shipped
``results/datasets/TASK_g0``), forms Diffusion Policy's training windows (`dpadapt_jax.data.
window_indices`: To observations in, H actions out), normalizes both to [-1, 1] with the
dataset's normalizer and solves the ridge problem in closed form. The result is a real, if
weak, baseline: one linear map from the last To observations to the next H actions. Its
parameters are a pytree of arrays (traced: the sweep compiles the rollout once) and the
normalizer travels inside them, since an actor is called on data units.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from dpadapt_jax import data as dd
from dpadapt_jax import interface
from dpadapt_jax import normalizer as nz

HORIZON, N_OBS, N_ACTION = 16, 2, 8  # the shipped policies' chunk shapes


def fit(dataset: dd.Dataset, ridge: float) -> tuple[dict, nz.PolicyNormalizer]:
    """(params, normalizer): W [To * Do + 1, H * Da] of the normalized windows."""
    norm = nz.fit_policy(dataset.obs, dataset.action)
    rows = dd.window_indices(dataset.episode_ends, HORIZON, N_OBS - 1, N_ACTION - 1)
    obs = np.asarray(nz.normalize(norm.obs, jnp.asarray(dataset.obs)))[rows[:, :N_OBS]]
    act = np.asarray(nz.normalize(norm.action, jnp.asarray(dataset.action)))[rows]
    x = np.concatenate([obs.reshape(len(rows), -1), np.ones((len(rows), 1))], axis=1)
    y = act.reshape(len(rows), -1)
    gram = x.T @ x + ridge * len(rows) * np.eye(x.shape[1])
    w = np.linalg.solve(gram.astype(np.float64), (x.T @ y).astype(np.float64))
    return {"w": jnp.asarray(w, jnp.float32), "normalizer": norm}, norm


def act(params, obs_history, key, context):
    """The chunk [H, Da] in data units of obs_history [To, Do] in data units."""
    norm = params["normalizer"]
    x = nz.normalize(norm.obs, obs_history).reshape(-1)
    y = jnp.concatenate([x, jnp.ones((1,), x.dtype)]) @ params["w"]
    chunk = nz.unnormalize(norm.action, jnp.clip(y.reshape(HORIZON, -1), -1.0, 1.0))
    return chunk.astype(jnp.float32)


def factory(task: str, data: str | None = None, ridge: str = "1e-3") -> interface.PolicyBundle:
    """The linear policy of ``task`` fitted on ``data`` (a dataset directory)."""
    path = Path(data) if data else Path("results") / "datasets" / f"{task}_g0"
    dataset = dd.load_dataset(path)
    if dataset.meta.get("task") != task:
        raise ValueError(
            f"data={str(path)!r} holds {dataset.meta.get('task')!r} demonstrations, not {task!r}"
        )
    lam = float(ridge)
    if not lam >= 0.0:
        raise ValueError(f"ridge={ridge!r} is out of range: allowed a number >= 0")
    params, norm = fit(dataset, lam)
    spec = interface.PolicySpec(
        obs_dim=dataset.obs_dim, horizon=HORIZON, n_obs_steps=N_OBS, n_action_steps=N_ACTION
    )
    label = f"{path.as_posix()}#{dataset.fingerprint[:12]},ridge={lam:g}"
    return interface.PolicyBundle(
        interface.ActPolicy(spec, act, name="linear"), params, norm, label
    )
