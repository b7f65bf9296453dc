"""Default config: small sizes that train on 2 CPU cores in minutes on synthetic data.

Run: python train.py --config configs/default.py --workdir runs/default
     (override any field: --config.batch_size 8 --config.train.num_steps 100)

Variants (configs/*.py) import this module, call get_config() and override fields. The returned
config is locked: assigning a key that does not exist raises, naming the key (use
`with config.unlocked():` to add one on purpose).
"""
import ml_collections


def get_planner_config() -> ml_collections.ConfigDict:
  """Planner settings (DIPP's constants unless noted)."""
  p = ml_collections.ConfigDict()
  p.dt = 0.1                  # s, control and state step
  p.wheelbase = 3.089         # m, kinematic bicycle wheelbase (DIPP)
  p.max_accel = 5.0           # m/s^2, smooth bound a_max * tanh(u / a_max)
  p.max_steer = 0.5           # rad, smooth bound on the front-wheel angle
  # Residual terms, in order; each names an entry of jaxplan.planner.costs.COST_TERMS.
  p.terms = ('speed', 'acc', 'jerk', 'steer', 'steer_rate', 'lane_xy', 'lane_heading', 'safety')
  p.lane_stride = 2           # lane terms at every 2nd step (DIPP's odd steps)
  p.cvar_delta = 0.1          # CVaR level: k = ceil(M * delta) worst samples
  # Safety gap model (jaxplan/planner/cvar.py): 'circles' (every valid agent not behind the EV,
  # DIPP's circle decomposition, every safety_stride-th step) or 'frenet' (the paper's: the
  # closest agent ahead in the route corridor, at key_times; configs/womd.py keeps it). Against
  # the logged future on 360 held-out synthetic windows the frenet plans drove into an agent in
  # 1.9-14.4 % (crossing and oncoming traffic outside the corridor), the circles plans in
  # 0.0-1.4 % at the same progress (bench/results/planner_safety.md); same compile time,
  # 1.2-1.4x the planning time (bench/results/planner.md).
  p.safety = 'circles'
  p.key_times = (1, 3, 6, 10, 15, 20, 25, 30, 40, 50)  # frenet: 1-based future steps
  # m, longitudinal eps = (L_ev + L_sa) / 2 + margin: frenet, and circles for agents ahead in
  # the EV's own path (the following distance; the gap is the larger of that and the circles')
  p.safety_margin = 5.0
  p.lateral_margin = 0.5      # m, corridor / in-path half width = (W_ev + W_sa) / 2 + margin
  p.safety_stride = 2         # circles: a row every 2nd step
  # m, circles: clearance wanted beyond (W_ev + W_sa) / sqrt(3.8); 2 m, not 1: at 1 m the plan
  # meets agents whose gap (0 until then) had no gradient (bench/results/planner_safety.md)
  p.circle_margin = 2.0
  p.stop_margin = 3.0         # m, red-light residual starts this far before the stop line
  p.damping = 1e-4            # Levenberg damping added to J^T J (relative to its mean diagonal)
  # Weights never learned (collision and red light); the learned ones start at default_weights
  p.fixed_weights = ml_collections.ConfigDict(dict(red_light=10.0, safety=10.0))
  p.default_weights = ml_collections.ConfigDict(dict(
      speed=1.0, acc=1.0, jerk=1.0, steer=1.0, steer_rate=1.0, lane_xy=2.0, lane_heading=10.0))
  p.train = ml_collections.ConfigDict(dict(iterations=2, step_size=0.4, tol=0.0))
  # DIPP's test planner: Theseus GaussNewton, 50 iterations, step 0.2, abs_err_tolerance 1e-2,
  # and the best solution seen (track_best_solution), not the last iterate
  p.test = ml_collections.ConfigDict(dict(iterations=50, step_size=0.2, tol=1e-2,
                                          track_best=True))
  return p


