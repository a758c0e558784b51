"""Training of the diffusion policy (DDPM eps-MSE) and of the BC baseline (MSE), with resume.

One jitted step (``train_step``) samples a batch of windows on device, takes an AdamW step
on a warm-up + cosine schedule and updates the EMA weights; ``train_steps`` scans n of them
in one call. Every random draw of step s is a
function of (seed, s) only (``fold_in``), so a run killed after its checkpoint at step s and
restarted gives bit-identical weights to an uninterrupted run.

``train`` runs the loop: a tqdm bar, ``log.jsonl`` (one JSON object per line, each written
with a single append; on resume the lines after the restored step are dropped), checkpoints
every ``checkpoint_every`` steps and at the end (see ``dpadapt_jax.checkpoint``).
"""

from __future__ import annotations

import functools
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from tqdm import tqdm

from dpadapt_jax import checkpoint, sharding
from dpadapt_jax import normalizer as nz
from dpadapt_jax.bc import bc_loss
from dpadapt_jax.config import PolicyConfig, TrainConfig
from dpadapt_jax.data import Dataset, load_dataset, window_indices
from dpadapt_jax.diffusion import cosine_schedule, ddpm_loss
from dpadapt_jax.files import append_json_line, portable_path, write_atomic
from dpadapt_jax.policy import (
    grasp_params,
    init_params,
    make_model,
    network_params,
    observation_condition,
)
from envs.checks import check_range
from envs.tasks.layout import ObsLayout

LOG_FILE = "log.jsonl"


@struct.dataclass
class TrainState:
    """step: int32 [] (updates done); params, ema_params: network pytrees; opt_state: AdamW."""

    step: jax.Array
    params: Any
    ema_params: Any
    opt_state: Any


@struct.dataclass
class TrainData:
    """Normalized obs [N, Do], normalized action [N, Da], window step indices int32 [W, H];
    for a point-cloud policy the clouds [N, n_points, point_dim] and ok [N, n_points] of every step
    (rendered from the dataset's states), else None."""

    obs: jax.Array
    action: jax.Array
    windows: jax.Array
    clouds: jax.Array | None = None
    cloud_ok: jax.Array | None = None
    # [Do]: the standard deviation of the observation noise per entry, in normalized units
    # (`TrainConfig.tilt_noise_deg` on the tilt entries, 0 elsewhere); None: no noise.
    obs_noise: jax.Array | None = None


def learning_rate_schedule(config: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 to ``learning_rate``, then cosine decay to 0 at ``total_steps``."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.learning_rate,
        warmup_steps=config.warmup_steps,
        decay_steps=config.total_steps,
        end_value=0.0,
    )


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    return optax.adamw(
        learning_rate_schedule(config),
        b1=config.adam_b1,
        b2=config.adam_b2,
        eps=config.adam_eps,
        weight_decay=config.weight_decay,
    )


def ema_decay(config: TrainConfig, update: jax.Array) -> jax.Array:
    """EMA decay at 0-based update n: min(1 - (1 + n) ** -power, max_decay) (0 at n = 0)."""
    decay = 1.0 - (1.0 + update.astype(jnp.float32)) ** (-config.ema_power)
    return jnp.clip(decay, 0.0, config.ema_max_decay)


def _keys(config: TrainConfig) -> tuple[jax.Array, jax.Array]:
    """(init key, train key): fixed functions of the seed."""
    init_key, train_key = jax.random.split(jax.random.key(config.seed))
    return init_key, train_key


def make_train_state(policy_config: PolicyConfig, train_config: TrainConfig) -> TrainState:
    """Step 0: freshly initialized params (from the seed, `init_params`), EMA = params, fresh
    AdamW state. Traceable (``jax.eval_shape`` of it gives a checkpoint's target)."""
    return _step_zero(train_config, init_params(policy_config, _keys(train_config)[0]))


@functools.partial(jax.jit, static_argnums=0)
def _step_zero(train_config: TrainConfig, params: Any) -> TrainState:
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        # EMA a copy (its own buffers), so the step may donate both params and ema_params.
        ema_params=jax.tree.map(jnp.copy, params),
        opt_state=make_optimizer(train_config).init(params),
    )


def tilt_noise_scale(
    normalizer: nz.PolicyNormalizer, rot6_start: int, tilt_noise_deg: float
) -> np.ndarray | None:
    """[Do] standard deviations, in normalized units, of `TrainConfig.tilt_noise_deg` on the
    tool rotation's tilt entries (R[2, 0] and R[2, 1]: indices ``rot6_start`` + 2 and + 5), 0
    elsewhere; None when the noise is off. A dimension the normalizer holds constant gets none
    (it normalizes to 0 whatever it is)."""
    if tilt_noise_deg == 0.0:
        return None
    low, high = np.asarray(normalizer.obs.low), np.asarray(normalizer.obs.high)
    scale = np.zeros(low.shape, np.float32)
    sigma = np.sin(np.radians(tilt_noise_deg))
    for i in (rot6_start + 2, rot6_start + 5):
        span = float(high[i] - low[i])
        scale[i] = 2.0 * sigma / span if span > 0 else 0.0
    return scale


