"""MJX against C MuJoCo on the same grasp episodes: sensor differences per group.

  python -m experiments.compare_backends --num_episodes=2 --episode_length=40 [--x64] [--out=diff.json]

Prints, per sensor group, the largest absolute difference at reset, before the first
hand-target contact, and over the whole rollout (and writes them as JSON to ``--out``).
``--x64`` runs MJX in float64, which separates float32 rounding from real modelling
differences.
"""

from __future__ import annotations

from absl import flags

from experiments import cli

_EPISODES = flags.DEFINE_integer("num_episodes", 2, "Episodes to compare.", lower_bound=1)
_STEPS = flags.DEFINE_integer("episode_length", 40, "Control steps per episode.", lower_bound=2)
_X64 = flags.DEFINE_bool("x64", False, "Run MJX in float64.")
_SEED = flags.DEFINE_integer("seed", 0, "Episode seed.")
_OUT = flags.DEFINE_string("out", None, "Also write the differences as JSON here.")


def main(argv):
    del argv
    import jax

    if _X64.value:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    import envs
    from envs.mujoco_backend import MujocoBackend
    from preco_jax.collection import collect, policies, rollout

    env = envs.make("mpl_hand")
    n, t = _EPISODES.value, _STEPS.value
    policy = policies.make_policy("grasp", env, t)
    targets, acts = collect.draw_episodes(env, policy, _SEED.value, 0, n, t)
    classes = collect.episode_shape_classes(env, 0, n)
    obs_mjx, con_mjx = rollout.mjx_rollout_by_shape(env, targets, acts, classes)
    obs_c, con_c = MujocoBackend(env).rollout(targets, np.asarray(acts))
    first = int(np.argmax(con_c.any(0))) if con_c.any() else t
    print(
        f"MJX dtype {'float64' if _X64.value else 'float32'}; first contact at step {first}; "
        f"contact flags agree on {(con_mjx == con_c).mean():.1%} of steps"
    )
    print(f"{'group':14s} {'reset':>9s} {'pre-contact':>12s} {'all':>9s} {'scale':>9s}")
    groups = {}
    for name, sl in env.sensor_slices.items():
        d = np.abs(obs_mjx[..., sl] - obs_c[..., sl])
        pre = d[:, :first].max() if first > 0 else float("nan")
        groups[name] = {
            "reset": float(d[:, 0].max()),
            "pre_contact": float(pre),
            "all": float(d.max()),
            "scale": float(np.abs(obs_c[..., sl]).max()),
        }
        g = groups[name]
        print(
            f"{name:14s} {g['reset']:9.2e} {g['pre_contact']:12.2e} {g['all']:9.2e} {g['scale']:9.2e}"
        )
    if _OUT.value:
        result = {
            "mjx_dtype": "float64" if _X64.value else "float32",
            "episodes": n,
            "steps": t,
            "seed": _SEED.value,
            "first_contact_step": first,
            "contact_agreement": float((con_mjx == con_c).mean()),
            "groups": groups,
        }
        cli.emit_json(result, _OUT.value)


if __name__ == "__main__":
    cli.run(main)
