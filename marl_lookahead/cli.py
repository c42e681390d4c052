"""The ``marl-lookahead`` console script (also ``python -m marl_lookahead``).

Subcommands:
  envs   table of registered env ids with their agents, spaces and model-twin support
  demo   the README's main job
User errors (unknown ids, bad values) exit with status 2 and a one-line message, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence

import numpy as np


class UserError(Exception):
    """A bad command-line argument: printed as one line, exit status 2."""


def _space_shape(space) -> str:
    if hasattr(space, "n"):
        return f"Discrete({space.n})"
    return "x".join(str(d) for d in space.shape) or "()"


def cmd_envs(args: argparse.Namespace) -> int:
    import marl_lookahead as ml

    ids = ml.list_envs(args.namespace) if args.namespace else ml.list_envs()
    if not ids:
        raise UserError(f"no env ids under namespace {args.namespace!r}; namespaces: "
                        f"{sorted({i.split('/')[0] for i in ml.list_envs()})}")
    header = f"{'env id':<44} {'agents':>6}  {'obs':<28} {'actions':<22} {'state':>5}  term  obs_idx"
    print(header)
    print("-" * len(header))
    for env_id in ids:
        env = ml.make(env_id)
        agents = env.possible_agents
        obs = ",".join(_space_shape(env.observation_space(a)) for a in agents)
        act = ",".join(_space_shape(env.action_space(a)) for a in agents)
        term = "yes" if hasattr(env, "is_terminal") else "no"
        exact = "yes" if _has_obs_indices(env) else "no"
        print(f"{env_id:<44} {len(agents):>6}  {obs[:28]:<28} {act[:22]:<22} "
              f"{env.state_space.shape[0]:>5}  {term:<4}  {exact}")
        env.close()
    return 0


def _has_obs_indices(env) -> bool:
    obs_indices = getattr(env, "obs_indices", None)
    if obs_indices is None:
        return False
    try:
        return all(obs_indices(agent) is not None for agent in env.possible_agents)
    except (ValueError, NotImplementedError):
        return False


def cmd_demo(args: argparse.Namespace) -> int:
    """Random-policy rollout of MA-MuJoCo HalfCheetah 2x3: per-agent spaces and steps/s."""
    import marl_lookahead as ml

    env_id = "mamujoco/HalfCheetah-2x3-v0"
    env = ml.make(env_id)
    print(f"{env_id}: {len(env.possible_agents)} agents, global state {env.state_space.shape}")
    for agent in env.possible_agents:
        print(f"  {agent}: observation {env.observation_space(agent)}, action {env.action_space(agent)}")
    env.reset(seed=0)
    for agent in env.possible_agents:
        env.action_space(agent).seed(0)
    steps = 2_000 if args.quick else 20_000
    episode_return, returns = 0.0, []
    start = time.perf_counter()
    for _ in range(steps):
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        _, rewards, terminations, truncations, _ = env.step(actions)
        episode_return += rewards["agent_0"]
        if terminations["agent_0"] or truncations["agent_0"]:
            returns.append(episode_return)
            episode_return = 0.0
            env.reset()
    elapsed = time.perf_counter() - start
    print(f"random policy: {steps} steps in {elapsed:.2f} s = {steps / elapsed:,.0f} steps/s; "
          f"episode returns {np.round(returns, 1).tolist()}")
    env.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="marl-lookahead", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    envs = sub.add_parser("envs", help="list registered env ids")
    envs.add_argument("--namespace", help="only ids under this namespace, e.g. mamujoco or toy")
    envs.set_defaults(func=cmd_envs)
    demo = sub.add_parser("demo", help="the README's main job")
    demo.add_argument("--quick", action="store_true", help="a short version (used by the tests)")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (UserError, ValueError) as error:
        print(f"marl-lookahead {args.command}: error: {error}", file=sys.stderr)
        return 2
