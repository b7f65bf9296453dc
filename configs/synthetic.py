"""The CPU results run behind bench/results/synthetic.md (bench/synthetic.py trains it for 3
seeds; 21-23 minutes per seed alone on the 2-core machine of 2026-12-24 (night) at its usual
rate observing 10 agents, about 25 (up to 30) observing 16 since 2026-12-25 (night), 29-38 with 10
when it ran at about 0.6-0.7x of it; about twice that on the slower 2-core machine
its earlier steps were sized on; after generating its 2000-scene pool once, about 8 min, cached
under input.cache_dir):

  python train.py --config configs/synthetic.py --workdir runs/synthetic
  python train.py --config configs/synthetic.py:smoke --workdir /tmp/s   # tiny, for the tests
"""
from configs import default


def get_config(size: str = 'full'):
  c = default.get_config()
  # the results run every method, and ours against dipp in closed loop too (the main job,
  # configs/default.py, runs fewer)
  c.eval.ablations = ('ours', 'dipp', 'il', 'il_prediction', 'ctrv', 'no_init', 'oracle')
  c.eval.closed_loop.ablations = ('ours', 'dipp', 'ctrv', 'il')
  c.eval.closed_loop.reactive = ('ours', 'dipp')
  # every kind of true draw (configs/default.py): 'redrawn' and 'drivers' bracket the future
  # given the observable past
  c.eval.true_draw_routes = ('kept', 'redrawn', 'drivers')
  if size == 'smoke':
    c.batch_size = 2
    c.predictor.dim = 16
    c.predictor.heads = 2
    c.predictor.gat_layers = 1
    c.predictor.denoiser_layers = 1
    c.input.train_scenes = 3
    c.input.val_scenes = 1
    c.input.workers = 1
    c.train.num_steps = 12
    c.train.pretrain_steps = 6
    c.train.warmup_steps = 2
    c.train.joint_warmup_steps = 2
    c.train.log_every = 3
    c.train.eval_every = 100
    c.train.checkpoint_every = 100
    c.predictor.num_samples = 2
    c.eval.batch_size = 2
    c.eval.num_samples = 2
    c.eval.ddim_steps = 2
    c.eval.figures = 1
    c.eval.true_draws = 2
    c.eval.closed_loop.num_scenes = 2     # = eval.batch_size: plans with the open loop's programs
    c.eval.closed_loop.horizon = 0.3
    c.eval.closed_loop.duration = 9.1
    c.planner.test.iterations = 3
    return c
  if size != 'full':
    raise ValueError(f"configs/synthetic.py: size must be 'full' or 'smoke', got {size!r}")
  # 2000 training scenes since 2026-12-23 (500 before): with 10000 steps of batch 16 the 500
  # scenes' 1500 windows were seen about 107 times each and the model had begun to memorise
  # them (seed 0: minADE 0.20 m better on training windows than held-out ones, 0.06 m with
  # 2000). On 3 seeds minADE / minFDE 1.31 / 3.20 vs 1.38 / 3.38 m at the end, better in
  # every seed (bench/results/predictor_quality.md). The pool takes about 8 min to generate,
  # once per machine (input.cache_dir); the training time does not change
  c.input.train_scenes = 2000
  c.input.val_scenes = 40
  # The predictor (not the paper's; bench/results/predictor_quality.md, 3 seeds): the
  # relative-pose encoder (jaxplan/nn/relative.py, 1.3x a training step), x0 in each agent's
  # own frame and 3000 pre-training steps instead of 2000 (minADE -0.14 +- 0.12 m, better in
  # every seed), sampled in 5 DDIM steps (3 narrow its samples below the true spread of the
  # future given the past: bench/results/sampler_sweep.md). 4000 pre-training steps since the
  # encoder's step got 0.74x as long (bench/results/train_compare.md): minADE -0.05 m more,
  # better in every seed, in the same training time (26 min alone on 2 cores). Since
  # 2026-12-22 (later) batch 16 with twice the steps, 8000 + 2000: the same windows seen in the
  # same time (the step's cost is linear in the batch), twice the updates; minADE -0.055 m after
  # pre-training and -0.034 m after the joint stage, better in every seed (minFDE -0.10 / -0.01)
  c.batch_size = 16
  c.predictor.encoder = 'graph_relative'
  c.predictor.residual_frame = 'agent'
  c.predictor.ddim_steps = 5
  c.eval.ddim_steps = 5
  # Since 2026-12-24: 11000 + 2000 steps (the relative attention's step got 0.8x as long,
  # bench/results/train_compare.md), and a joint stage that keeps what the longer pre-training
  # gained (bench/results/predictor_quality.md, "A joint stage that keeps a longer
  # pre-training"): on the one cosine (1.1e-4 -> 5e-5) with the planner's gradient into the
  # predictor in full, it gave the gain back
  # (minADE 1.28 -> 1.31 m on seed 0). The joint losses' gradient norm is 40-200 against the
  # pre-training's 0.9 (clipped at 5), so the DDPM term has little say in the joint updates;
  # with the planner's gradient cut from the predictor it kept its accuracy (1.28 m), without
  # L_pred it lost more (1.33 m): the planner's gradient is what costs it. At a tenth
  # (train.planner_grad_scale; not the paper's) the predictor keeps its accuracy, and a
  # warm-up + cosine of its own at 3e-4 (train.joint_learning_rate) trains the control MLP and
  # the cost weights further (plan L2 at 5 s 5.51 -> 4.88 m on seed 0). On 3 seeds: minADE /
  # minFDE 1.20 +- 0.14 / 2.95 +- 0.36 m (0.46x / 0.40x CTRV), -0.05 / -0.11 m against the old
  # joint stage from the same pre-training and -0.11 / -0.25 m against the old config, better
  # in every seed; diversity ratio 1.23 (r) / 0.78 (d)
  # Since 2026-12-24 (afternoon): 4 draws of (diffusion step, noise) per encoded window in the DDPM
  # loss (predictor.noise_draws; not the paper's, which draws one). The encoder runs once per
  # window, so a pre-training step takes 1.52x and a joint step 1.23x as long, and 6800 + 2000
  # steps fill the 11000 + 2000 steps' minutes: 4x the (window, noise) pairs per update for
  # 0.62x the updates. On 3 seeds: minADE / minFDE 1.13 +- 0.05 / 2.71 +- 0.12 m (0.43x / 0.37x
  # CTRV) against 1.20 / 2.95, better in every seed; precision and coverage up by 0.02 against
  # both brackets; the plan's collision rate with the logged agents 7.8 vs 5.3 %, worse in every
  # seed (bench/results/predictor_quality.md, "4 noise draws per encoded window"). 8 draws in
  # the same minutes (4300 + 2000 steps) fell between the two on seed 0
  # Since 2026-12-24 (night): twice the pre-training, 13600 + 2000 steps
  # (bench/results/predictor_quality.md, "Twice the pre-training"). The 6800 + 2000 steps were
  # sized on a machine about 2x slower than the one that measured this; on this one they trained
  # in 13.9 min alone, and 13600 + 2000 in 21.1 / 22.6 / 32.7 min (seed 2 while the machine ran
  # at about 0.6x its usual rate throughout: at that rate the 30-min budget holds only for the
  # old steps). On 3 seeds there: minADE / minFDE 1.06 / 2.57 m (0.41x / 0.36x its CTRV's
  # 2.60 / 7.24), against the 6800 + 2000 steps' 1.18 / 2.84 on the same 3 seeds there: -0.11 /
  # -0.27 m, better in every seed, but the plan's L2 at 5 s +0.28 m, worse in every seed (1.13 /
  # 2.71 m on 3 seeds of the slower machine). Its joint stage with the predictor at 0.3x or held fixed
  # (train.joint_predictor_lr_scale) did no better at the predictor (held fixed: the plan's L2
  # at 5 s 0.38 m better, the samples wider than a diversity ratio (r) of 1.3)
  # Since 2026-12-25: validated and evaluated with a moving average of the weights
  # (train.ema_decay 0.999, about the last 1000 steps; bench/results/predictor_quality.md, "A
  # moving average of the weights"). The training itself is bit for bit the same, so it costs
  # no minutes. On 3 seeds: minADE / minFDE 1.05 / 2.55 m (0.405x / 0.35x CTRV) against 1.06 /
  # 2.57, minADE better in every seed (-0.01 +- 0.01 m; -0.03 after pre-training), the spread
  # and the plan level. configs/default.py keeps none: its 1300 steps are one window of it
  c.train.ema_decay = 0.999
  # Since 2026-12-25 (later): each of the M = 10 samples the k-means centre of 3 x 10 DDIM draws
  # (predictor.oversample; jaxplan.clustering, not in the paper). No training: the same runs
  # validated again (bench/results/predictor_quality.md, "M samples from 3 M draws"). On 3
  # seeds: minADE / minFDE 1.00 / 2.44 m (0.38x / 0.34x CTRV) against 1.05 / 2.55, better in
  # every seed; precision +0.016 (r) / +0.012 (d), coverage -0.002 (r) / -0.009 (d), the
  # ratios level; the plan level (L2 at 5 s +0.03 m, collision +0.3 %). 5 x 10 draws gave
  # minADE 0.98 m at coverage -0.01 (r) / -0.02 (d). Sampling 3x the draws makes a validation
  # about 2.3x as long (6 -> 14 s): it validates every 2000 steps instead of every 1000, about
  # the same minutes (8 x 14 s against 16 x 6 s). configs/default.py keeps plain draws: on its
  # 1300 steps' predictor (one run) minADE -0.07 m but coverage (r) -0.04
  c.predictor.oversample = 3
  c.predictor.noise_draws = 4
  # Since 2026-12-25 (night): the model and the planner observe the EV's 16 nearest agents
  # (data.num_agents), and every metric scores the 10 nearest, as the paper and every earlier
  # run (eval.scored_agents; the closed loop tests the EV against every logged agent either way).
  # 11 % of the scored vehicles follow a leader that 10 agents leave out, 37 % come within 8 m of
  # one (bench/results/predictor_quality.md, "The EV's 16 nearest agents observed"). On 3 seeds,
  # in the same steps: minADE / minFDE 0.915 / 2.25 m (0.35x / 0.31x CTRV) against 0.997 / 2.44,
  # better in every seed; precision (r) +0.02, coverage level; the plan's collision rate 5.0 %
  # against 7 %. A pre-training step takes 1.09-1.29x and a joint step 1.03-1.68x as long (timed
  # interleaved, idle): about 25 min a seed at the rate the steps were sized on (22), 30 at most.
  # Cut to the 10-agent config's minutes (11400 + 2000 steps, lever agents16_pre11400) it is
  # level with 10 agents (seed 0: 1.014 vs 1.030 m); with the minutes it uses them better than
  # more steps do (10 agents at 17000 + 2000 ended level with 13600 + 2000)
  c.data.num_agents = 16
  c.eval.scored_agents = 10
  c.train.num_steps = 15600
  c.train.pretrain_steps = 13600
  c.train.learning_rate = 1e-3
  c.train.warmup_steps = 200
  c.train.joint_learning_rate = 3e-4
  c.train.joint_warmup_steps = 100
  c.train.planner_grad_scale = 0.1
  c.train.log_every = 50
  c.train.eval_every = 2000
  c.train.checkpoint_every = 500
  c.eval.batch_size = 30
  c.eval.true_draw_scenes = 40  # every held-out scene's first window (10 draws each, cached)
  c.eval.closed_loop.num_scenes = 12
  c.eval.closed_loop.horizon = 10.0
  c.eval.closed_loop.gifs = 2
  return c
