"""Physics backends: MJX's JAX implementation (the default) and MJX-Warp.

A task steps its scenes with one of two implementations of MuJoCo inside the same compiled
program (`Task` takes ``backend=``):

- ``jax``: MJX's pure-JAX pipeline (`mjx.put_model(m)`): every array of the physics state is
  per episode, so batching is plain ``vmap``. It runs everywhere (CPU, GPU, TPU) and is what
  the tests and CI use.
- ``warp``: MuJoCo Warp through MJX (`mjx.put_model(m, impl="warp")`), which runs the step as
  Warp kernels called from JAX. It needs the optional ``warp-lang`` package (the ``warp``
  extra of this project: ``pip install -e ".[warp]"``). Its data differs from the JAX one in
  two ways that the tasks must respect:

  * **one contact pool for the whole batch.** Under ``vmap`` the constraint rows
    (``efc__*``, ``[njmax]`` a world) are per world, but the contacts (``contact__*``) are one
    array of ``naconmax`` rows shared by every world of the batch, tagged by
    ``contact__worldid``. The pool is therefore sized for the batch at reset
    (`batch_size`: the size of the episodes' ``vmap`` axis, `EPISODE_AXIS`), a per-world
    contact force is read through the world's own constraint rows (`contact_forces`), and
    data are merged with `mjx.Data.where` (which leaves the pool alone), never a
    ``tree_map`` of ``jnp.where``.
  * **fixed capacities.** ``naconmax`` and ``njmax`` are allocated up front; MuJoCo Warp
    drops what does not fit. `overflow` reports it, and the tasks end such an episode as a
    simulation error (the outcome ``sim_error``), so a too-small capacity shows up in every
    table instead of silently changing the physics.

The capacities come from the counts of `benchmarks.perf.contacts` (`WarpSizes`).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

BACKENDS = ("jax", "warp")
EPISODE_AXIS = "episodes"  # the vmap axis name of `envs.batching.batched`

_CONTACT_ROWS = np.asarray(
    [
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
        int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
    ]
)


def check_backend(backend: object) -> str:
    """``backend`` if it is a known backend, else a ValueError naming the allowed ones."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is unknown: allowed {', '.join(BACKENDS)}")
    return str(backend)


@functools.cache
def warp_available() -> bool:
    """Whether MJX can run its Warp implementation here (``warp-lang`` importable)."""
    try:
        import warp  # noqa: F401
    except ImportError:
        return False
    from mujoco.mjx import warp as mjx_warp

    return bool(mjx_warp.WARP_INSTALLED)


def require_warp() -> None:
    """A RuntimeError with the install command unless the Warp backend can run; else Warp is
    told to keep quiet (no line per kernel module it loads)."""
    if not warp_available():
        raise RuntimeError(
            "backend='warp' needs the warp-lang package (MJX's Warp implementation): "
            'pip install -e ".[warp]"  (warp-lang 1.18.0, the mujoco-mjx[warp] pin)'
        )
    import warp

    warp.config.quiet = True
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)


def batch_size() -> int:
    """The size of the episodes' vmap axis (`EPISODE_AXIS`) at trace time; 1 outside it."""
    try:
        return int(jax.lax.axis_size(EPISODE_AXIS))
    except NameError:
        return 1


@dataclasses.dataclass(frozen=True)
class WarpSizes:
    """MuJoCo Warp's capacities for one world of a task scene.

    contacts: contact rows a world may use (``naconmax`` = contacts x worlds);
    rows: constraint rows a world may use (``njmax``). The defaults are 1.5 times the most
    that `benchmarks.perf.contacts` counted in any phase of the pick-and-place expert on
    Franka G0-G5 (14 contacts, 43 rows: `results/perf/contacts_cpu.json`), rounded up; they
    also hold push and the Kuka's pick-and-place (12 and 37). A task may set its own
    (`Task.warp_sizes_default`: pour's are 24 and 74, for the Kuka's 16 and 49).
    """

    contacts: int = 21
    rows: int = 65

    def __post_init__(self):
        for name in ("contacts", "rows"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}={value!r}: allowed integers >= 1")


