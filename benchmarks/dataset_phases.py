"""Whether a dataset's observation windows tell its phases apart (nearest neighbours).

    python -m benchmarks.dataset_phases --data results/datasets/pour_g0 [--obs-steps 2] \
        [--action-steps 8] [--far 20] [--out results/diagnostics/pour_g0_phases.json]

A policy conditioned on To observations cannot separate two moments of a task whose
windows look alike but are followed by different actions (e.g. "about to lift" and "about
to release" with the jaws closed on an object at rest). This measures that on the
demonstrations. Every window (To observations ending at step t, edge-padded at the
episode start as in training, followed by the Ta actions from t) is normalized as the
policy normalizes them (per-dimension min/max to [-1, 1]). Its nearest window by Euclidean
distance is taken from the other demonstrations, and the two are compared by their
steps in their episodes:

- ``far_fraction``: share of windows whose nearest neighbour lies more than ``--far`` steps
  away in its episode (a phase look-alike);
- per step t (every ``--report-every``-th): the far share, the median step gap, the median
  observation distance (rms per dimension) and the rms action difference of near and of
  far matches;
- ``far_pairs``: the commonest (step bucket, neighbour's step bucket) look-alikes, with
  their median action difference.

It reads the demonstrations only, not a policy; a low ``far_fraction`` says the
observations separate the phases on the demonstrations' own distribution, not that they
do in the states a policy drifts into. Bad input prints one line on stderr and exits with
code 2, writing nothing. The JSON is written atomically.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from benchmarks._cli import OneLineParser, check_output_file, fail
from benchmarks.projection_bench import _git_sha, _write_atomic

PROG = "benchmarks.dataset_phases"
CHUNK = 1024  # windows per block of the distance matrix
BUCKET = 10  # steps per bucket of far_pairs


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="dataset directory (benchmarks.collect)")
    p.add_argument("--obs-steps", type=int, default=2, help="To, observations per window")
    p.add_argument("--action-steps", type=int, default=8, help="Ta, actions compared")
    p.add_argument("--far", type=int, default=20, help="step gap that counts as another phase")
    p.add_argument("--report-every", type=int, default=4, help="steps between table rows")
    p.add_argument("--out", default=None, help="JSON to write (default: print only)")
    return p


def _scale(x: np.ndarray) -> np.ndarray:
    """Min/max to [-1, 1] per dimension; constant dimensions to 0 (as the policy normalizer)."""
    lo, hi = x.min(axis=0), x.max(axis=0)
    span = hi - lo
    constant = span < 1e-6
    z = 2.0 * (x - lo) / np.where(constant, 1.0, span) - 1.0
    return np.where(constant, 0.0, z)


def windows(
    obs: np.ndarray, action: np.ndarray, episode_ends: np.ndarray, to: int, ta: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(obs windows [W, To*Do], action chunks [W, Ta*Da], episode [W], step [W]), normalized.

    Window (e, t) holds the observations of steps t-To+1 .. t (clipped at 0) and the actions
    of steps t .. t+Ta-1; t runs over the steps with Ta actions left in the episode.
    """
    z, za = _scale(obs.astype(np.float64)), _scale(action.astype(np.float64))
    starts = np.concatenate([[0], episode_ends[:-1]]).astype(np.int64)
    w, a, e, s = [], [], [], []
    for ep, (first, end) in enumerate(zip(starts, episode_ends, strict=True)):
        steps = np.arange(int(end - first) - ta + 1)
        if steps.size == 0:
            continue
        past = np.clip(steps[:, None] + np.arange(-to + 1, 1)[None, :], 0, None) + first
        ahead = steps[:, None] + np.arange(ta)[None, :] + first
        w.append(z[past].reshape(steps.size, -1))
        a.append(za[ahead].reshape(steps.size, -1))
        e.append(np.full(steps.size, ep))
        s.append(steps)
    if not w:
        raise ValueError(f"no episode has {ta} actions (--action-steps)")
    return np.concatenate(w), np.concatenate(a), np.concatenate(e), np.concatenate(s)


