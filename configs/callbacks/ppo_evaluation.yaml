# PPO on the learned rewards at the end of reward training (and/or every N epochs), per subtask:
# logs ppo/success_rate, ppo/true_return (+ per subtask, ppo_gt/* with gt_reward, ppo/whole_task_success
# with chain_trials). Use: python train.py model=reward_pairwise data=reward_clips "callbacks=[default,ppo_evaluation]"
ppo_evaluation:
  _target_: lfo.callbacks.ppo_evaluation.PPOEvaluation
  every_n_epochs: 0
  at_train_end: true
  # subtask ids to train (null: all)
  subtasks: null
  # also train the ground-truth-reward condition (ppo_gt/*)
  gt_reward: false
  # pre-train each policy on the demo's state-action pairs of its subtask (needs ppo.bc_epochs >= 1)
  behavior_cloning: false
  # whole-task trials of the chained subtask policies (0: none; the paper's protocol is 300)
  chain_trials: 0
  # at the end of training, PPO on g's best checkpoint (by the monitored validation metric) or its last weights
  reward_weights: best
  # episodes filmed per policy (mp4 + filmstrip PNG + GIF in <run>/ppo/<tag>/<condition>_subtask_<k>/rollouts,
  # and to wandb when logger=wandb; with chain_trials also one whole-task trial; 0: none)
  rollout_videos: 2
  output_dir: ${paths.output_dir}
  # beyond the paper: one subtask's PPO settings on top of ppo below, e.g. {0: {n_envs: 4, n_steps: 512}}
  # (docs/results.md, Table II, twenty-fourth session); max_episode_steps stays in ppo (null: none)
  subtask_ppo: null
  # REFERENCE §4 defaults (lfo.rl.ppo.PPOSettings)
  ppo:
    total_timesteps: 1000000
    n_envs: 1
    # dummy (one process) | subproc (one process per env)
    vec_env: dummy
    n_steps: 2048
    n_minibatches: 32
    n_epochs: 10
    gae_lambda: 0.95
    gamma: 0.99
    ent_coef: 0.0
    # beyond the paper: the bonus falls linearly to ent_coef_final over the first ent_coef_decay_steps
    # (0: all of total_timesteps), then stays there (null: constant ent_coef)
    ent_coef_final: null
    ent_coef_decay_steps: 0
    # beyond the paper: the learned reward also loses this times the squared joint speeds (sum, rad/s)
    # per step, so spinning the undamped arm through the goal does not pay (0: off)
    joint_speed_cost: 0.0
    learning_rate: 3.0e-4
    clip_range: 0.2
    net_arch: [64, 64]
    normalize_obs: true
    normalize_reward: false
    # learned reward: rollout (all of a rollout's frames through g at once) | step (one call per env step)
    reward_batching: rollout
    max_episode_steps: 150
    # where subtask k > 0 starts: random (the paper) | previous_target (at rest on subtask k-1's target,
    # as in the chained whole task; beyond the paper)
    subtask_start: random
    eval_episodes: 300
    curve_every: 0
    curve_episodes: 50
    bc_epochs: 0
    bc_lr: 1.0e-3
    bc_batch_size: 64
    device: cpu
    torch_threads: 1
    # threads for g on each rollout's frames (0: torch_threads); more only on an otherwise idle machine
    reward_threads: 0
    # embed each rollout's frames in a worker while it runs (a second core for g)
    embed_ahead: false
    # that worker: thread | process (CPU only; its own GIL)
    embed_worker: thread
    # frames per call of g when embedding ahead (the rollout's end waits for the last chunk)
    embed_chunk: 256
    # with embed_worker=process: that process renders the frames too, from each step's scene
    worker_renders: false
    # SB3's rich progress bar over the PPO steps
    progress_bar: true
    seed: ${seed}
    # beyond the paper: train this many policies per subtask (seeds seed, seed + 1, ...) and keep the one
    # whose last training episodes earned the most learned reward (restarts.json in its folder)
    restarts: 1
    # with restarts: choose at this many steps and train only the kept one on (0: all to the end).
    # At 2e5 of 3e5 the choice was the final one in 8 of 8 pairs with the paper's g (docs/results.md,
    # Table II, fifteenth session), in 6 of 8 with the keypoint g (eighteenth session), so
    # experiment=table2_keypoints chooses at the end
    restart_select_at: 0
