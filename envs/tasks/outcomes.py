"""Episode outcomes: the seven codes, their priority, and the thresholds that decide them.

Every episode ends in exactly one outcome. A task's `step` evaluates its terminal *events*
each control step (collision, drop, spill, missed grasp, success; sim_error from the
physics); the first step at which any event fires decides the outcome, once, and the
episode is frozen from then on. If several fire in the same step the most severe wins,
in `PRIORITY` order. An episode that reaches ``max_steps`` undecided is a timeout, and so
is one that a shorter rollout leaves undecided (`classify`).

Thresholds (named here so that tasks, tests and docs agree):

- `HOLD_FORCE`: a pad "touches" the object when its normal contact force exceeds it;
  "held" means both pads do. Chosen far below the 40 N squeeze and above contact noise.
- `LIFT_MIN`: an object counts as lifted (grasp confirmed) once held this far above its
  start height.
- `MISS_RATIO`: the jaws "closed on nothing" when the measured opening falls below this
  fraction of the object's grasp width while neither pad touches the object: a closed grasp
  on the object stops at the object's width less ~5 mm of soft-contact penetration, far
  above it (the touch condition keeps a fast close, whose pads sink into the object for a
  moment, from counting as a miss).
- `RELEASE_MARGIN`: released means no pad touches the object and the jaws are open this
  much wider than the object.
- `REST_SPEED`: an object at rest moves slower than this (linear speed).
- `DIVERGENCE_SPEED`: any joint speed above this at the end of a control step is treated
  as a diverged simulation (sim_error), as is any non-finite value;
- `MAX_OBJECT_SPEED`: so is an object faster than this at any physics step. Nothing here
  moves an object that fast (the arm moves < 1 m/s, a fall from 0.3 m reaches 2.4 m/s);
  MJX's box-box contacts rarely eject a held block (1 of 100 G6/Kuka pick_place oracle
  episodes: 0.45 m in one control step), which is a simulation failure, not a drop.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

OUTCOMES = ("success", "missed_grasp", "collision", "drop", "spill", "timeout", "sim_error")
SUCCESS, MISSED_GRASP, COLLISION, DROP, SPILL, TIMEOUT, SIM_ERROR = range(len(OUTCOMES))
RUNNING = -1  # outcome code while an episode is undecided

# Most severe first: a step that both diverges and "succeeds" is a sim_error; a collision
# that knocks the object off the jaws is a collision, not a drop.
PRIORITY = (SIM_ERROR, COLLISION, DROP, SPILL, MISSED_GRASP, SUCCESS, TIMEOUT)

HOLD_FORCE = 0.5  # N per pad
LIFT_MIN = 0.02  # m
MISS_RATIO = 0.5
RELEASE_MARGIN = 0.005  # m
REST_SPEED = 0.05  # m/s
DIVERGENCE_SPEED = 200.0  # rad/s or m/s (any qvel entry)
MAX_OBJECT_SPEED = 5.0  # m/s
DEFAULT_COLLISION_FORCE = 10.0  # N, gripper vs table/platform; see `envs.tasks.base`


def decide(events: Mapping[int, jnp.ndarray]) -> jnp.ndarray:
    """The outcome code of the most severe event that fired, else `RUNNING` (int32 [])."""
    out = jnp.int32(RUNNING)
    for code in reversed(PRIORITY):
        if code in events:
            out = jnp.where(events[code], jnp.int32(code), out)
    return out


def classify(outcome: jnp.ndarray) -> jnp.ndarray:
    """Final outcome codes: undecided episodes are timeouts. Any shape, int32."""
    return jnp.where(outcome >= 0, outcome, TIMEOUT).astype(jnp.int32)


def count(outcomes) -> dict[str, int]:
    """Counts per outcome name (all seven, in `OUTCOMES` order) of final codes [B]."""
    codes = np.asarray(outcomes).reshape(-1)
    codes = np.where(codes >= 0, codes, TIMEOUT)
    return {name: int(np.sum(codes == i)) for i, name in enumerate(OUTCOMES)}