def get_data_config() -> ml_collections.ConfigDict:
  """Feature sizes (DESIGN.md section 3) and the synthetic source."""
  d = ml_collections.ConfigDict()
  d.dt = 0.1                  # s
  d.num_agents = 10           # N nearest agents around the EV (A = N + 1 with the EV)
  d.history = 20              # H steps including the current one (2 s)
  d.future = 50               # T steps (5 s)
  d.window_stride = 10        # steps between windows of one scenario (1 s)
  d.lane_radius = 60.0        # m, lane-graph nodes with a point this close to the EV
  d.segment_length = 10.0     # m, lane segments (graph nodes)
  d.points_per_segment = 10   # P
  d.max_lanes = 64            # L
  d.crosswalk_radius = 50.0   # m
  d.max_crosswalks = 4        # C
  d.crosswalk_points = 16     # Pc, polygon outline resampled
  d.route_points = 200        # R
  d.route_spacing = 1.0       # m
  d.route_behind = 30.0       # m of route behind the EV
  d.local_lanes = 6           # per-agent lanes for the vectorized-map ablation
  d.local_points = 100        # points per local lane
  d.local_length = 50.0       # m ahead of the agent
  d.speed_lookahead = 100.0   # m: the speed limit is the maximum over the route's lanes this far
  d.default_speed_limit = 11.176   # m/s (25 mph) where no lane on the route carries a limit
  # m; > 0: CONFLICT edges in the lane graph between nodes of lanes that cross or merge this
  # close (where one vehicle may yield to another; jaxplan/data/lane_graph.py). 0: the paper's
  # graph. Needs predictor.lane_edge_types = 6
  d.conflict_distance = 0.0
  d.synthetic = ml_collections.ConfigDict(dict(duration=9.1, current_index=19, warmup=2.0))
  return d


