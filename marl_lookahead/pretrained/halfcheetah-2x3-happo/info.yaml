env: mamujoco/HalfCheetah-2x3-v0
algo: happo
steps: 1000000
seed: 0
trained_with: marl-lookahead train mamujoco/HalfCheetah-2x3-v0 --preset paper --algo
  happo --steps 1000000 --seed 0 --set checkpoint_every=100000 --out runs/happo-hc2x3
evaluation:
  episodes: 10
  seed: 1000
  deterministic: true
  mean_return: 3392.14
  std_return: 78.04
env_kwargs: {}
agents:
  agent_0: PPO
  agent_1: PPO
