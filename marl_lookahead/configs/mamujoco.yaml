# HAPPO reference hyperparameters for the paper's MA-MuJoCo tasks: HARL's tuned MA-MuJoCo configs
# (`defaults` and `tasks`), with each task's default regime applied on top (`regime:`, see `regimes` at the
# end). MAPPO and IPPO use the same values. `ppo` goes to agent_models / PPO, `trainer` to Trainer.
# One iteration = n_envs * n_steps = 4000 steps; batch_size 4000 is "1 minibatch".
# HARL's actors also use LayerNorm and a sigmoid-parametrised std, which stock SB3 MlpPolicy lacks:
# log_std_init -1.0 gives their initial std of about 0.37.
defaults:
  regime: harl  # a task's default regime (presets(env) with regime=None); the screened tasks name their own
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
      net_arch: [128, 128, 128]
      activation_fn: relu
      log_std_init: -1.0
  trainer:
    n_envs: 20
    critic_kwargs:
      net_arch: [128, 128, 128]
      activation: relu
      learning_rate: 5.0e-4
      n_epochs: 5
      batch_size: 4000
      max_grad_norm: 10.0
      value_norm: true
      clip_range_vf: 0.2
      huber_delta: 10.0
  # LookaheadConfig: its class defaults are the MA-MuJoCo ones (warm-up 50k steps, 256 x 15 model
  # steps from the newest 1000 real states, a 50k-transition buffer, a 5-member 3x128 ensemble fitted
  # 40 steps per iteration), sized for <= 2x HAPPO's wall time per real step on HalfCheetah 2x3.
  lookahead: {}