def quiet_solver_limits(model: mjx.Model) -> mjx.Model:
    """MJX-Warp ``model`` that no longer prints when the constraint solver or its line search
    stops at its iteration limit (the scenes' fixed 5 and 8, which the JAX backend runs as
    silently); overflows of the contact and constraint capacities still print."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    impl = model.opt._impl
    limits = int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    quiet = impl.replace(warn_overflow=int(impl.warn_overflow) & ~limits)
    return model.replace(opt=model.opt.replace(_impl=quiet))


def is_warp(d: mjx.Data) -> bool:
    return type(d._impl).__name__ == "DataWarp"


def initial_data(mj_model: mujoco.MjModel, template: mjx.Data, sizes: WarpSizes) -> mjx.Data:
    """MJX-Warp data of one episode (inside the episodes' vmap) holding ``template``'s state.

    ``template`` is the episode's JAX-implementation data (its gripper's keyframe); what
    the step reads from the state is copied over, the rest is recomputed by the caller's
    kinematics. The contact pool is sized for the whole batch (`batch_size`).
    """
    d = mjx.make_data(
        mj_model, impl="warp", naconmax=sizes.contacts * batch_size(), njmax=sizes.rows
    )
    return d.replace(
        qpos=template.qpos,
        qvel=template.qvel,
        act=template.act,
        ctrl=template.ctrl,
        mocap_pos=template.mocap_pos,
        mocap_quat=template.mocap_quat,
        qacc_warmstart=template.qacc_warmstart,
        time=template.time,
    )


def contact_forces(d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """(geom pairs [n, 2], normal force [n] in N) of one episode's contacts.

    Rows that are not a contact's normal carry force 0 (and any geom pair). JAX backend: the
    contacts of the episode's data, force at each one's first constraint row (0 where the
    contact is inactive). Warp backend: the world's own constraint rows; a row that is the
    first row of a contact gives that contact's normal force and, through ``efc__id``, its
    geoms in the shared pool. With the elliptic cone (the scenes' setting) the first row of
    a contact is its normal force.
    """
    impl = d._impl
    if not is_warp(d):
        address = jnp.asarray(impl.contact.efc_address)
        force = impl.efc_force[jnp.maximum(address, 0)]
        return impl.contact.geom, jnp.where(address >= 0, force, 0.0)
    cid, normal = _normal_rows(impl)
    return impl.contact__geom[cid], jnp.where(normal, impl.efc__force, 0.0)


def _normal_rows(impl) -> tuple[jax.Array, jax.Array]:
    """(pool index of each constraint row's contact [njmax], whether the row is the first
    row of a contact [njmax]) of one world's MJX-Warp data."""
    rows = jnp.arange(impl.efc__force.shape[-1])
    cid = jnp.clip(impl.efc__id, 0, max(impl.contact__geom.shape[0] - 1, 0))
    contact = jnp.isin(impl.efc__type, _CONTACT_ROWS) & (rows < impl.nefc)
    address = impl.contact__efc_address
    first = (address[:, 0] if address.ndim == 2 else address)[cid] == rows
    return cid, contact & first


def overflow(d: mjx.Data) -> jax.Array:
    """Whether MuJoCo Warp ran out of contact or constraint rows (always False for JAX)."""
    if not is_warp(d):
        return jnp.bool_(False)
    impl = d._impl
    return (jnp.max(impl.nacon) > impl.naconmax) | (impl.nefc > impl.njmax)


def active_counts(d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """(contacts, constraint rows) one episode's data uses: for the JAX backend the contacts
    within their margin and the rows with a non-zero Jacobian (of all it allocates); for
    Warp the contacts holding constraint rows and the world's row count ``nefc``."""
    impl = d._impl
    if not is_warp(d):
        c = impl.contact
        contacts = jnp.sum(c.dist < c.includemargin)
        return contacts, jnp.sum(jnp.any(impl.efc_J != 0, axis=-1))
    return jnp.sum(_normal_rows(impl)[1]), impl.nefc