def get_predictor_config() -> ml_collections.ConfigDict:
  """Predictor sizes (paper: 256 wide; the CPU default is small)."""
  p = ml_collections.ConfigDict()
  # 'diffusion' (ours) or 'gameformer' (the baseline, jaxplan/nn/gameformer.py: level-k
  # interactive decoding of `gameformer.modes` joint modes; it shares encoder, dim, heads,
  # gat_layers, memory_stride, action_scale and the weight settings below)
  p.kind = 'diffusion'
  # 'graph' (directed lane graph + GAT), 'vector' (DIPP-style) or 'graph_relative' (graph with
  # keys in the querying agent's frame: jaxplan/nn/relative.py, not in the paper);
  # 'relative_map_first' / 'relative_occupancy' reorder its interaction (agent-lane before
  # agent-agent attention; lane nodes attending to the agents first: the same module)
  p.encoder = 'graph'
  p.dim = 64                   # embedding width
  p.heads = 4
  p.gat_layers = 2
  # lane-graph edge types with the self loop: 5 (the paper's), 6 to read data.conflict_distance's
  # CONFLICT edges
  p.lane_edge_types = 5
  p.denoiser_layers = 2
  # 'joint' (the paper: one token per future step holding all agents) or 'factorized' (one
  # token per agent and step, time and agent attention alternating; needs agent_head False)
  p.denoiser = 'joint'
  p.ff_mult = 2                # denoiser feed-forward width / dim (paper-style: 4)
  p.memory_stride = 4          # denoiser memory keeps every 4th history step (paper-style: 1)
  p.steps_per_token = 2        # future steps per denoiser token (paper-style: 1)
  p.agent_head = True          # per-agent output path added to the joint denoiser (not in paper)
  p.diffusion_steps = 100      # DDPM steps in training
  p.schedule = 'cosine'        # or 'linear'
  # DDIM steps at test (the paper: 20). At 3, on configs/synthetic.py's 3 seeds, minADE 1.56 vs
  # 1.66 m, precision, coverage and the energy score better against both kinds of true draw,
  # the spread nearer the truth's (bench/results/sampler_sweep.md), 6x fewer denoiser passes
  p.ddim_steps = 3
  p.eta = 0.0                  # DDIM stochasticity
  p.temperature = 1.0          # DDIM's initial-noise scale (1: DDIM; < 1: narrower samples)
  # classifier-free guidance (not in the paper; PredictorConfig): the share of scenes trained
  # without the scene, and the guidance weight of the DDIM samples (0: none)
  p.cond_dropout = 0.0
  p.guidance = 0.0
  # M multi-step samples as the k-means centres of oversample * M draws (jaxplan.clustering; not
  # in the paper; 1: M plain draws), each its cluster's 'mean' (or 'medoid'), reduce_iters
  # Lloyd iterations from the first M draws; evaluation and validation only (training's samples
  # are never reduced)
  p.oversample = 1
  p.reduce = 'mean'
  p.reduce_iters = 10
  p.num_samples = 10           # M joint futures
  p.clip = 5.0                 # |normalised x0| clip while sampling
  p.action_scale = (1.0, 1.0, 0.05, 0.3, 0.3)   # normalises (dx, dy, dtheta, dvx, dvy) per step
  # x0 relative to 'none' (the paper: the actions) or 'ctrv' (the residual to each agent's
  # constant turn rate and velocity actions; not in the paper). With 'states' below: minADE
  # 4.71 -> 1.85 m at 1200 pre-training steps (bench/results/predictor_quality.md)
  p.anchor = 'ctrv'
  p.dt = get_data_config().dt  # s, the CTRV anchor's step
  # x0's planar vectors in the 'ev' frame (the paper) or in each 'agent''s own frame at the
  # current step (x along its heading; not in the paper)
  p.residual_frame = 'ev'
  # the DDPM loss on the per-step 'actions' (the paper) or on the 'states' they integrate to
  p.loss_space = 'states'
  # what x0 holds: the per-step 'actions' (the paper) or the 'states' relative to the anchor's,
  # normalised as below (not in the paper; needs loss_space 'states')
  p.sample_space = 'actions'
  p.state_scale = (6.0, 6.0, 0.5, 2.5, 2.5)   # m, m, rad, m/s, m/s at the horizon's end
  p.state_scale_power = 1.0   # ... times ((t + 1) / T) ** power at step t (0: flat)
  # each diffusion step's weight in that loss: 'uniform' (the paper) or 'min_snr' (min(SNR,
  # snr_gamma), Hang et al. 2023; not in the paper)
  p.loss_weighting = 'uniform'
  p.snr_gamma = 5.0
  # noise draws (diffusion step and noise) per encoded scene in the DDPM loss, averaged: n
  # denoiser passes and one encoder pass per scene (1: the paper; configs/womd.py). 2 since
  # 2026-12-24 (evening), at the same 1000 + 300 steps: a step barely longer (57.6 vs 56.2 ms
  # pre-training, 76 vs 74 ms joint, alone); on 6 seeds minADE / minFDE 1.68 +- 0.04 / 3.76
  # +- 0.21 m against one draw's 1.78 / 4.05, better in every seed (-0.10 +- 0.06 / -0.30 +-
  # 0.15 m), the energy score better against both brackets, plan L2 at 5 s 5.5 vs 7.0 m
  # (bench/results/predictor_quality.md, first section). 4 draws gained more in pre-training
  # and gave it back in the joint stage (6 seeds: level with 2 at the end); with the predictor
  # at 0.3x in the joint stage they end -0.03 +- 0.06 m against 2, which it does not help
  # (6 seeds each): not adopted
  p.noise_draws = 2
  # the share of training samples whose diffusion step is one of the DDIM sampler's (ddim_steps
  # of the diffusion_steps) rather than uniform over all (0: the paper); eval.ddim_steps must
  # then equal ddim_steps
  p.sampler_step_share = 0.0
  # (m, m/s) the encoder's input positions and velocities are divided by ((1, 1): raw, the
  # paper)
  p.input_scale = (1.0, 1.0)
  # a per-agent regression head predicting x0's conditional mean, the diffusion modelling the
  # residual to it (a learned anchor; False: the paper), and its loss's weight
  p.mean_head = False
  p.mean_head_weight = 1.0
  # EDM-style preconditioning of the denoiser for x0 of std sigma_data (normalised units; not in
  # the paper): x0_hat = c_skip x_k + c_out F(c_in x_k, k)
  p.precondition = False
  p.sigma_data = 0.5
  # the skip connection alone: x0_hat = c_skip x_k + F(x_k) (not in the paper)
  p.skip_connection = False
  # GameFormer baseline (kind 'gameformer'): K interaction levels after level 0 (the reference
  # trains 4 on WOMD), joint modes, loss constants of the reference (dipp-gameformer.md 2.3)
  p.gameformer = ml_collections.ConfigDict(dict(
      levels=2, modes=6, score_smoothing=0.2, log_sigma_clip=2.0, interaction_weight=0.1,
      interaction_radius=3.0, best_mode_stride=5,
      # the future encoder and interaction loss read every 5th step (the reference: every
      # step; at 1 each level costs as much as our whole pre-training step on 2 CPU cores)
      future_stride=5))
  # Learned planner weights = weight_scale * 7 * softmax(logits): the planner's defaults at init.
  p.weight_scale = get_planner_config().default_weights
  return p