def make_train_data(
    policy_config: PolicyConfig,
    dataset: Dataset,
    normalizer: nz.PolicyNormalizer,
    clouds: Any = None,
    cloud_ok: Any = None,
    obs_noise: np.ndarray | None = None,
) -> TrainData:
    """Normalize the whole dataset once and precompute the windows (numpy), as device arrays
    (with a point-cloud policy's ``clouds`` and ``cloud_ok`` of every step, and the
    observation noise's scale, `tilt_noise_scale`)."""
    if (policy_config.vision is not None) != (clouds is not None):
        raise ValueError("clouds go with a point-cloud policy (policy_config.vision), only")
    windows = window_indices(
        dataset.episode_ends,
        policy_config.horizon,
        pad_before=policy_config.n_obs_steps - 1,
        pad_after=policy_config.n_action_steps - 1,
    )
    return TrainData(
        obs=nz.normalize(normalizer.obs, jnp.asarray(dataset.obs)),
        action=nz.normalize(normalizer.action, jnp.asarray(dataset.action)),
        windows=jnp.asarray(windows),
        clouds=None if clouds is None else jnp.asarray(clouds, jnp.float32),
        cloud_ok=None if cloud_ok is None else jnp.asarray(cloud_ok, bool),
        obs_noise=None if obs_noise is None else jnp.asarray(obs_noise, jnp.float32),
    )


def sample_batch(
    policy_config: PolicyConfig, data: TrainData, key: jax.Array, batch_size: int
) -> tuple[tuple[Any, Any, Any], jax.Array]:
    """B windows drawn uniformly with replacement -> ((obs [B, To, Do], clouds [B, To, N, C],
    ok [B, To, N]), action [B, H, Da]); the clouds are None for a state policy."""
    rows = jax.random.randint(key, (batch_size,), 0, data.windows.shape[0])
    steps = data.windows[rows]
    frames = steps[:, : policy_config.n_obs_steps]
    if data.clouds is None:
        inputs = (data.obs[frames], None, None)
    else:
        inputs = (data.obs[frames], data.clouds[frames], data.cloud_ok[frames])
    return inputs, data.action[steps]


def loss_fn(
    policy_config: PolicyConfig,
    params: Any,
    inputs: tuple[Any, Any, Any],
    action: jax.Array,
    key: jax.Array,
) -> jax.Array:
    """Diffusion: eps-MSE at uniform timesteps; BC: chunk MSE. Scalar float32.

    ``inputs`` is `sample_batch`'s (obs, clouds, ok): the condition is made inside, so a
    point-cloud policy's encoder trains with the network."""
    model = make_model(policy_config)
    obs_cond = observation_condition(policy_config, params, *inputs)
    params = network_params(policy_config, params)
    if policy_config.kind == "bc":
        return bc_loss(lambda c: model.apply(params, c), obs_cond, action)
    schedule = cosine_schedule(policy_config.num_train_timesteps)
    return ddpm_loss(lambda x, t: model.apply(params, x, t, obs_cond), schedule, action, key)


@functools.partial(
    jax.jit, static_argnames=("policy_config", "train_config", "mesh"), donate_argnames="state"
)
def train_step(
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    state: TrainState,
    data: TrainData,
    mesh: Mesh | None = None,
) -> tuple[TrainState, jax.Array]:
    """One update: batch and noise from fold_in(train key, state.step). Returns (state, loss).

    With a ``mesh`` (`dpadapt_jax.sharding.batch_mesh`) the batch is split over its devices
    (data parallel; the state is replicated and XLA all-reduces the gradients).
    """
    key = jax.random.fold_in(_keys(train_config)[1], state.step)
    key_batch, key_loss = jax.random.split(key)
    inputs, action = sample_batch(policy_config, data, key_batch, train_config.batch_size)
    if data.obs_noise is not None:  # one draw per sample, the same over its window
        obs = inputs[0]
        draw = jax.random.normal(jax.random.fold_in(key, 2), (obs.shape[0], 1, obs.shape[2]))
        inputs = (obs + data.obs_noise * draw, *inputs[1:])
    if mesh is not None:
        split = NamedSharding(mesh, PartitionSpec(sharding.AXIS))
        inputs, action = jax.lax.with_sharding_constraint((inputs, action), split)
    loss, grads = jax.value_and_grad(functools.partial(loss_fn, policy_config))(
        state.params, inputs, action, key_loss
    )
    optimizer = make_optimizer(train_config)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    decay = ema_decay(train_config, state.step)
    ema = jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_params, params)
    if grasp_params(policy_config, state.params) is not None:
        # The grasp map's GG-CNN is trained on its own (benchmarks.train_ggcnn) and frozen
        # here: put back exactly (AdamW's decoupled weight decay would shrink it).
        params = {**params, "grasp": state.params["grasp"]}
        ema = {**ema, "grasp": state.ema_params["grasp"]}
    new_state = TrainState(step=state.step + 1, params=params, ema_params=ema, opt_state=opt_state)
    return new_state, loss


