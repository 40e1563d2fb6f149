"""A planner setting's first-action tolerance on a trained checkpoint (issue 15's plan-quality check).

    python experiments/planner_tolerance.py RUN_DIR [--setting NAME=DTYPE/KERNEL[/ROWS[/FORM[/BLOCK]]] ...] [--out FILE]

With the same key, how far does each setting's first action move from the float32 XLA planner's? The
stated tolerance is the sampling noise: the float32 planner's own first actions under two keys. A
setting passes where its distance is below that one. Distance: RMS over the 12 joints, mean over 6
observations dreamed by the cloned policy from standing under the extreme command (2, 2, 0.5), paper
planner settings (`PlannerConfig`'s defaults), joint-limit constraints. Settings default to the bfloat16
planner under XLA and under the fused kernel (``kernel='pallas'``, Triton on a GPU; elsewhere Pallas'
interpreter, far slower), e.g. ``bf16_fused64=bfloat16/pallas/64`` or, in the resident form at block 128,
``bf16_res=bfloat16/pallas/16/resident/128``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import jax
import jax.numpy as jnp

from piploco.checkpoint import CheckpointError, load_policy
from piploco.config import ConfigError, PlannerConfig
from piploco.deploy import layout_of, make_planner
from piploco.planner import joint_position_limits

TARGET = (2.0, 2.0, 0.5)
DEFAULT_SETTINGS = ("bf16=bfloat16/xla", "bf16_fused16=bfloat16/pallas/16", "bf16_fused64=bfloat16/pallas/64")


def parse_setting(text: str) -> tuple[str, dict]:
    """'NAME=DTYPE/KERNEL[/ROWS[/FORM[/BLOCK]]]' -> (NAME, PlannerConfig overrides); a one-line
    ConfigError otherwise."""
    name, _, spec = text.partition("=")
    parts = spec.split("/")
    if not name or not 2 <= len(parts) <= 5:
        raise ConfigError(f"--setting takes NAME=DTYPE/KERNEL[/ROWS[/FORM[/BLOCK]]], got {text!r}")
    over = {"compute_dtype": parts[0], "kernel": parts[1]}
    for key, value in zip(("kernel_rows", "kernel_form", "kernel_block"), parts[2:]):
        if key != "kernel_form" and not value.isdigit():
            raise ConfigError(f"--setting {text!r}: ROWS and BLOCK must be integers")
        over[key] = value if key == "kernel_form" else int(value)
    return name, over  # the values are PlannerConfig.validate's to check


def dreamed_observations(policy, params, target=TARGET) -> jax.Array:
    """[6, obs] observations the cloned policy dreams from standing under ``target`` (steps 6, 9, ..., 21)."""
    layout, im = layout_of(policy), policy.im
    command = jnp.asarray(target)
    o = jnp.zeros(policy.obs_size).at[layout.slice("gravity")].set(jnp.array([0.0, 0.0, -1.0]))
    obs = []
    for _ in range(24):
        oc = layout.set_command(o, command)
        a = im.policy(params, oc)
        o = layout.set_last_action(im.dynamics(params, oc, a), a)
        obs.append(o)
    return jnp.stack(obs[6::3])


def base_config() -> PlannerConfig:
    """The paper's planner settings with the command box the extreme command needs."""
    return PlannerConfig(command_low=(-2.5, -2.5, -1.5), command_high=(2.5, 2.5, 1.5))


def first_actions(policy, params, obs, cfg: PlannerConfig, seeds, target=TARGET):
    """The first action of ``cfg``'s plan at each observation, one [6, 12] array per key seed."""
    planner = make_planner(policy, cfg, (joint_position_limits(layout_of(policy)),))
    plan = jax.jit(jax.vmap(planner.plan, in_axes=(None, None, 0, None, None)))  # one compile, every seed
    command = jnp.asarray(target)
    return [plan(params, planner.init_state(), obs, command, jax.random.PRNGKey(s))[0] for s in seeds]


def rms(x: jax.Array, y: jax.Array) -> float:
    """RMS over the joints, mean over the observations."""
    return float(jnp.mean(jnp.sqrt(jnp.mean(jnp.square(x - y), -1))))


def tolerance(run_dir, settings: dict[str, dict]) -> dict:
    """{'resampling': float32 key 0 vs key 1, NAME: that setting vs float32, key 0} and the pass flags.
    Every setting is validated before the run directory is read (a ConfigError or CheckpointError)."""
    base = base_config()
    configs = {name: dataclasses.replace(base, **over) for name, over in settings.items()}
    for cfg in configs.values():
        cfg.validate()
    policy, weights = load_policy(run_dir)
    params = weights["params"]["im"]
    obs = dreamed_observations(policy, params)
    a32, a32_other = first_actions(policy, params, obs, base, (0, 1))
    out = {"resampling": rms(a32_other, a32), "settings": {}}
    for name, over in settings.items():
        (a,) = first_actions(policy, params, obs, configs[name], (0,))
        d = rms(a, a32)
        out["settings"][name] = {**over, "rms_vs_float32": d, "within_tolerance": d < out["resampling"]}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir")
    p.add_argument(
        "--setting", nargs="+", default=list(DEFAULT_SETTINGS), metavar="NAME=DTYPE/KERNEL[/ROWS[/FORM[/BLOCK]]]"
    )
    p.add_argument("--out", default=None, help="write the result as JSON here")
    args = p.parse_args(argv)
    try:
        out = tolerance(args.run_dir, dict(parse_setting(s) for s in args.setting))
    except (CheckpointError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    command = "python experiments/planner_tolerance.py " + " ".join(argv or sys.argv[1:])
    out.update(run_dir=str(args.run_dir), command=command)
    out["device"] = jax.devices()[0].device_kind
    print(f"resampling (float32, key 0 vs 1): {out['resampling']:.4f}")
    for name, r in out["settings"].items():
        print(f"{name:>14}: {r['rms_vs_float32']:.4f}  {'within' if r['within_tolerance'] else 'OUTSIDE'} tolerance")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
