"""The README's pip path, used as a library (run by .ci/run in a venv holding `pip install ".[mpe]"`).

Makes an MA-MuJoCo env and an MPE env (the `mpe` extra), trains HAPPO on HalfCheetah 2x3 for a few
hundred steps, saves the run and loads one agent's zip in a fresh interpreter with Stable-Baselines3
alone. Exits non-zero on any failure. Run it outside the source tree, so the installed package is tested.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import marl_lookahead as ml

HALFCHEETAH = "mamujoco/HalfCheetah-2x3-v0"
LOAD_WITH_SB3_ONLY = """
import sys
import numpy as np
from stable_baselines3 import PPO

model = PPO.load(sys.argv[1], device="cpu")
action, _ = model.predict(np.zeros(model.observation_space.shape, dtype=np.float32), deterministic=True)
assert action.shape == model.action_space.shape, action.shape
assert not any(name.startswith("marl_lookahead") for name in sys.modules), "needed marl_lookahead to load"
print("loaded with SB3 alone:", sys.argv[1], "action", action.shape)
"""


def main() -> None:
    if "site-packages" not in ml.__file__:
        sys.exit(f"marl_lookahead imported from {ml.__file__}, not from the installed package")
    env = ml.make(HALFCHEETAH)
    obs, _ = env.reset(seed=0)
    assert {agent: o.shape for agent, o in obs.items()} == {"agent_0": (12,), "agent_1": (12,)}
    env.close()
    spread = ml.make("mpe/simple_spread-v3")  # the mpe extra
    obs, _ = spread.reset(seed=0)
    spread.step({agent: spread.action_space(agent).sample() for agent in spread.agents})
    spread.close()

    models = ml.agent_models(HALFCHEETAH, seed=0, n_steps=64, batch_size=64, n_epochs=2)
    with ml.Trainer(HALFCHEETAH, models, algo="happo", n_envs=2, seed=0, verbose=0, log_formats=()) as trainer:
        trainer.learn(total_timesteps=256)
        assert trainer.num_timesteps == 256, trainer.num_timesteps
        result = trainer.evaluate(n_episodes=1, deterministic=True)
        assert np.isfinite(result["mean_return"]), result
        folder = Path(tempfile.mkdtemp()) / "hc"
        trainer.save(folder)
    print(f"trained {trainer.num_timesteps} steps, evaluation return {result['mean_return']:.1f}, saved {folder}")
    subprocess.run([sys.executable, "-c", LOAD_WITH_SB3_ONLY, str(folder / "agent_0.zip")], check=True)


if __name__ == "__main__":
    main()