@functools.partial(
    jax.jit, static_argnames=("policy_config", "train_config", "n", "mesh"), donate_argnames="state"
)
def train_steps(
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    state: TrainState,
    data: TrainData,
    n: int,
    mesh: Mesh | None = None,
) -> tuple[TrainState, jax.Array]:
    """``n`` consecutive `train_step`s in one compiled ``lax.scan``: (state, losses [n]).

    The same updates as n calls of `train_step` (each step's draws depend on (seed, step)
    only); one call per log interval removes the per-step dispatch that bounded small
    networks at ~85 steps/s on an H200.
    """

    def body(s, _):
        return train_step.__wrapped__(policy_config, train_config, s, data, mesh)

    return jax.lax.scan(body, state, None, length=n)


def _truncate_log(path: Path, last_step: int) -> None:
    """Keep the complete lines with step <= last_step (atomic rewrite)."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= last_step:
                kept.append(line + "\n")
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a torn last line from a killed run
    write_atomic(path, "".join(kept))


def read_log(out_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of ``out_dir/log.jsonl`` (empty if absent)."""
    path = Path(out_dir) / LOG_FILE
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _with_grasp(state: TrainState, grasp: Any) -> TrainState:
    # Two copies: the training step donates its state, and one buffer may not be donated twice.
    params = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), grasp)
    ema = jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), grasp)
    return state.replace(
        params={**state.params, "grasp": params}, ema_params={**state.ema_params, "grasp": ema}
    )


def _same_tree(a: Any, b: Any) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    same_structure = jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    return same_structure and all(
        np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(la, lb, strict=True)
    )


def render_dataset(
    policy_config: PolicyConfig,
    dataset: Dataset,
    seed: int = 0,
    progress: bool = False,
    grasp: Any = None,
) -> tuple[Any, Any]:
    """The clouds [N, n_points, point_dim] and ok [N, n_points] of every step of ``dataset``,
    rendered from its states in the scene it was collected in (its task, robot, gripper and
    task config, as ``meta.json`` records them) with ``policy_config.vision``'s camera (and,
    with a grasp map, its GG-CNN weights ``grasp``)."""
    from dpadapt_jax.vision import dataset_clouds, dataset_scene

    env = dataset_scene(dataset.meta)
    nq = env.mj_models[0].nq
    if dataset.qpos.shape[1] != nq:
        raise ValueError(f"the dataset's qpos has {dataset.qpos.shape[1]} entries, its scene {nq}")
    d = jax.tree_util.tree_map(lambda x: x[0], env.init_data)
    return dataset_clouds(
        policy_config.vision,
        env.model_at(0),
        d,
        dataset.qpos,
        seed=seed,
        progress=progress,
        grasp_params=grasp,
    )