def get_input_config() -> ml_collections.ConfigDict:
  """Where training and validation samples come from (jaxplan.data.pipeline)."""
  i = ml_collections.ConfigDict()
  i.source = 'synthetic'      # 'synthetic' (generated once, cached) or 'shards' (convert.py output)
  i.train_dir = ''            # shards: folder of *.npz sample shards for training
  i.val_dir = ''              # shards: folder for validation
  i.train_scenes = 160        # synthetic: scenes in the training pool (3 windows each)
  i.val_scenes = 12           # synthetic: held-out scenes (seeds disjoint from training)
  i.scene_seed = 0            # synthetic: training scenes use seeds scene_seed + [0, train_scenes)
  i.val_seed = 1_000_000      # synthetic: validation seeds start here
  i.cache_dir = 'runs/cache'  # synthetic pools are written here once and reused
  # synthetic: share of the training pool's scenes drawn from the risk families instead of the
  # default traffic (jaxplan.data.risk: a minority future, of probability p, is dangerous; the
  # family and p uniform over these; `synthetic.pool_scene`). Validation stays default traffic.
  i.risk_share = 0.0
  i.risk_ps = (0.1, 0.3, 0.5)
  i.risk_families = ('crossing', 'lead_brake', 'pedestrian', 'cut_in')
  i.workers = 2               # processes generating synthetic scenes
  i.shuffle_seed = 0
  # Training batches read ahead by background threads (grain.ReadOptions). grain's own default
  # (16 threads, 500 batches) reads hundreds of batches a short run never uses, on the cores the
  # compiler needs; one thread a few batches ahead keeps up with a CPU step (the paper configs
  # read more, for a GPU).
  i.read_threads = 1
  i.prefetch_batches = 4
  return i