def nearest_other_episode(w: np.ndarray, episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index [W], squared distance [W]) of each window's nearest window in another episode."""
    sq = (w * w).sum(axis=1)
    index = np.empty(len(w), dtype=np.int64)
    dist = np.empty(len(w))
    for lo in range(0, len(w), CHUNK):
        block = w[lo : lo + CHUNK]
        d = sq[lo : lo + CHUNK, None] + sq[None, :] - 2.0 * block @ w.T
        d[episode[lo : lo + CHUNK, None] == episode[None, :]] = np.inf
        index[lo : lo + CHUNK] = d.argmin(axis=1)
        dist[lo : lo + CHUNK] = np.maximum(d.min(axis=1), 0.0)
    return index, dist


def analyse(
    obs: np.ndarray,
    action: np.ndarray,
    episode_ends: np.ndarray,
    to: int = 2,
    ta: int = 8,
    far: int = 20,
    report_every: int = 4,
) -> dict:
    """The record described in the module docstring."""
    w, a, episode, step = windows(obs, action, episode_ends, to, ta)
    if np.unique(episode).size < 2:
        raise ValueError("the dataset needs at least 2 episodes with a full window")
    nn, sq = nearest_other_episode(w, episode)
    gap = np.abs(step - step[nn])
    obs_dist = np.sqrt(sq / w.shape[1])
    act_diff = np.sqrt(((a - a[nn]) ** 2).mean(axis=1))
    is_far = gap > far

    def median(x):
        return float(np.median(x)) if x.size else None

    rows = []
    for t in range(0, int(step.max()) + 1, report_every):
        m = step == t
        rows.append(
            {
                "step": t,
                "windows": int(m.sum()),
                "far_fraction": float(is_far[m].mean()),
                "median_step_gap": median(gap[m]),
                "median_obs_distance": median(obs_dist[m]),
                "median_action_diff_near": median(act_diff[m & ~is_far]),
                "median_action_diff_far": median(act_diff[m & is_far]),
            }
        )
    pairs: dict[tuple[int, int], list[float]] = {}
    for i in np.flatnonzero(is_far):
        key = (int(step[i]) // BUCKET * BUCKET, int(step[nn[i]]) // BUCKET * BUCKET)
        pairs.setdefault(key, []).append(float(act_diff[i]))
    far_pairs = [
        {"steps": list(k), "count": len(v), "median_action_diff": float(np.median(v))}
        for k, v in sorted(pairs.items(), key=lambda kv: -len(kv[1]))[:12]
    ]
    return {
        "windows": int(len(w)),
        "episodes": int(np.unique(episode).size),
        "far_fraction": float(is_far.mean()),
        "median_obs_distance": float(np.median(obs_dist)),
        "median_action_diff_near": median(act_diff[~is_far]),
        "median_action_diff_far": median(act_diff[is_far]),
        "per_step": rows,
        "far_pairs": far_pairs,
    }


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from dpadapt_jax.data import load_dataset

    try:
        for flag, value, low in (
            ("--obs-steps", args.obs_steps, 1),
            ("--action-steps", args.action_steps, 1),
            ("--far", args.far, 1),
            ("--report-every", args.report_every, 1),
        ):
            if value < low:
                raise ValueError(f"{flag} {value} is out of range: allowed >= {low}")
        if args.out:
            check_output_file("--out", Path(args.out))
        data = load_dataset(args.data)
        record = analyse(
            data.obs,
            data.action,
            data.episode_ends,
            args.obs_steps,
            args.action_steps,
            args.far,
            args.report_every,
        )
    except ValueError as err:
        fail(f"{PROG}: {err}")
    record = {
        "command": "python -m " + PROG + " " + " ".join(argv if argv is not None else sys.argv[1:]),
        "data": str(args.data),
        "dataset_sha256": data.fingerprint,
        "obs_steps": args.obs_steps,
        "action_steps": args.action_steps,
        "far": args.far,
        "git": _git_sha(),
        **record,
    }
    print(
        f"{record['windows']} windows of {record['episodes']} episodes: nearest window from "
        f"another episode more than {args.far} steps away for "
        f"{100 * record['far_fraction']:.1f}%; median obs distance "
        f"{record['median_obs_distance']:.4f} (rms, normalized)"
    )
    for row in record["per_step"]:
        print(
            f"  t={row['step']:4d}  far {100 * row['far_fraction']:5.1f}%  "
            f"gap {row['median_step_gap']:5.1f}  obs {row['median_obs_distance']:.4f}"
        )
    if args.out:
        _write_atomic(args.out, record)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