def train(
    policy_config: PolicyConfig,
    train_config: TrainConfig,
    dataset_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    steps: int | None = None,
    progress: bool = True,
    devices: int = 1,
    grasp: Any = None,
    meta_defaults: dict | None = None,
) -> TrainState:
    """Train until ``steps`` updates (default ``total_steps``), resuming from ``out_dir``.

    ``dataset_dir`` is a dataset directory or a zarr replay buffer (`dpadapt_jax.data`; a
    store without meta takes ``meta_defaults``).

    Everything is validated before anything is compiled or written: the dataset, its
    dimensions against ``policy_config``, ``steps`` <= ``total_steps``, and (when ``out_dir``
    has checkpoints) the stored configs and dataset fingerprint; any problem is a ValueError.
    ``devices`` > 1 splits each batch over that many devices (``batch_size`` must divide).
    Returns the final TrainState (the restored one if ``out_dir`` already reached ``steps``).
    A policy with a grasp map needs ``grasp``, its trained GG-CNN's weights
    (`dpadapt_jax.ggcnn.load`): they go into ``params["grasp"]`` and stay frozen; a run
    resumed with other weights than it started with is refused.
    """
    steps = train_config.total_steps if steps is None else steps
    total = train_config.total_steps
    check_range("steps", steps, 1, total, integer=True, rule="at most total_steps")
    mesh = sharding.batch_mesh(devices) if devices != 1 else None
    if mesh is not None and train_config.batch_size % mesh.size:
        raise ValueError(
            f"batch_size={train_config.batch_size} does not divide over devices={devices}"
        )
    dataset = load_dataset(dataset_dir, meta_defaults)
    for name, have in (("obs_dim", dataset.obs_dim), ("action_dim", dataset.action_dim)):
        if getattr(policy_config, name) != have:
            raise ValueError(
                f"policy_config.{name}={getattr(policy_config, name)} but the dataset has {have}"
            )
    has_map = policy_config.vision is not None and policy_config.vision.grasp_map is not None
    if has_map != (grasp is not None):
        raise ValueError(
            "a policy with a grasp map needs its GG-CNN's weights (grasp), and only such a one"
        )
    if policy_config.vision is not None and not dataset.has_states:
        raise ValueError(
            f"dataset {portable_path(dataset_dir)} has no states.npz: a point-cloud policy "
            "renders its clouds from the states of every step (collect the dataset again "
            "with benchmarks.collect, which records them)"
        )
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out_dir {str(out_dir)!r} exists and is not a directory")
    dataset_info = {
        "sha256": dataset.fingerprint,
        "path": portable_path(dataset_dir),
        **{k: dataset.meta[k] for k in ("task", "robot", "gripper", "seed", "control_hz")},
    }
    resume_step = checkpoint.latest_step(out_dir)
    if resume_step is None:
        normalizer = nz.fit_policy(dataset.obs, dataset.action)
        state = make_train_state(policy_config, train_config)
        if has_map:
            state = _with_grasp(state, grasp)
    else:  # restore checks the stored configs before it reads any array
        target = jax.eval_shape(functools.partial(make_train_state, policy_config, train_config))
        state, normalizer, meta = checkpoint.restore(
            out_dir, target, policy_config, train_config, resume_step
        )
        if meta["dataset"]["sha256"] != dataset.fingerprint:
            raise ValueError(
                f"{out_dir} was trained on dataset {meta['dataset']['path']} "
                f"(sha256 {meta['dataset']['sha256'][:12]}), not on {dataset_dir}"
            )
        if has_map and not _same_tree(state.params["grasp"], grasp):
            raise ValueError(f"{out_dir} was trained with other GG-CNN weights than these")
    # Restored arrays come back committed to a device, fresh ones not; commit both alike so
    # that a resumed run reuses the compiled step instead of compiling it again.
    placement = jax.local_devices()[0] if mesh is None else NamedSharding(mesh, PartitionSpec())
    state = jax.device_put(state, placement)
    clouds = cloud_ok = None
    if policy_config.vision is not None:
        clouds, cloud_ok = render_dataset(
            policy_config, dataset, train_config.seed, progress, state.params.get("grasp")
        )
    rot6 = dataset.meta.get("obs_layout", {}).get("flange_rot6", [ObsLayout().flange_rot6])[0]
    noise = tilt_noise_scale(normalizer, int(rot6), train_config.tilt_noise_deg)
    data = make_train_data(policy_config, dataset, normalizer, clouds, cloud_ok, noise)
    data = jax.device_put(data, placement)
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / LOG_FILE
    start = int(state.step)
    _truncate_log(log_path, start)
    lr_at = learning_rate_schedule(train_config)

    t_last = time.perf_counter()
    done, pending = start, []
    with tqdm(total=steps, initial=min(start, steps), disable=not progress, unit="step") as bar:
        while done < steps:
            # Up to the next log line, checkpoint or the end: one compiled scan per interval.
            n = min(
                train_config.log_every - done % train_config.log_every,
                train_config.checkpoint_every - done % train_config.checkpoint_every,
                steps - done,
            )
            state, losses = train_steps(policy_config, train_config, state, data, n, mesh)
            pending.append(losses)
            done += n
            if done % train_config.log_every == 0 or done == steps:
                losses = jnp.concatenate(pending)
                mean_loss = float(jnp.mean(losses))
                now = time.perf_counter()
                append_json_line(
                    log_path,
                    {
                        "step": done,
                        "loss": mean_loss,
                        "lr": float(lr_at(done - 1)),
                        "ema_decay": float(ema_decay(train_config, jnp.asarray(done - 1))),
                        "steps_per_s": losses.shape[0] / (now - t_last),
                    },
                )
                bar.set_postfix(loss=f"{mean_loss:.4g}")
                t_last, pending = now, []
            if done % train_config.checkpoint_every == 0 or done == steps:
                checkpoint.save(
                    out_dir, state, policy_config, train_config, normalizer, dataset_info
                )
            bar.update(n)
    return state