def get_train_config() -> ml_collections.ConfigDict:
  """Optimisation and the two stages (pre-training the predictor, then joint training)."""
  t = ml_collections.ConfigDict()
  t.num_steps = 1300          # total optimiser steps (or -1: num_epochs over the training set)
  t.pretrain_steps = 1000     # steps of stage 1 (diffusion pre-training alone; 600 was under-
                              # trained: bench/results/predictor_quality.md; 1200 made the main
                              # job take 12 min on a slow day of 2 CPU cores)
  t.num_epochs = -1.0         # used when num_steps == -1 (paper: 100 epochs)
  t.pretrain_epochs = -1.0    # used when num_steps == -1 (paper: 80)
  t.learning_rate = 2e-3      # peak (paper: 5e-4 at batch 512)
  t.warmup_steps = 50         # linear warm-up (paper: 2000), then cosine decay to end_lr_factor
  t.end_lr_factor = 0.05
  # The joint stage's own schedule: > 0 warms up again over joint_warmup_steps to this peak and
  # decays by a cosine of its own to end_lr_factor * it; 0 (the paper) goes on down the one
  # cosine over num_steps (jaxplan.train.state.learning_rate_schedule). Since 2026-12-24: 1e-3
  # over 30 steps (the one cosine had the joint stage at 3.6e-4 -> 1e-4) with planner_grad_scale
  # 0.1 below, configs/synthetic.py's joint stage scaled to this run: on 6 seeds minADE / minFDE
  # -0.08 +- 0.08 / -0.20 +- 0.16 m against the paper's stage from the same pre-training
  # (better in 5 of 6), the energy score better in every seed, the planner's L2 and collisions
  # unchanged within the seeds' spread (bench/results/predictor_quality.md); 6e-4 and 2e-3 did
  # worse on seed 0, 2e-3 on 3 seeds
  t.joint_learning_rate = 1e-3
  t.joint_warmup_steps = 30
  # The predictor's learning rate in the joint stage as a fraction of the schedule's (its
  # updates times it, jaxplan.train.step.scale_predictor_updates); the control MLP and the
  # cost weights learn at the full rate (1: one rate for all, the paper)
  t.joint_predictor_lr_scale = 1.0
  t.clip_norm = 5.0           # global-norm gradient clipping
  # The global batch of a joint step (0: batch_size). A multiple of batch_size: each joint step
  # takes that many consecutive batches of the pipeline (the data order is the same, so a run
  # resumes exactly). A joint step costs more per window than a pre-training step, and the
  # pre-training wants updates more than windows (bench/results/predictor_quality.md)
  t.joint_batch_size = 0
  # Exponential moving average of the weights, used by validation and evaluation (0: none, the
  # paper; jaxplan.train.state.ema_update)
  t.ema_decay = 0.0
  # Joint-stage loss: prediction * L_pred + cost * L_cost + planning * L_plan (+ denoise * DDPM).
  # The paper has no DDPM term in the joint stage (denoise = 0 in configs/womd.py); the CPU
  # default keeps it so the short pre-training does not drift away from multi-step sampling.
  t.loss_weights = ml_collections.ConfigDict(dict(prediction=1.0, cost=1.0, planning=1.0,
                                                  denoise=1.0))
  # Joint-stage samples and how L_pred scores them: the paper draws one single-step sample and
  # regresses it onto the log ('l1', joint_samples 1), which rewards collapse onto the median;
  # 'energy' scores M samples by the energy score (a proper scoring rule) and the planner
  # plans against all M with CVaR, as at test time (jaxplan.train.step.joint_loss).
  t.joint_samples = 1
  t.prediction_score = 'l1'
  # 0: the joint-stage samples by one denoising step from pure noise (the paper); K: by K DDIM
  # steps, differentiated through (what the planner sees at test time)
  t.joint_sample_steps = 0
  t.cost_scale = 1e-3         # L_cost = cost_scale * mean planner cost (DIPP: 1e-3 / rows)
  t.include_ev = True         # L_pred scores the EV's predicted trajectory too
  t.include_agents = True     # L_pred scores the surrounding agents (the paper)
  # Vanilla IL baseline: the DDPM loss on the EV's future only (pre-training only; evaluate
  # its EV read-out with --ablation il)
  t.ev_only = False
  # Planner losses reach the predicted agents (paper: yes). Off in the CPU default: measured on
  # the default run, on -> minADE 2.80 -> 6.59 m in the joint stage, off -> 2.33 m (#5 note).
  t.planner_grad_to_agents = False
  # Planner losses reach the predictor through the EV's predicted actions (paper: yes).
  t.planner_grad_to_ev = True
  # The factor on the planner's gradient where it reaches the predictor (on the paths the two
  # flags above leave open; 1: the paper). The control MLP and cost weights get it in full. A
  # tenth since 2026-12-24: the joint losses' gradient norm is 40-200 against the
  # pre-training's 0.9 (clipped at 5), and in full it takes back what the pre-training gained
  # (configs/synthetic.py)
  t.planner_grad_scale = 0.1
  # Learn the planner's cost weights (the paper). False trains with constant weights
  # (planner.default_weights and fixed_weights): the Table V "no learnable cost function" model.
  t.learn_weights = True
  t.log_every = 25            # steps between logged training metrics
  t.eval_every = 750          # steps between validations (and at the end)
  t.checkpoint_every = 300    # steps between checkpoints (and at the end)
  t.keep_checkpoints = 2      # latest K kept, plus the best by validation loss
  t.async_checkpoints = True
  return t


