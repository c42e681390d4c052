# Small, fast settings for the one-step toy games: each learns its optimum in seconds on one CPU core.
# One iteration = n_envs one-step episodes.
defaults:
  ppo:
    learning_rate: 3.0e-3
    n_steps: 1
    batch_size: 64
    n_epochs: 5
    clip_range: 0.2
    ent_coef: 0.0
    max_grad_norm: 0.5
    gamma: 0.99
    gae_lambda: 0.95
    policy_kwargs:
      net_arch: [32]
  trainer:
    n_envs: 64
    critic_kwargs:
      net_arch: [32]
      learning_rate: 3.0e-3
      n_epochs: 5
      batch_size: 64
  # LookaheadConfig: one plain iteration of warm-up, then a tiny twin refitted every iteration.
  lookahead:
    warmup_steps: 1
    model_rollouts: 256
    model_horizon: 1
    start_window: 64
    buffer_size: 10000
    fit_steps: 40
    first_fit_epochs: 200
    fit_batch_size: 64
    model_kwargs: {members: 3, elites: 2, hidden: [32, 32], termination_hidden: [8]}

tasks:
  toy/TwoVariable-v0: {}
  toy/CookPurchaser-v0: {}
  # Two-step episodes with per-step action masks: MaskablePPO agents (agent_models picks them).
  toy/MaskedLanes-v0:
    ppo: {n_steps: 2}
    lookahead: {model_horizon: 2, start_window: 128}
