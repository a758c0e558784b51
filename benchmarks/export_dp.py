"""Export one of this benchmark's state diffusion policies as a Diffusion Policy checkpoint.

    python -m benchmarks.export_dp results/policies/pick_place/diffusion --out policy.ckpt
    python -m benchmarks.export_dp results/policies/pick_place/diffusion --out policy.npz

``.ckpt`` (needs torch) is a Diffusion Policy workspace payload: ``state_dicts`` with
``model`` and ``ema_model`` (the same EMA weights; DP's ``DiffusionUnetLowdimPolicy`` keys:
``model.*`` for its ``ConditionalUnet1D``, ``normalizer.*`` for its ``LinearNormalizer``)
and a plain-dict ``cfg`` with the fields DP's config would hold (horizon, n_obs_steps,
n_action_steps, policy.model.*, policy.noise_scheduler.*), so it loads with
``torch.load(..., weights_only=True)``. ``.npz`` is the same state dict with the config as
``cfg.<name>`` scalars, for machines without torch. `benchmarks.import_dp` reads either
back (`dpadapt_jax.dp_format` describes the conversion). Bad input: one line, exit 2.
"""

from __future__ import annotations

import io
import sys
from pathlib import Path

from benchmarks.common import OneLineParser, check_output_file, fail, open_policy
from benchmarks.import_dp import CFG_PREFIX


def dp_config(config) -> dict:
    """The DP config fields of ``config`` (nested as DP's Hydra config)."""
    return {
        "horizon": config.horizon,
        "n_obs_steps": config.n_obs_steps,
        "n_action_steps": config.n_action_steps,
        "policy": {
            "obs_as_global_cond": True,
            "model": {
                "down_dims": list(config.down_dims),
                "kernel_size": config.kernel_size,
                "n_groups": config.n_groups,
                "diffusion_step_embed_dim": config.step_embed_dim,
                "cond_predict_scale": True,
            },
            "noise_scheduler": {
                "num_train_timesteps": config.num_train_timesteps,
                "beta_schedule": "squaredcos_cap_v2",
                "prediction_type": "epsilon",
                "clip_sample": bool(config.clip_sample),
            },
            "num_inference_steps": config.num_inference_steps,
        },
    }


def _flat(cfg: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in cfg.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        elif not isinstance(value, list):
            out[prefix + key] = value
    return out


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(prog="benchmarks.export_dp", description=__doc__.splitlines()[0])
    p.add_argument("policy", help="a state diffusion policy directory (results/policies/...)")
    p.add_argument("--out", required=True, help="the file: .ckpt (torch) or .npz")
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        if out.suffix not in (".ckpt", ".npz"):
            raise ValueError(f"--out {str(out)!r}: expected a path ending in .ckpt or .npz")
        check_output_file("--out", out)
        if out.suffix == ".ckpt":
            try:
                import torch
            except ImportError:
                raise ValueError(
                    "--out .ckpt needs torch (pip install torch); .npz does not"
                ) from None
        meta, (config, params, normalizer) = open_policy(
            "POLICY", Path(args.policy), _task_of(Path(args.policy)), vision=False
        )
    except ValueError as err:
        fail(f"benchmarks.export_dp: error: {err}")
    import numpy as np

    from dpadapt_jax import dp_format as df
    from dpadapt_jax.files import write_atomic

    state = {**df.params_to_state_dict(config, params), **df.normalizer_to_state_dict(normalizer)}
    cfg = dp_config(config)
    buf = io.BytesIO()
    if out.suffix == ".npz":
        scalars = {CFG_PREFIX + k: np.asarray(v) for k, v in _flat(cfg).items()}
        np.savez(buf, **state, **scalars)
    else:
        tensors = {k: torch.from_numpy(np.array(v, np.float32)) for k, v in state.items()}
        torch.save({"cfg": cfg, "state_dicts": {"model": tensors, "ema_model": tensors}}, buf)
    write_atomic(out, buf.getvalue())
    print(f"exported {args.policy} ({meta['dataset'].get('task')}) to {out}")
    return 0


def _task_of(path: Path) -> str:
    """The task a policy directory was trained on (its meta), for `open_policy`'s check."""
    from dpadapt_jax import checkpoint

    if not path.exists():
        raise ValueError(f"POLICY {str(path)!r} does not exist")
    try:
        return str((checkpoint.read_meta(path).get("dataset") or {}).get("task"))
    except Exception as err:
        raise ValueError(f"POLICY {str(path)!r} is not a policy checkpoint ({err})") from None


if __name__ == "__main__":
    sys.exit(main())
