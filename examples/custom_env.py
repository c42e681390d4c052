"""Register your own PettingZoo ParallelEnv (with a ``state()``) and train it with lookahead.

    python examples/custom_env.py [--steps 6000]

The env below has no ``obs_indices``: each agent sees its own position and the *relative* position of its
teammate, which is not a gather of the global state. The learned-model twin therefore fits a projection
network h(s, agent) -> o_i (the paper's eq. 18-19) beside its dynamics ensemble, and the lookahead
rollouts produce observations through it.
"""

import argparse

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

import marl_lookahead as ml


class Rendezvous(ParallelEnv):
    """Two agents on a line must meet near the origin. Shared reward -|x0 - x1| - 0.2 (|x0| + |x1|);
    actions are velocities in [-1, 1] (times 0.1 per step); 25 steps per episode."""

    metadata = {"name": "rendezvous_v0", "render_modes": []}

    def __init__(self, episode_steps: int = 25):
        self.possible_agents = ["agent_0", "agent_1"]
        self.agents = []
        self.episode_steps = episode_steps
        self.state_space = spaces.Box(-2.0, 2.0, shape=(2,), dtype=np.float32)
        self._obs = spaces.Box(-4.0, 4.0, shape=(2,), dtype=np.float32)
        self._act = {a: spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32) for a in self.possible_agents}
        self._x = np.zeros(2, dtype=np.float32)
        self._rng = np.random.default_rng()

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        return self._act[agent]

    def state(self):
        return self._x.copy()

    def _observe(self):
        x0, x1 = self._x
        return {"agent_0": np.array([x0, x1 - x0], np.float32), "agent_1": np.array([x1, x0 - x1], np.float32)}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._x = self._rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
        self._t, self.agents = 0, list(self.possible_agents)
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions):
        velocity = np.array([np.clip(actions[a], -1, 1)[0] for a in self.possible_agents], np.float32)
        self._x = np.clip(self._x + 0.1 * velocity, -2.0, 2.0).astype(np.float32)
        self._t += 1
        reward = float(-abs(self._x[0] - self._x[1]) - 0.2 * np.abs(self._x).sum())
        done = self._t >= self.episode_steps
        agents, self.agents = self.agents, ([] if done else self.agents)
        return (
            self._observe(),
            {a: reward for a in agents},
            {a: False for a in agents},
            {a: done for a in agents},
            {a: {} for a in agents},
        )


ml.register("examples/Rendezvous-v0", Rendezvous)

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=6_000)
    args = parser.parse_args()
    models = ml.agent_models(
        "examples/Rendezvous-v0",
        seed=0,
        n_steps=100,
        batch_size=200,
        n_epochs=5,
        learning_rate=1e-3,
        policy_kwargs=dict(net_arch=[32, 32], log_std_init=-0.5),
    )
    twin = ml.TwinConfig(
        model_rollouts=64,
        model_horizon=10,
        first_fit_epochs=20,
        model_kwargs=dict(members=3, elites=2, hidden=(64, 64)),
    )
    lookahead = ml.LookaheadConfig(warmup_steps=400, twin=twin)
    trainer = ml.Trainer(
        "examples/Rendezvous-v0", models, algo="happo", n_envs=2, seed=0, verbose=0, lookahead=lookahead
    )
    before = trainer.evaluate(n_episodes=5)["mean_return"]
    trainer.learn(args.steps, progress_bar=True)
    after = trainer.evaluate(n_episodes=5)["mean_return"]
    print(f"mean return before {before:.2f}, after {after:.2f} ({args.steps} real steps, lookahead-HAPPO)")
    learned = trainer.forecast.twin.dynamics.projection is not None
    print(f"the twin's observations come from a learned projection net: {learned}")
    trainer.close()
