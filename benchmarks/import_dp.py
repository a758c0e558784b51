"""Import a Diffusion Policy (PyTorch) low-dimensional checkpoint as this benchmark's policy.

    python -m benchmarks.import_dp CKPT --task pick_place --out DIR [--allow-pickle]
    python -m benchmarks.sweep --checkpoint DIR --methods dp,dp_ap,oracle ...

CKPT is one of:
- a Diffusion Policy workspace checkpoint (``.ckpt``: ``state_dicts`` with ``model`` and
  ``ema_model``, and the Hydra ``cfg``); its config gives the chunk shapes, GroupNorm groups
  and noise schedule. It pickles that config, so reading it runs pickle: pass
  ``--allow-pickle`` for a file you trust (it needs ``omegaconf`` installed for a real DP
  checkpoint's config);
- a bare policy state dict (``torch.save(policy.state_dict(), path)``: ``model.*`` and
  ``normalizer.*`` keys), read with ``weights_only=True``; or the same as ``.npz`` (what
  ``benchmarks.export_dp`` writes without torch).

Reading torch files needs ``pip install torch`` (any CPU build). The weights' shapes give the
UNet's widths, kernel and step embedding; what they cannot tell (chunk shapes, GroupNorm
groups, DDIM steps) comes from the checkpoint's config or the flags, flags first. Everything
is checked before DIR is written: the network against the task's observation and action
sizes, every layer's shape against the config (`dpadapt_jax.dp_format`), the noise schedule
(DP's ``squaredcos_cap_v2`` with epsilon prediction, the one this benchmark's sampler runs).
Bad input prints one line and exits with code 2. DIR is the layout `benchmarks.sweep
--checkpoint` reads.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from benchmarks.common import OneLineParser, check_output_dir, fail

WEIGHTS = ("ema", "model")
TORCH_SUFFIXES = (".ckpt", ".pt", ".pth")
CFG_PREFIX = "cfg."  # an .npz's config entries


def _parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="benchmarks.import_dp", description=__doc__.splitlines()[0])
    p.add_argument("ckpt", help="a DP workspace .ckpt, a policy state dict (.pt/.pth) or .npz")
    p.add_argument("--task", required=True, help="the task the policy was trained on")
    p.add_argument("--out", required=True, help="directory for the imported policy")
    p.add_argument("--weights", default="ema", help="ema (default, as DP evaluates) or model")
    p.add_argument("--allow-pickle", action="store_true", help="read a pickled DP config")
    for flag, what in (
        ("--horizon", "H"),
        ("--n-obs-steps", "To"),
        ("--n-action-steps", "Ta"),
        ("--n-groups", "GroupNorm groups (DP's default 8)"),
    ):
        p.add_argument(flag, type=int, help=f"{what} (default: the checkpoint's config)")
    p.add_argument("--num-inference-steps", type=int, default=10, help="DDIM steps (default 10)")
    return p


def read_checkpoint(path: Path, allow_pickle: bool, weights: str) -> tuple[dict, dict]:
    """(flat state dict of numpy arrays, config dict or {}) of ``path``; ValueError."""
    import numpy as np

    if not path.is_file():
        raise ValueError(f"CKPT {str(path)!r} is not a file")
    if path.suffix == ".npz":  # a state dict, and the config as "cfg.<dotted name>" scalars
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        cfg: dict = {}
        for key in [k for k in arrays if k.startswith(CFG_PREFIX)]:
            node, parts = cfg, key[len(CFG_PREFIX) :].split(".")
            for part in parts[:-1]:
                node = node.setdefault(part, {})
            node[parts[-1]] = arrays.pop(key).item()
        return arrays, cfg
    if path.suffix not in TORCH_SUFFIXES:
        raise ValueError(f"CKPT {str(path)!r}: expected .ckpt, .pt, .pth or .npz")
    try:
        import torch
    except ImportError:
        raise ValueError(f"CKPT {str(path)!r} is a torch file: pip install torch") from None
    try:
        payload = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except Exception as err:
        hint = (
            ""
            if allow_pickle
            else " (a DP workspace checkpoint pickles its config: pass --allow-pickle if you "
            "trust the file)"
        )
        text = " ".join(str(err).split())[:200]
        raise ValueError(
            f"CKPT {str(path)!r} cannot be read: {type(err).__name__}: {text}{hint}"
        ) from None
    cfg: Any = {}
    if isinstance(payload, dict) and "state_dicts" in payload:
        cfg = payload.get("cfg") or {}
        dicts = payload["state_dicts"]
        name = "ema_model" if weights == "ema" and "ema_model" in dicts else "model"
        if weights == "ema" and "ema_model" not in dicts:
            print(
                "benchmarks.import_dp: no ema_model in the checkpoint: using model", file=sys.stderr
            )
        payload = dicts[name]
    if not isinstance(payload, dict):
        raise ValueError(f"CKPT {str(path)!r} holds {type(payload).__name__}, not a state dict")
    out = {}
    for key, value in payload.items():
        if hasattr(value, "detach"):
            out[key] = value.detach().cpu().to(torch.float32).numpy()
        elif isinstance(value, np.ndarray):
            out[key] = value
    return out, cfg


def cfg_value(cfg: Any, dotted: str) -> Any:
    """``cfg.a.b`` of a dict or an OmegaConf config; None where absent."""
    node = cfg
    for part in dotted.split("."):
        if node is None:
            return None
        try:
            node = node[part] if part in node else None
        except TypeError:
            node = getattr(node, part, None)
    return node


def build(args: argparse.Namespace):
    """(config, params, normalizer, dataset info) of the checkpoint; ValueError on bad input."""
    from dpadapt_jax import dp_format as df
    from dpadapt_jax.adaptation import ACTION_DIM
    from dpadapt_jax.config import PolicyConfig
    from dpadapt_jax.files import file_sha256
    from envs.checks import check_range
    from envs.tasks import ALL_TASKS, task_class
    from envs.tasks.layout import ObsLayout

    if args.task not in ALL_TASKS:
        raise ValueError(f"unknown --task {args.task!r}; known: {', '.join(sorted(ALL_TASKS))}")
    if args.weights not in WEIGHTS:
        raise ValueError(f"--weights {args.weights!r} is unknown; known: {', '.join(WEIGHTS)}")
    obs_dim = ObsLayout.for_task(task_class(args.task).has_cup).obs_dim
    path = Path(args.ckpt)
    sd, cfg = read_checkpoint(path, args.allow_pickle, args.weights)
    arch = df.infer_architecture(sd)
    for dotted, want in (
        ("policy.noise_scheduler.beta_schedule", "squaredcos_cap_v2"),
        ("policy.noise_scheduler.prediction_type", "epsilon"),
        ("policy.obs_as_global_cond", True),
    ):
        got = cfg_value(cfg, dotted)
        if got is not None and got != want:
            raise ValueError(f"the checkpoint's {dotted} is {got!r}: this benchmark runs {want!r}")

    def pick(flag, dotted, default):
        given = getattr(args, flag)
        if given is not None:
            return given
        found = cfg_value(cfg, dotted)
        if found is None and default is None:
            raise ValueError(f"--{flag.replace('_', '-')} is needed: the checkpoint has no config")
        return default if found is None else int(found)

    n_obs = pick("n_obs_steps", "n_obs_steps", None)
    check_range("--n-obs-steps", n_obs, 1, 64, integer=True)
    if arch["global_cond_dim"] % n_obs or arch["global_cond_dim"] // n_obs != obs_dim:
        raise ValueError(
            f"the network's global condition has {arch['global_cond_dim']} dims: with To = {n_obs} "
            f"that is not {args.task}'s {obs_dim} observations a step"
        )
    if arch["action_dim"] != ACTION_DIM:
        raise ValueError(
            f"the network acts in {arch['action_dim']} dims: the benchmark's have {ACTION_DIM}"
        )
    train_steps = cfg_value(cfg, "policy.noise_scheduler.num_train_timesteps") or 100
    clip = cfg_value(cfg, "policy.noise_scheduler.clip_sample")
    config = PolicyConfig(
        obs_dim=obs_dim,
        action_dim=ACTION_DIM,
        horizon=pick("horizon", "horizon", None),
        n_obs_steps=n_obs,
        n_action_steps=pick("n_action_steps", "n_action_steps", None),
        down_dims=arch["down_dims"],
        kernel_size=arch["kernel_size"],
        n_groups=pick("n_groups", "policy.model.n_groups", 8),
        step_embed_dim=arch["step_embed_dim"],
        num_train_timesteps=int(train_steps),
        num_inference_steps=args.num_inference_steps,
        clip_sample=True if clip is None else bool(clip),
    )
    params = df.params_from_state_dict(config, sd, arch["cond_predict_scale"])
    normalizer = df.normalizer_from_state_dict(sd, obs_dim, ACTION_DIM)
    info = {
        "task": args.task,
        "source": "diffusion_policy",
        "path": path.name,
        "sha256": file_sha256(path),
        "cond_predict_scale": arch["cond_predict_scale"],
    }
    return config, params, normalizer, info


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        out = Path(args.out)
        check_output_dir("--out", out, empty=True)
        from dpadapt_jax import checkpoint

        if checkpoint.latest_step(out) is not None:
            raise ValueError(f"--out {str(out)!r} already holds a checkpoint")
        config, params, normalizer, info = build(args)
    except ValueError as err:
        fail(f"benchmarks.import_dp: error: {err}")
    checkpoint.save_policy(out, config, params, normalizer, step=0, dataset_info=info)
    print(
        f"imported {args.ckpt} ({'x'.join(map(str, config.down_dims))} UNet, H {config.horizon}, "
        f"To {config.n_obs_steps}, Ta {config.n_action_steps}) into {out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