tasks:
  # The six suite tasks' defaults come from a HAPPO screen (benchmarks/screen.py; benchmarks/results/screen/,
  # RESULTS.md "Preset screen"): 300k steps, seed 0 of harl and grl2, each without and with normalization
  # (running observation/state normalization plus return-based reward scaling, clip 10), seed 1 for each
  # task's two best; the numbers below are final deterministic returns (mean +- SE over seeds where 2).
  # A task's `regimes: {grl2: ...}` applies on top of the file's grl2 for that task only; `harl` stays
  # HARL's values (no normalization), for comparison with HARL.
  # `lookahead=True` on each task is the variant the suite measured best there (benchmarks/suite.py, 1M steps,
  # 2-3 seeds: final return mean +- SE, AUC in brackets, and the difference to HAPPO in combined SEs): the
  # twin (grl2's learned twin) unless the entry sets the twin-free one (`*twin_free`: collect with the
  # previous policy pi^{k-1}, no twin, about HAPPO's cost; one seed where one number is given).
  mamujoco/HalfCheetah-2x3-v0:
    regime: grl2  # grl2 + norm 3913 +- 171, grl2 2534 +- 59, harl + norm 2013, harl 1147
    # suite (3 seeds): HAPPO 6273 +- 603 (4345), twin 5502 +- 210 (4463; -1.2 SE), twin-free -282 (4345, one
    # seed; it fell from 5951 in its last 50k steps): no lookahead variant reaches HAPPO's final return here.
    # lookahead=True is the twin with a cheaper pass (100 x 10 model rollouts, 1 lookahead epoch, 20 fit steps
    # per refit): 1M steps x 3 seeds 5599 +- 316 (4364; -1.0 SE against HAPPO), the suite's twin's return (+0.3
    # SE; AUC -0.3 SE) at 1.2-1.4x HAPPO's CPU time per real step instead of 1.9-2.0x (RESULTS.md "Update speed IV")
    regimes:
      grl2:
        trainer: &normalized {normalize_observations: true, normalize_reward: true}
        lookahead: {model_rollouts: 100, lookahead_epochs: 1, fit_steps: 20}
    ppo: {clip_range: 0.05, n_epochs: 15}
    trainer: {critic_kwargs: {clip_range_vf: 0.05, n_epochs: 15}}
  mamujoco/HalfCheetah-6x1-v0: {}  # not screened: HARL's values
  mamujoco/HalfCheetah-3x2-v0:
    regime: grl2  # grl2 + norm 4487 +- 461, grl2 2438 +- 107, harl + norm 1059, harl 559 (HARL's defaults)
    # suite (3 seeds): HAPPO 5816 +- 417 (4407), twin 4164 +- 2245 (4532; -0.7 SE: 6491, 6325 and -324, a
    # collapse in its last 50k steps), twin-free 5404 (4256, one seed): no lookahead variant beats HAPPO here;
    # lookahead=True stays the twin (ahead on AUC)
    regimes: {grl2: {trainer: *normalized}}
  mamujoco/Ant-2x4-v0:
    regime: grl2  # grl2 + norm 1437 +- 121, grl2 1322 +- 5 (AUC 1268 +- 2 vs 1144 +- 92), harl + norm 1246, harl 976
    # suite (3 seeds): HAPPO 1924 +- 84 (1738), twin 2944 +- 521 (2070; +1.9 SE), twin-free 3751 +- 1187
    # (2179; +1.5 SE: 5054, 4818, 1381): both beat HAPPO; the twin-free variant is best on mean and AUC
    regimes:
      grl2:
        trainer: *normalized
        lookahead: &twin_free {forecast: last_step, lookahead_scale: -1.0, lookahead_epochs: null}
  mamujoco/Ant-4x2-v0:
    regime: grl2  # grl2 + norm 1436 +- 13, grl2 1477 +- 271 (a tie; AUC 1244 +- 14 vs 1201 +- 99), harl 1012, harl + norm 895
    # suite (3 seeds): HAPPO 1510 +- 32 (1346), twin 1363 +- 105 (1443; -1.3 SE), twin-free 1158 (1225):
    # no lookahead variant beats HAPPO's final return here; lookahead=True stays the twin (ahead on AUC)
    regimes: {grl2: {trainer: *normalized}}
    ppo: {clip_range: 0.1, ent_coef: 0.0}
    trainer: {critic_kwargs: {clip_range_vf: 0.1}}
  mamujoco/Walker2d-2x3-v0:
    # grl2 with HARL's default learning rate 5e-4: 1658 +- 771 (888, 2429), AUC 659 +- 219; grl2 with this
    # task's HARL rate 1e-3: 1200 +- 202 (1402, 998), AUC 652 +- 197 (a tie within noise: 5e-4 is taken as
    # the smaller step for 40 minibatches per epoch); seed 0 only: grl2 + norm 789, 5e-4 + norm 785,
    # harl + norm 363, harl 275. Normalization measured worse here, so it stays off.
    regime: grl2
    # suite: HAPPO 1852 +- 586 (1440, 3 seeds), twin 967 +- 245 (815, 3 seeds; -1.4 SE), twin-free 985 +- 329
    # (709, 3 seeds; -1.3 SE): no lookahead variant reaches HAPPO here and the twin breaks the task (seed 0 stuck at 500-700
    # from 200k steps, means up to 2.3 outside the box); lookahead=True is the twin-free variant, the better
    # of the two
    regimes:
      grl2:
        ppo: {learning_rate: 5.0e-4}
        trainer: {critic_kwargs: {learning_rate: 5.0e-4}}
        lookahead: *twin_free
    ppo: {clip_range: 0.05, learning_rate: 1.0e-3, batch_size: 2000, ent_coef: 0.0}
    trainer: {critic_kwargs: {clip_range_vf: 0.05, learning_rate: 1.0e-3, batch_size: 2000}}
  mamujoco/Hopper-3x1-v0:
    regime: grl2  # grl2 + norm 1146 +- 77, grl2 662 +- 38, harl 448, harl + norm 395
    # suite: HAPPO 2097 +- 520 (1730, 3 seeds), twin 1544 +- 273 (1909, 3 seeds; -0.9 SE), twin-free 1390
    # (1225): no lookahead variant beats HAPPO's final return here; lookahead=True stays the twin (ahead on AUC)
    regimes: {grl2: {trainer: *normalized}}
    ppo: {clip_range: 0.05, n_epochs: 10}
    trainer: {critic_kwargs: {clip_range_vf: 0.05, n_epochs: 10}}

# Named regimes, applied on top of a task's HARL values by presets(env, algo, regime=...) (None: the task's
# `regime:`), to plain and lookahead runs alike; `marl-lookahead train --preset NAME` takes the same names
# ('paper': the task's default). harl: HARL's tuned values as above, no overrides (the lookahead then has
# LookaheadConfig's class defaults). grl2: the authors' MA-MuJoCo settings (xlnwel/grl2-jax
# configs/ma_mujoco.yaml as read): 5 epochs x 40 minibatches (batch_size 100 of the 4000-step iteration),
# clip 0.2 for actors and critic, 5 lookahead epochs, with one change: 400 x 10 model rollouts (as many
# twin rows as the real batch) instead of their 800 x 10, so that the lookahead's psi pass costs what the
# real one does and a lookahead iteration stays within 2x a plain one (HalfCheetah 2x3, 1M steps x 3 seeds:
# 400 x 10 5165 +- 152 at 1.92x in-run, 800 x 10 4996 +- 425 at 2.53x, plain HAPPO 4126 +- 329;
# benchmarks/RESULTS.md "Lookahead study").
regimes:
  harl: {}
  grl2:
    ppo: {n_epochs: 5, batch_size: 100, clip_range: 0.2}
    trainer: {critic_kwargs: {n_epochs: 5, batch_size: 100, clip_range_vf: 0.2}}
    lookahead: {model_rollouts: 400, model_horizon: 10, lookahead_epochs: 5}
