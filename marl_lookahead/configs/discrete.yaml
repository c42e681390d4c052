# Discrete cooperative benchmarks, after HARL's tuned configs (PKU-MARL/HARL tuned_configs) for
# MPE simple_spread, GRF academy_3_vs_1_with_keeper and SMAC, scaled down in env count for 2 CPU cores.
# `ppo` goes to agent_models (MaskablePPO on masked envs such as SMAX), `trainer` to Trainer.
defaults:
  ppo:
    learning_rate: 5.0e-4
    n_steps: 200
    batch_size: 4000
    n_epochs: 5
    clip_range: 0.2
    ent_coef: 0.01
    max_grad_norm: 10.0
    gamma: 0.99
    gae_lambda: 0.95
    policy_kwargs:
      net_arch: [128, 128]
      activation_fn: relu
  trainer:
    n_envs: 20
    critic_kwargs:
      net_arch: [128, 128]
      activation: relu
      learning_rate: 5.0e-4
      n_epochs: 5
      batch_size: 4000
      max_grad_norm: 10.0
      value_norm: true
      huber_delta: 10.0
  # LookaheadConfig: 20k warm-up steps, 256 x 10 model steps from the newest 1000 real states.
  lookahead:
    warmup_steps: 20000
    model_horizon: 10

tasks:
  # 20 envs x 200 steps = 160 episodes of 25 steps per iteration; reward = sum of the agents' rewards.
  mpe/simple_spread-v3: &mpe {}
  mpe/simple_spread-continuous-v3: *mpe
  mpe/simple_spread-v4: *mpe
  mpe/simple_spread-continuous-v4: *mpe
  # HARL: 50 envs x 200 steps, 15 epochs, 2 minibatches, [64, 64], lr 5e-4, "scoring,checkpoints" rewards
  # (pass env_kwargs={"rewards": "scoring,checkpoints"} to the Trainer for those); here 10 envs.
  # The scoring reward is sparse: the twin's reward model is the two-hot classifier.
  grf/academy_3_vs_1_with_keeper-v0:
    ppo: {n_epochs: 15, batch_size: 1000, policy_kwargs: {net_arch: [64, 64]}}
    trainer:
      n_envs: 10
      critic_kwargs: {net_arch: [64, 64], n_epochs: 15, batch_size: 1000}
    lookahead: {model_kwargs: {members: 5, elites: 3, hidden: [128, 128, 128], reward_head: twohot}}
  # SMAX (MaskablePPO agents): 32 native vectorized envs x 100 steps (one SMAX episode is at most 100
  # steps); HARL's SMAC settings otherwise ([64, 64], 5 epochs, 1 minibatch, lr 5e-4, clip 0.2).
  smax/3m-v0: &smax
    ppo: {n_steps: 100, batch_size: 3200, policy_kwargs: {net_arch: [64, 64]}}
    trainer:
      n_envs: 32
      critic_kwargs: {net_arch: [64, 64], batch_size: 3200}
  smax/2s3z-v0: *smax
  smax/3s5z-v0: *smax
  smax/8m-v0: *smax