def get_eval_config() -> ml_collections.ConfigDict:
  """Validation during training and open-loop evaluation."""
  e = ml_collections.ConfigDict()
  e.batch_size = 18
  e.num_samples = 10          # M
  e.ddim_steps = 3           # as predictor.ddim_steps (the paper: 20)
  e.max_batches = -1          # -1: the whole split
  # n > 0: every metric scores only the EV and its n nearest surrounding agents (those the data
  # orders first), while the model and the planner see all data.num_agents of them: a run that
  # observes more agents is scored on the same agents as one that observes fewer. 0: all
  e.scored_agents = 0
  # Synthetic data only: the predicted distribution against J true draws of the future
  # (jaxplan/eval/distribution.py, jaxplan/data/redraws.py) for the first window of the first
  # true_draw_scenes val scenes (<= 0: every scene); true_draws = 0 turns it off
  e.true_draws = 10
  e.true_draw_scenes = 12
  # which draws (jaxplan.data.redraws.ROUTES): 'kept' (metrics true_*: the vehicles keep the
  # junction choices drawn before now, which the past barely shows), 'redrawn'
  # (true_redrawn_*: those choices drawn again; the drivers' hidden parameters still shared with
  # the log, so narrower than the future given the observable past) and 'drivers'
  # (true_drivers_*: those parameters drawn again from their prior too, so wider). The
  # main job draws only the second (each kind costs ~30 s of simulation on 2 cores);
  # configs/synthetic.py both
  e.true_draw_routes = ('redrawn',)
  # evaluate.py: the methods / ablations to run (jaxplan.eval.run.ABLATIONS); they share the
  # compiled sampler and planner (jaxplan.eval.baselines.jitted_method), but each still costs
  # a few seconds per batch, so the main job runs five (configs/synthetic.py all seven)
  e.ablations = ('ours', 'dipp', 'il', 'ctrv', 'oracle')
  # closed loop on held-out synthetic scenes, generated longer than the training windows.
  # Every simulated 0.1 s re-plans with fresh samples (2.3 s on 2 cores for 6 scenes with the
  # default model, most of it the 20 DDIM steps), so the main job simulates 3 s of 4 scenes for
  # two methods and one reactive run; configs/synthetic.py (the results) 10 s of 12 scenes for
  # four methods and two reactive runs.
  e.closed_loop = ml_collections.ConfigDict(dict(
      num_scenes=4, duration=12.1, horizon=3.0, seed=2_000_000, off_route=5.0,
      ablations=('ours', 'ctrv'),    # the subset also run in closed loop
      # the subset also run with reactive agents (log paths + IDM braking for the EV; beyond
      # the paper), and the IDM parameters (jaxplan.eval.reactive.IDMConfig)
      reactive=('ours',),
      # episodes per method (log replay) animated as GIFs: the plan and the M samples at every
      # step (evaluate.py writes <out>/gifs/closed_loop_<method>_<scenario>.gif); 0: none
      gifs=1,
      # where the closed-loop scenes come from: 'synthetic' (num_scenes held-out scenes from
      # seed, generated `duration` s long), 'risk' (below) or raw real scenarios, 'womd' (input: a glob of
      # Scenario TFRecord files) / 'av2' (input: a glob of scenario directories); real scenes
      # start at the first step with a full history (evaluate.py --closed_loop_source, --input)
      source='synthetic', input='',
      # source 'risk': num_scenes scenes of a risk family (jaxplan.data.risk) from seed, its
      # dangerous mode drawn with probability p in each log
      risk=ml_collections.ConfigDict(dict(family='lead_brake', p=0.3)),
      idm=ml_collections.ConfigDict(dict(
          max_accel=2.0, comfort_decel=3.0, min_gap=2.0, headway=1.5, exponent=4.0,
          lookahead=40.0, lateral_margin=0.5))))
  e.figures = 6               # scenario plots in the Fig. 5 grid
  return e


def get_config() -> ml_collections.ConfigDict:
  config = ml_collections.ConfigDict()
  config.seed = 0
  config.batch_size = 16       # global batch (split over devices)
  config.data = get_data_config()
  config.input = get_input_config()
  config.planner = get_planner_config()
  config.predictor = get_predictor_config()
  config.train = get_train_config()
  config.eval = get_eval_config()
  config.lock()
  return config
