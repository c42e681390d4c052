"""You already build one Stable-Baselines3 PPO per agent: hand them to the trainer, train them jointly
with HAPPO and a centralized critic, save, and load them back with plain SB3.

    python examples/wrap_existing_sb3.py [--steps 40000] [--out runs/wrap_existing]
"""

import argparse

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO

import marl_lookahead as ml


class AgentView(gym.Env):
    """What single-agent SB3 code usually has: an env with one agent's observation and action spaces."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def main(steps: int, out: str) -> None:
    env_id = "mamujoco/HalfCheetah-2x3-v0"
    env = ml.make(env_id)
    # Your own PPO objects: any per-agent settings (learning rate, epochs, clip range, net size, ...).
    models = {
        agent: PPO(
            "MlpPolicy",
            AgentView(env.observation_space(agent), env.action_space(agent)),
            learning_rate=3e-4 if agent == "agent_0" else 5e-4,
            n_steps=500,
            batch_size=1000,
            n_epochs=5,
            policy_kwargs=dict(net_arch=[64, 64], log_std_init=-1.0),
            seed=i,
        )
        for i, agent in enumerate(env.possible_agents)
    }
    trainer = ml.Trainer(env_id, models, algo="happo", n_envs=2, seed=0, verbose=0)
    trainer.learn(total_timesteps=steps, progress_bar=True)
    print(
        "evaluation:",
        {k: round(v, 1) for k, v in trainer.evaluate(n_episodes=3).items() if k in ("mean_return", "std_return")},
    )
    path = trainer.save(out)
    trainer.close()

    # Plain SB3 from here on: no marl_lookahead needed to use the trained agents.
    obs, _ = env.reset(seed=1)
    loaded = {agent: PPO.load(f"{path}/{agent}.zip") for agent in env.possible_agents}
    total = 0.0
    while env.agents:
        actions = {agent: loaded[agent].predict(obs[agent], deterministic=True)[0] for agent in env.agents}
        obs, rewards, *_ = env.step(actions)
        total += rewards["agent_0"]
    print(f"saved to {path}; one episode with the reloaded SB3 models returns {total:.1f}")
    assert np.isfinite(total)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--out", default="runs/wrap_existing")
    args = parser.parse_args()
    main(args.steps, args.out)
